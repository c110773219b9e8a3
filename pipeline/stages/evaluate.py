"""The forecaster's scoring stages: evaluate (the paper's tables and figures) and predict (one
stored sample's grids, panel and GIF): ``dogmflow evaluate``, ``predict`` (:mod:`pipeline.cli.evaluate`,
:mod:`pipeline.cli.model`) and ``dogmflow run``.

Every checkpoint is loaded, and the store opened, before anything is written.
"""

from __future__ import annotations

import os

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.publish import check_output_folder
from dogmflow.datasets.threads import torch_threads

from ..verify import open_sample_store
from .report import StageReport


def run_evaluate(
    checkpoints: list[str],
    store: str,
    out: str,
    split: str = "val",
    batch_size: int = 2,
    samples: int = 0,
    max_batches: int | None = None,
    persistence: bool = True,
    figures: bool = True,
    threads: int | None = None,
    workers: int = 0,
    progress: bool = True,
    allow_gt_s: bool = False,
    verify: bool | None = True,
    veh_threshold: float | None = None,
) -> StageReport:
    """The paper's tables (``out/metrics.json``, ``tables.md``, ``table_*.csv``) and, with
    ``figures``, its figures (``out/figures/``); the report's ``summary`` is the evaluation report
    (``files``, ``figures``: paths).
    ``verify``: refuse a store that fails verification (see
    :func:`pipeline.verify.open_sample_store`). ``veh_threshold``: also score every network with
    P^veh binarised there (:func:`model.evaluate.evaluate`)."""
    from dogmflow.model.checkpoint import load_config, load_weights
    from dogmflow.model.evaluate import evaluate
    from dogmflow.model.registry import build_model

    check_output_folder(out)  # a file there fails now, not after the scoring
    open_sample_store(store, verify)
    for checkpoint in checkpoints:  # every checkpoint is checked before the first is scored
        load_weights(build_model(load_config(checkpoint)), checkpoint)
    with torch_threads(threads):
        report = evaluate(
            checkpoints,
            store,
            out,
            split=split,
            batch_size=batch_size,
            samples=samples,
            max_batches=max_batches,
            persistence=persistence,
            progress=progress,
            workers=workers,
            allow_gt_s=allow_gt_s,
            veh_threshold=veh_threshold,
        )
    report["figures"] = []
    if figures:
        from dogmflow.model.figures import draw_figures

        report["figures"] = draw_figures(report, os.path.join(out, "figures"))
    return StageReport("evaluate", out, summary=report)


def run_predict(
    checkpoint: str,
    store: str,
    out: str,
    split: str = "val",
    scene: str | None = None,
    index: int | None = None,
    samples: int = 0,
) -> list[str]:
    """Predicted grids, panel and GIF of one stored sample; returns the paths written."""
    from dogmflow.model.checkpoint import load_config
    from dogmflow.model.predict import predict

    load_config(checkpoint)  # a missing or unreadable checkpoint fails before any output
    check_output_folder(out)
    open_sample_store(store)
    try:
        return predict(checkpoint, store, out, split=split, scene=scene, index=index, samples=samples)
    except IndexError as exc:  # a bad --index: say which store and split it was counted in
        raise DatasetError(f"split {split!r}: {exc}", path=store) from exc
