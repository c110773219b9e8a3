"""Open a dataset by name: the one place that maps ``--dataset`` to an adapter class.

Kept apart from :mod:`datasets.adapter` (which the adapters themselves import) so that importing
both adapters here closes no circle.
"""

from __future__ import annotations

import functools

from .adapter import DatasetAdapter

DATASETS = ("nuscenes", "lyft")


def open_adapter(dataset: str, dataroot: str, version: str) -> DatasetAdapter:
    """A fresh adapter of ``dataset`` (``'nuscenes'`` or ``'lyft'``: Woven Planet) over ``dataroot``."""
    from .lyft_adapter import LyftAdapter
    from .nuscenes_adapter import NuScenesAdapter

    if dataset not in DATASETS:
        raise ValueError(f"unknown dataset {dataset!r}; known: {', '.join(DATASETS)}")
    return (LyftAdapter if dataset == "lyft" else NuScenesAdapter)(dataroot, version)


@functools.lru_cache(maxsize=4)
def cached_adapter(dataset: str, dataroot: str, version: str) -> DatasetAdapter:
    """One adapter per process and dataset (loading the tables is the slow part): what workers use."""
    return open_adapter(dataset, dataroot, version)
