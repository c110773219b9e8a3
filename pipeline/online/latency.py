"""Per-stage latency of the online loop, in fixed memory: a histogram per stage, not a list.

A log of any length costs the same: each stage keeps counts in log-spaced bins (0.5 % wide, from
10 us to 1000 s: 3,700 bins), the exact maximum and the number of samples over the 10 Hz budget.
Percentiles are read off the cumulative counts: the upper edge of the bin that holds the rank,
so within 0.5 % of the exact value (never above the maximum).
"""

from __future__ import annotations

import math

import numpy as np

MIN_MS, MAX_MS, GROWTH = 0.01, 1e6, 1.005
N_BINS = int(math.ceil(math.log(MAX_MS / MIN_MS) / math.log(GROWTH))) + 1
BUDGET_10HZ_MS = 100.0  # one sweep period at 10 Hz
#: The stages the loop times, in report order. ``forecast`` = lss + assembly + predictor;
#: ``total`` is one step (every sweep), ``end_to_end`` one step that ended in a forecast.
STAGES = ("read", "dogm", "lss", "assembly", "predictor", "forecast", "total", "end_to_end")


def _bin(ms: float) -> int:
    if ms <= MIN_MS:
        return 0
    return min(N_BINS - 1, int(math.ceil(math.log(ms / MIN_MS) / math.log(GROWTH))))


class StageClock:
    """The latency histogram of one stage."""

    def __init__(self) -> None:
        self.counts = np.zeros(N_BINS, np.int64)
        self.n = 0
        self.max_ms = 0.0
        self.over_budget = 0

    def add(self, ms: float) -> None:
        """One sample, milliseconds."""
        self.counts[_bin(ms)] += 1
        self.n += 1
        self.max_ms = max(self.max_ms, ms)
        self.over_budget += ms > BUDGET_10HZ_MS

    def percentile(self, q: float) -> float | None:
        """The q-th percentile (0..100), ms (nearest rank, to the bin's upper edge); None if empty."""
        if not self.n:
            return None
        rank = max(1, int(math.ceil(q / 100.0 * self.n)))
        k = int(np.searchsorted(np.cumsum(self.counts), rank))
        return round(min(MIN_MS * GROWTH**k, self.max_ms), 1)

    def summary(self) -> dict:
        """{n, p50, p90, max (ms), misses_10hz: samples over 100 ms}."""
        return {
            "n": self.n,
            "p50_ms": self.percentile(50),
            "p90_ms": self.percentile(90),
            "max_ms": round(self.max_ms, 1) if self.n else None,
            "misses_10hz": int(self.over_budget),
        }


class LatencyLog:
    """One :class:`StageClock` per stage of :data:`STAGES`."""

    def __init__(self) -> None:
        self.stages = {name: StageClock() for name in STAGES}

    def add(self, timings_ms: dict[str, float]) -> None:
        for name, ms in timings_ms.items():
            self.stages[name].add(ms)

    def report(self) -> dict:
        """{stage: summary} of the stages that ran at least once."""
        return {name: clock.summary() for name, clock in self.stages.items() if clock.n}
