"""The forecaster's training stage (``dogmflow train``: :mod:`pipeline.cli.model`; and ``dogmflow run``).

A resumed training checks its run's checkpoint against the configuration first
(:func:`model.checkpoint.check_resumable`), so a failed start never touches the run folder.
"""

from __future__ import annotations

from dataclasses import asdict

from dogmflow.datasets.publish import check_output_folder
from dogmflow.model.config import ForecastConfig

from ..verify import open_sample_store
from .report import StageReport


def run_train(
    cfg: ForecastConfig,
    store: str,
    out: str,
    resume: bool = False,
    progress: bool = True,
    verify: bool | None = True,
) -> StageReport:
    """Train ``cfg.arch`` on ``store`` into the run folder ``out``; the report's ``summary`` is the
    :class:`model.train.TrainResult` as a dict (``steps``, ``checkpoint``, ...).

    :param verify: refuse a store that fails verification (see
        :func:`pipeline.verify.open_sample_store`).

    :raises model.checkpoint.CheckpointError: with ``resume``, when the run's checkpoint is of
        another architecture or does not fit ``cfg`` (nothing written).
    """
    from dogmflow.model.checkpoint import check_resumable
    from dogmflow.model.train import train

    check_output_folder(out)
    open_sample_store(store, verify)  # a foreign or bad store fails here, naming it, before any output
    if resume:
        check_resumable(out, cfg)
    return StageReport("train", out, summary=asdict(train(cfg, store, out, resume=resume, progress=progress)))
