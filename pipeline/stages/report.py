"""The report of a stage: what one run of it did. Every stage function returns one."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class StageReport:
    """Scenes done now, skipped as complete, failed (with why); problems of the whole stage; and
    what the stage made beyond its scenes (``summary``).

    ``summary`` of shards: ``samples`` (int, in the verified store); of infer-lss: ``written``
    ({scene: keyframes computed now}) and ``grid`` (the S grid, ``GridSpec.to_dict``). The
    trainings and the evaluation have no scenes of their own; their ``summary`` is what they
    made: of train-lss, the LSS training summary (``steps``, ``final_iou``, ``best_iou``,
    ``checkpoint``, ..., and ``skipped``: {scene: why it could not be read}); of train, the
    forecaster's :class:`model.train.TrainResult` as a dict (``steps``, ``seconds``,
    ``last_terms``, ``val_metrics``, ``checkpoint``); of evaluate, the evaluation report
    (``files``, ``figures``, the metrics, the tables' inputs).
    """

    stage: str
    out: str
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)  # whole-stage problems (verify, a failed write)
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failed and not self.problems
