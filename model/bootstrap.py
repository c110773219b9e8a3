"""Per-scene bootstrap intervals of the horizon metrics, and of differences between two forecasters.

Samples of one scene share its layout, its traffic and its filter history, so they are not
independent draws: the unit resampled is the scene. Each metric is a ratio of sums
(``model.metrics``), so a bootstrap replicate draws ``n`` scenes with replacement, adds their
per-tau numerators and denominators, and takes the mean of the defined per-tau ratios, exactly as
:meth:`MetricAccumulator.result` makes the horizon figure. A difference ``a - b`` uses the same
scene draw for both (a paired bootstrap), so the layout's own difficulty cancels.

Intervals are percentile intervals of ``n_resamples`` replicates at ``level`` (95 % by default).
"""

from __future__ import annotations

import numpy as np

from .metrics import MetricAccumulator

#: The headline metrics: their short name, the accumulator's metric, and whether higher is better.
HEADLINE = {
    "soft_iou": ("veh/soft_iou", True),
    "soft_recall": ("veh/soft_recall", True),
    "soft_recall_dyn": ("veh/soft_recall_dyn", True),
    "iou": ("veh/iou", True),
    "recall_dyn": ("veh/recall_dyn", True),
    "epe_m": ("flow/epe", False),
    "ped_recall": ("ped_dyn/recall_o_dyn", True),
    "cyc_recall": ("cyc_dyn/recall_o_dyn", True),
    # the paper's second small-agent column: D^dyn warped by the flow (networks with a warp only)
    "ped_recall_w": ("ped_dyn/recall_w_dyn", True),
    "cyc_recall_w": ("cyc_dyn/recall_w_dyn", True),
}


def scene_sums(per_scene: dict[str, MetricAccumulator], name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(num, den) <np.float64: n_scenes, T> of metric ``name``, scenes in sorted order; None when
    no scene has it (the forecaster does not predict what it needs)."""
    rows = [per_scene[s].sums(name) for s in sorted(per_scene)]
    if any(r is None for r in rows):
        return None
    num = np.stack([r[0] for r in rows])
    den = np.stack([r[1] for r in rows])
    return num, den


def horizon_mean(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """The mean over tau of the defined ratios ``sum num / sum den``, per replicate.

    :param num, den: <R, T> sums of each replicate (R may be 1). :return: <R>, NaN where no tau is
        defined.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    defined = np.isfinite(ratio)
    count = defined.sum(axis=1)
    total = np.where(defined, ratio, 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def resample_indices(n_scenes: int, n_resamples: int, seed: int) -> np.ndarray:
    """<np.int64: R, n_scenes> scene indices drawn with replacement, one row per replicate."""
    return np.random.default_rng(seed).integers(0, n_scenes, size=(n_resamples, n_scenes))


def replicates(sums: tuple[np.ndarray, np.ndarray], draws: np.ndarray) -> np.ndarray:
    """<R> the horizon metric of each replicate's scene draw."""
    num, den = sums
    return horizon_mean(num[draws].sum(axis=1), den[draws].sum(axis=1))


def interval(values: np.ndarray, level: float) -> list[float] | None:
    """The percentile interval ``[lo, hi]`` of the finite replicates; None if there are none."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return None
    lo, hi = np.percentile(finite, [50 * (1 - level), 50 * (1 + level)])
    return [float(lo), float(hi)]


def bootstrap_report(
    per_scene: dict[str, dict[str, MetricAccumulator]],
    subject: str | None,
    n_resamples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> dict:
    """Headline metrics with intervals for every forecaster, and ``subject - other`` differences.

    :param per_scene: ``{key: {scene: accumulator}}``, every key over the same scenes.
    :param subject: the key whose differences to every other key are given (e.g. ``"ours"``);
        None: no differences.
    :return: ``{"n_scenes", "n_resamples", "level", "seed", "metrics": {key: {name: {"value",
        "ci"}}}, "diff_ci": {other: {name: {"diff", "ci", "better"}}}}``; ``better`` says whether
        the whole interval favours the subject (above 0 where higher is better, below where lower).
    """
    scenes = sorted(next(iter(per_scene.values()))) if per_scene else []
    if any(sorted(v) != scenes for v in per_scene.values()):
        raise ValueError("every forecaster must be scored on the same scenes")
    draws = resample_indices(len(scenes), n_resamples, seed)
    sums = _headline_sums(per_scene)
    out: dict = {"n_scenes": len(scenes), "n_resamples": n_resamples, "level": level, "seed": seed}
    out["metrics"] = {
        key: {
            short: None if s is None else {"value": point(s), "ci": interval(replicates(s, draws), level)}
            for short, s in rows.items()
        }
        for key, rows in sums.items()
    }
    out["diff_ci"] = {} if subject is None else _differences(sums, subject, draws, level)
    return out


def subject_differences(
    per_scene: dict[str, dict[str, MetricAccumulator]],
    subject: str,
    n_resamples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> dict:
    """:func:`bootstrap_report`'s ``diff_ci`` for another subject, on the same resamples (the same
    ``seed``): ``{other: {name: {"diff", "ci", "better"}}}``."""
    scenes = sorted(next(iter(per_scene.values())))
    draws = resample_indices(len(scenes), n_resamples, seed)
    return _differences(_headline_sums(per_scene), subject, draws, level)


def _headline_sums(per_scene: dict[str, dict[str, MetricAccumulator]]) -> dict:
    """``{key: {short: per-scene (num, den) or None}}`` of every headline metric."""
    return {
        key: {short: scene_sums(acc, name) for short, (name, _) in HEADLINE.items()}
        for key, acc in per_scene.items()
    }


def _differences(sums: dict, subject: str, draws: np.ndarray, level: float) -> dict:
    """``subject - other`` for every other key: the point difference, its interval, and whether
    the whole interval favours the subject."""
    diffs = {}
    for other, rows in sums.items():
        if other == subject:
            continue
        entry = {}
        for short, (_, higher_better) in HEADLINE.items():
            a, b = sums[subject][short], rows[short]
            if a is None or b is None:
                continue
            ci = interval(replicates(a, draws) - replicates(b, draws), level)
            pa, pb = point(a), point(b)
            entry[short] = {
                "diff": None if pa is None or pb is None else pa - pb,
                "ci": ci,
                "better": bool(ci is not None and (ci[0] > 0 if higher_better else ci[1] < 0)),
            }
        diffs[other] = entry
    return diffs


def point(sums: tuple[np.ndarray, np.ndarray]) -> float | None:
    """The horizon metric over all scenes (what ``MetricAccumulator.result`` gives as ``mean``)."""
    num, den = sums
    v = float(horizon_mean(num.sum(axis=0, keepdims=True), den.sum(axis=0, keepdims=True))[0])
    return v if np.isfinite(v) else None
