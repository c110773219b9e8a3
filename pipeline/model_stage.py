"""The forecaster's stages as functions: train, predict, evaluate (``dogmflow train``, ``predict``,
``evaluate``: :mod:`pipeline.model_cli`, :mod:`pipeline.eval_cli`; and ``dogmflow run``).

A resumed training checks its run's checkpoint against the configuration first
(:func:`model.checkpoint.check_resumable`), so a failed start never touches the run folder.
"""

from __future__ import annotations

import logging
import os

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.publish import check_output_folder
from dogmflow.datasets.threads import torch_threads
from dogmflow.model.config import ForecastConfig

log = logging.getLogger(__name__)


def open_sample_store(path: str, verify: bool | None = None):
    """The root group of a sample store; an empty or foreign folder is one error naming it.

    :param verify: True: read every chunk first (:func:`pipeline.shards.verify_store`): a store
        that fails, incomplete or with a missing or corrupt chunk, is a :class:`DatasetError`
        naming its first problems, before anything is trained or scored on it. Under torchrun,
        rank 0 alone reads it (the others read the same files). False: the user said
        ``--no-verify``, which is logged. None: the caller verified it, or reads one sample.
    """
    from dogmflow.datasets.shards import open_store

    root = open_store(path)
    if verify and os.environ.get("RANK", "0") == "0":
        from .shards import verify_store

        problems = verify_store(path).problems
        if problems:
            more = f" (and {len(problems) - 2} more)" if len(problems) > 2 else ""
            raise DatasetError(
                f"the store fails verification: {'; '.join(problems[:2])}{more}. Rebuild it "
                "(dogmflow shards), see dogmflow verify, or pass --no-verify to use it as it is",
                path=path,
            )
    elif verify is False:
        log.warning("%s: the store is used unverified (--no-verify): a bad chunk fails its batch only", path)
    return root


def run_train(
    cfg: ForecastConfig,
    store: str,
    out: str,
    resume: bool = False,
    progress: bool = True,
    verify: bool | None = True,
):
    """Train ``cfg.arch`` on ``store`` into the run folder ``out``; returns :class:`model.train.TrainResult`.

    :param verify: refuse a store that fails verification (see :func:`open_sample_store`).

    :raises model.checkpoint.CheckpointError: with ``resume``, when the run's checkpoint is of
        another architecture or does not fit ``cfg`` (nothing written).
    """
    from dogmflow.model.checkpoint import check_resumable
    from dogmflow.model.train import train

    check_output_folder(out)
    open_sample_store(store, verify)  # a foreign or bad store fails here, naming it, before any output
    if resume:
        check_resumable(out, cfg)
    return train(cfg, store, out, resume=resume, progress=progress)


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
) -> dict:
    """The paper's tables (``out/metrics.json``, ``tables.md``, ``table_*.csv``) and, with
    ``figures``, its figures (``out/figures/``); returns the report (``files``, ``figures``: paths).
    ``verify``: refuse a store that fails verification (see :func:`open_sample_store`)."""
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
        )
    report["figures"] = []
    if figures:
        from dogmflow.model.figures import draw_figures

        report["figures"] = draw_figures(report, os.path.join(out, "figures"))
    return report
