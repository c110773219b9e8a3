"""The report of a scene stage (frames, infer-lss, shards): what one run of it did."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class StageReport:
    """Scenes done now, skipped as complete, failed (with why); problems of the whole stage; and
    what the stage made beyond its scenes (``summary``).

    ``summary`` of shards: ``samples`` (int, in the verified store); of infer-lss: ``written``
    ({scene: keyframes computed now}) and ``grid`` (the S grid, ``GridSpec.to_dict``).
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
