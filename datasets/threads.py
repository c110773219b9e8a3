"""Thread counts of the compute libraries, set for one stage and given back after it.

A stage that takes a ``threads`` setting (LSS training and inference, evaluation) runs inside
:func:`torch_threads`, so that calling it from a library, a notebook or a test does not leave the
process's torch thread pool changed: a caller that runs one thread per process (xdist workers,
Ray workers, DataLoader workers) keeps one after the stage, instead of oversubscribing the cores.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(threads)`` (unchanged when ``threads`` is None
    or 0), then restore the previous count."""
    import torch

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)
