"""One scoring pass over a split: every forecaster (trained networks, the references, the ground
truth's own flow) scored per scene with :class:`model.metrics.MetricAccumulator`.

:func:`model.evaluate.evaluate` loads what it scores and assembles the report from the totals and
the per-scene accumulators (the bootstrap's input).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.shards import ShardDataset

from .data import make_loader, to_device
from .metrics import MetricAccumulator, MetricConfig
from .references import FORECASTS

PERSISTENCE = "Persistence (reference)"
PERSISTENCE_THRESHOLDED = "Persistence, S > 0.5 (reference)"
CONSTANT_VELOCITY = "Constant velocity (reference)"
GROUND_TRUTH = "Ground truth (reference)"
#: the reference forecasts: label -> (key, what it predicts, forecast(batch, n_future, grid))
REFERENCES: dict[str, tuple[str, str, Callable[[dict, int, GridSpec], dict]]] = {
    PERSISTENCE: (
        "persistence",
        "veh = S at t, ogm = input O at t, flow = 0, for every tau",
        FORECASTS["persistence"],
    ),
    PERSISTENCE_THRESHOLDED: (
        "persistence_thresholded",
        "veh = [S > 0.5] at t, ogm = input O at t, flow = 0, for every tau",
        FORECASTS["persistence_thresholded"],
    ),
    CONSTANT_VELOCITY: (
        "constant_velocity",
        "O_dyn at t moved by the DOGM's V for tau x 0.5 s, S by the local dynamic velocity (bilinear "
        "splatting); O_unk, O_stat kept; flow = -(local velocity of the landed dynamic mass) x 0.5 s",
        FORECASTS["constant_velocity"],
    ),
}


def thresholded_vehicles(out: dict[str, torch.Tensor], threshold: float) -> dict[str, torch.Tensor]:
    """A network's output with P^veh binarised, ``[P^veh > threshold]``, the rest as it is: the
    network treated as thresholded persistence treats S (a deployed system keeps detections, and
    the soft metrics of a {0, 1} grid are its binary ones)."""
    return {**out, "veh": (out["veh"] > threshold).to(out["veh"].dtype)}


def thresholded_label(label: str, threshold: float) -> str:
    """The report's label of a network's thresholded twin: "Ours, P^veh > 0.5"."""
    return f"{label}, P^veh > {threshold:g}"


def _rows(tensors: dict, idx: list[int], batch_size: int) -> dict[str, torch.Tensor]:
    """The per-sample tensors (first dimension ``batch_size``) at sample indices ``idx``; others
    (names, scalars) are dropped."""
    return {
        k: v[idx] for k, v in tensors.items() if torch.is_tensor(v) and v.ndim and v.shape[0] == batch_size
    }


class SceneScores:
    """One :class:`MetricAccumulator` per (forecaster, scene): the split's totals and the bootstrap's
    per-scene sums from the same batches."""

    def __init__(self, config: MetricConfig) -> None:
        self.config = config
        self.accs: dict[str, dict[str, MetricAccumulator]] = {}

    def update(self, label: str, out: dict, batch: dict, diversity: list[dict] | None = None) -> None:
        """Add ``out`` (a whole batch's forecast), split by the batch's ``scene`` names."""
        scenes = batch["scene"]
        for scene in sorted(set(scenes)):
            idx = [k for k, s in enumerate(scenes) if s == scene]
            acc = self.accs.setdefault(label, {}).setdefault(scene, MetricAccumulator(self.config))
            acc.update(_rows(out, idx, len(scenes)), _rows(batch, idx, len(scenes)))
            if diversity is not None:
                acc.update_diversity([_rows(d, idx, len(scenes)) for d in diversity], "veh")

    def total(self, label: str) -> MetricAccumulator:
        merged = MetricAccumulator(self.config)
        for acc in self.accs[label].values():
            merged.merge(acc)
        return merged


@torch.no_grad()
def score_split(
    forecasters: dict[str, torch.nn.Module],
    data: ShardDataset,
    scores: SceneScores,
    grid: GridSpec,
    device: torch.device,
    batch_size: int = 2,
    samples: int = 0,
    max_batches: int | None = None,
    references: bool = True,
    workers: int = 0,
    seed: int = 0,
    progress: bool = True,
    desc: str = "evaluate",
    veh_threshold: float | None = None,
) -> int:
    """Score every forecaster (label -> network) on ``data`` into ``scores``, one batch at a time.

    :param grid: the store's sample grid (the constant-velocity reference moves mass on it).
    :param samples: K >= 2: also draw K futures per batch from each dogmflow network's present
        distribution and score their diversity (the draws seeded by ``seed``).
    :param references: also score the references (:data:`REFERENCES`) and the ground truth.
    :param veh_threshold: also score each network's output with P^veh binarised there
        (:func:`thresholded_vehicles`), under :func:`thresholded_label`.
    :return: how many batches were scored.
    """
    from tqdm import tqdm

    n_future = int(data[0]["fut_veh"].shape[0])
    torch.manual_seed(seed)  # the latent draws of samples >= 2
    loader = make_loader(data, batch_size, workers)
    total = len(loader) if max_batches is None else min(len(loader), max_batches)
    for k, batch in enumerate(tqdm(loader, total=total, desc=desc, unit="batch", disable=not progress)):
        if k >= total:
            break
        batch = to_device(batch, device)
        for label, model in forecasters.items():
            draws = None
            if samples >= 2 and getattr(model, "arch", "") == "dogmflow":
                draws = model.draw_futures(batch, samples)
            out = model(batch)
            scores.update(label, out, batch, draws)
            if veh_threshold is not None:
                scores.update(
                    thresholded_label(label, veh_threshold), thresholded_vehicles(out, veh_threshold), batch
                )
        if references:
            for label, (_, _, forecast) in REFERENCES.items():
                scores.update(label, forecast(batch, n_future, grid), batch)
            scores.update(GROUND_TRUTH, {"veh": batch["fut_veh"], "flow": batch["fut_flow"]}, batch)
    return total
