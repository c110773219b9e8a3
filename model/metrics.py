"""The paper's evaluation metrics (§V-C, Tables I-III), kinematic feasibility and diversity.

Every metric here is a ratio of two dataset-level sums, kept per future step tau::

    metric_tau = sum over batches of num_tau / sum over batches of den_tau

so a sample whose ground truth is empty adds nothing to either sum and cannot produce a NaN, and
accumulating batch by batch equals one big batch exactly. What each metric sums:

=========================  ===============================  =====================================
metric                     num                              den (its ``support``)
=========================  ===============================  =====================================
soft_iou (P^veh)           sum p g                          sum (p + g - p g)
soft_recall                sum p g                          sum g
soft_recall_dyn            sum p g_dyn                      sum g_dyn
iou (binary, p > 0.5)      TP                               TP + FP + FN
recall / recall_dyn        TP / TP on g_dyn                 positives / dynamic positives
precision                  TP                               TP + FP
flow/epe (metres)          sum |f - f_gt| on g_flow         cells of g_flow (dynamic vehicles
                                                            whose flow is defined, see below)
flow/epe_cells (cells)     the same sum / cell edge         cells of g_flow
flow/undefined_share       cells of g_dyn, not of g_flow    cells of g_dyn
ogm/mse_{unk,stat,dyn}     sum (o - o_gt)^2                 all cells
ped_dyn, cyc_dyn recall    TP of O^dyn or W^dyn > 0.5       dynamic pedestrian / cyclist cells
*_dyn/recall_d_dyn_t0      TP of D^dyn > 0.5 at t (one      dynamic vehicle / pedestrian / cyclist
                           value: W^dyn at t = 0 is D^dyn)  cells at t (``det_dyn_class``)
kinematic_*/{speed,...}    infeasible cells                 judged cells (see model.kinematics)
diversity/*                see :meth:`MetricAccumulator.update_diversity`
=========================  ===============================  =====================================

**Dynamic vehicles** (``g_dyn``): the stored per-frame raster ``fut_veh_dyn`` (schema 2: a vehicle
whose annotated speed exceeds the dynamic-agent speed, rasterised with the vehicle), restricted to
vehicle cells, as the paper defines recall-dynamic. So a vehicle first seen at tau counts as
dynamic there, though it has no backward flow at tau. A batch without ``fut_veh_dyn`` (hand-made
batches; every readable store has it) falls back to ``|fut_flow| > 0.25 m`` (docs/design.md's
0.5 m/s times the 0.5 s step), which calls such a vehicle static; the result's
``dynamic_vehicle_mask`` says which mask was used.

**Where the flow is scored** (``g_flow``): the dynamic-vehicle cells whose backward flow is
defined, ``g_dyn`` and ``fut_flow_valid`` (the vehicle also has a box at tau - 1). A vehicle that
first appears at tau has no origin and its stored flow is 0: scoring it there would punish a right
prediction. ``flow/undefined_share`` gives the share (and, as its support, the count) of the
dynamic-vehicle cells left out. A batch without ``fut_flow_valid`` scores all of ``g_dyn``; the
result's ``flow_mask`` says which was used.

**EPE units**: ``flow/epe`` is in metres, ``flow/epe_cells`` in cells of the grid (``cell_m``,
0.25 m on the paper's grid): the paper's 0.030-0.085 has no unit and is implausibly small in
metres, so both are reported and every table names its unit.

**Kinematic feasibility** (:mod:`model.kinematics`) of the predicted flow is judged on two sets of
cells: ``kinematic_gt``, the cells whose flow the EPE scores (``g_flow``: one denominator for every
architecture), and ``kinematic_pred``, the cells the model itself calls a
moving vehicle (``P^veh > 0.5`` and ``|flow| > 0.25 m``; needs ``veh``), where an infeasible vector
is a claim the model makes. Acceleration and curvature follow a cell to its origin at tau - 1, which
must be in the same set.

**Empty ground truth / union**: where ``den_tau`` is 0 over everything accumulated, the value at
tau is ``None`` (JSON ``null``), never 0 or 1; ``support`` gives every den and ``n_tau_undefined``
counts the nulls. The horizon value ``mean`` is the mean of the defined per-tau values (the paper
averages its scores over the 2.5 s horizon), ``None`` if none is; ``pooled`` is sum num / sum den
over all tau (cell-weighted rather than step-weighted).

Thresholds are strict (``p > 0.5`` is positive), as in torchmetrics; ground-truth masks are
``{0, 1}`` and read as ``> 0.5``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from itertools import combinations

import numpy as np
import torch

from dogmflow.datasets.shards import STEP_S

from .kinematics import KinematicLimits, planar_norm, violations

PROB_KEYS = ("veh", "ogm", "w_veh", "w_dyn", "det")
TRACKED_KEYS = ("veh", "flow", "ogm", "w_veh", "w_dyn", "det")
CLASSES_AT_T = ("veh", "ped", "cyc")  # the channels of det_dyn_class
OGM_NAMES = ("unk", "stat", "dyn")


@dataclass(frozen=True)
class MetricConfig:
    threshold: float = 0.5  # binary metrics: a prediction is positive when > threshold (paper §V-C)
    dynamic_flow_m: float = 0.25  # only for batches without fut_veh_dyn: a GT vehicle cell is then
    #                               dynamic when |fut_flow| exceeds this (0.5 m/s x 0.5 s per step)
    dt_s: float = STEP_S  # one future step
    cell_m: float = 0.25  # cell edge of the grid, metres: flow/epe_cells = flow/epe / cell_m
    limits: KinematicLimits = field(default_factory=KinematicLimits)

    def to_dict(self) -> dict:
        return asdict(self)


DYNAMIC_FROM_RASTER = "fut_veh_dyn"
DYNAMIC_FROM_FLOW = "|fut_flow| > dynamic_flow_m (no fut_veh_dyn in the batch)"
FLOW_DEFINED = "fut_flow_valid"
FLOW_ON_ALL_DYNAMIC = "every dynamic vehicle cell (no fut_flow_valid in the batch)"


def dynamic_vehicle_mask(batch: Mapping[str, torch.Tensor], dynamic_flow_m: float = 0.25) -> torch.Tensor:
    """Ground-truth dynamic-vehicle cells of the futures (see the module docstring).

    :param batch: with ``fut_veh <B, T, H, W>`` {0, 1} and ``fut_veh_dyn <B, T, H, W>`` {0, 1};
        without ``fut_veh_dyn``, ``fut_flow <B, T, 2, H, W>`` (metres) and the flow threshold.
    :return: <torch.bool: B, T, H, W>.
    """
    veh = batch["fut_veh"] > 0.5
    if DYNAMIC_FROM_RASTER in batch:
        return veh & (batch[DYNAMIC_FROM_RASTER] > 0.5)
    return veh & (planar_norm(batch["fut_flow"], 2) > dynamic_flow_m)


def flow_scored_mask(batch: Mapping[str, torch.Tensor], gt_dyn: torch.Tensor) -> torch.Tensor:
    """<torch.bool: B, T, H, W> the cells whose flow is scored: ``gt_dyn`` where the flow is defined
    (``fut_flow_valid``), all of ``gt_dyn`` in a batch without it."""
    if FLOW_DEFINED in batch:
        return gt_dyn & (batch[FLOW_DEFINED] > 0.5)
    return gt_dyn


def _ratio(num: float, den: float) -> float | None:
    return float(num / den) if den > 0 else None


class MetricAccumulator:
    """Dataset-level sums of every metric, per tau; ``update`` per batch, ``result`` at the end.

    The metrics computed follow the keys of ``out`` (an architecture returns the subset it
    predicts): ``veh`` -> vehicle soft and binary metrics; ``w_veh`` -> binary metrics of W^veh and,
    with ``veh``, of W^veh P^veh; ``flow`` -> EPE and kinematic feasibility; ``ogm`` -> MSE and
    agent-agnostic recall in O^dyn; ``w_dyn`` -> agent-agnostic recall in W^dyn. The key set must
    be the same in every update. Sums live on the CPU in float64 (any input device).
    """

    def __init__(self, config: MetricConfig = MetricConfig()) -> None:
        self.config = config
        self._num: dict[str, torch.Tensor] = {}
        self._den: dict[str, torch.Tensor] = {}
        self._keys: frozenset[str] | None = None
        self.n_samples = 0
        self.n_diversity_batches = 0
        self.dynamic_masks: set[str] = set()  # which dynamic-vehicle mask the batches had
        self.flow_masks: set[str] = set()  # and which flow mask

    # -- accumulation ---------------------------------------------------------------------------
    def _add(self, name: str, num: torch.Tensor, den: torch.Tensor) -> None:
        """Add per-tau sums ``<T>`` (any device and dtype) to metric ``name``."""
        num, den = num.detach().to("cpu", torch.float64), den.detach().to("cpu", torch.float64)
        if name in self._num:
            if self._num[name].shape != num.shape:
                raise ValueError(
                    f"{name}: {num.shape[0]} future steps, earlier batches had {self._num[name].shape[0]}"
                )
            self._num[name] += num
            self._den[name] += den
        else:
            self._num[name], self._den[name] = num.clone(), den.clone()

    def _binary(self, name: str, pred: torch.Tensor, gt: torch.Tensor, gt_dyn: torch.Tensor) -> None:
        b = pred > self.config.threshold
        tp = (b & gt).sum(dim=(0, 2, 3))
        fp = (b & ~gt).sum(dim=(0, 2, 3))
        pos = gt.sum(dim=(0, 2, 3))
        self._add(f"{name}/iou", tp, pos + fp)  # TP + FP + FN = positives + FP
        self._add(f"{name}/recall", tp, pos)
        self._add(f"{name}/precision", tp, tp + fp)
        self._add(f"{name}/recall_dyn", (b & gt_dyn).sum(dim=(0, 2, 3)), gt_dyn.sum(dim=(0, 2, 3)))

    def _kinematic(self, name: str, flow: torch.Tensor, mask: torch.Tensor) -> None:
        for test, (bad, defined) in violations(flow, self.config.limits, mask).items():
            judged = mask & defined
            self._add(f"{name}/{test}", (bad & judged).sum(dim=(0, 2, 3)), judged.sum(dim=(0, 2, 3)))

    def update(self, out: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor]) -> None:
        """Add one batch.

        :param out: the architecture's output (``model/__init__.py``): any of ``veh <B,T,H,W>``,
            ``flow <B,T,2,H,W>`` (metres), ``ogm <B,T,3,H,W>``, ``w_veh``, ``w_dyn <B,T,H,W>``,
            ``det <B,2,H,W>`` (D^veh, D^dyn at t); probabilities in [0, 1]. Other keys are ignored.
        :param batch: the collated batch with ``fut_veh``, ``fut_flow``, ``fut_ogm``, ``fut_ped``,
            ``fut_cyc`` (those the outputs need); ``fut_veh_dyn <B,T,H,W>`` and ``det_dyn_class
            <B,3,H,W>`` when the store has them (the dynamic-vehicle mask; recall at t = 0).
        """
        keys = frozenset(k for k in TRACKED_KEYS if k in out)
        if not keys - {"det"}:
            raise ValueError(f"out has none of veh, flow, ogm, w_veh, w_dyn (keys: {sorted(out)})")
        if self._keys is not None and keys != self._keys:
            raise ValueError(f"out keys changed between updates: {sorted(self._keys)} then {sorted(keys)}")
        out, batch = _checked(out, batch, keys)
        self._keys = keys
        cfg = self.config
        gt = batch["fut_veh"] > 0.5
        gt_dyn = dynamic_vehicle_mask(batch, cfg.dynamic_flow_m)
        self.dynamic_masks.add(DYNAMIC_FROM_RASTER if DYNAMIC_FROM_RASTER in batch else DYNAMIC_FROM_FLOW)
        g = gt.to(batch["fut_flow"].dtype)
        red = (0, 2, 3)

        if "veh" in keys:
            p = out["veh"]
            pg = (p * g).sum(dim=red)
            self._add("veh/soft_iou", pg, (p + g - p * g).sum(dim=red))
            self._add("veh/soft_recall", pg, g.sum(dim=red))
            self._add("veh/soft_recall_dyn", (p * gt_dyn).sum(dim=red), gt_dyn.sum(dim=red))
            self._binary("veh", p, gt, gt_dyn)
        if "w_veh" in keys:
            self._binary("w_veh", out["w_veh"], gt, gt_dyn)
            if "veh" in keys:
                self._binary("w_veh_p_veh", out["w_veh"] * out["veh"], gt, gt_dyn)
        if "flow" in keys:
            scored = flow_scored_mask(batch, gt_dyn)
            self.flow_masks.add(FLOW_DEFINED if FLOW_DEFINED in batch else FLOW_ON_ALL_DYNAMIC)
            epe = planar_norm(out["flow"] - batch["fut_flow"], 2)
            self._add("flow/epe", (epe * scored).sum(dim=red), scored.sum(dim=red))
            self._add("flow/epe_cells", (epe * scored).sum(dim=red) / cfg.cell_m, scored.sum(dim=red))
            self._add("flow/undefined_share", (gt_dyn & ~scored).sum(dim=red), gt_dyn.sum(dim=red))
            self._kinematic("kinematic_gt", out["flow"], scored)
            if "veh" in keys:
                moving = (out["veh"] > cfg.threshold) & (planar_norm(out["flow"], 2) > cfg.dynamic_flow_m)
                self._kinematic("kinematic_pred", out["flow"], moving)
        if "ogm" in keys:
            sq = (out["ogm"] - batch["fut_ogm"]) ** 2
            B, T, _, H, W = sq.shape
            cells = torch.full((T,), float(B * H * W), dtype=sq.dtype)
            for c, name in enumerate(OGM_NAMES):
                self._add(f"ogm/mse_{name}", sq[:, :, c].sum(dim=red), cells)
        for agent in ("ped", "cyc"):
            dyn = batch[f"fut_{agent}"][:, :, 1] > 0.5 if ("ogm" in keys or "w_dyn" in keys) else None
            for key, grid in (
                ("o_dyn", out["ogm"][:, :, 2] if "ogm" in keys else None),
                ("w_dyn", out.get("w_dyn")),
            ):
                if grid is not None:
                    hit = (grid > cfg.threshold) & dyn
                    self._add(f"{agent}_dyn/recall_{key}", hit.sum(dim=red), dyn.sum(dim=red))
        if "det" in keys and "det_dyn_class" in batch:  # t = 0: W^dyn_0 is D^dyn (Fig. 7's first point)
            d_dyn = out["det"][:, 1] > cfg.threshold
            for k, agent in enumerate(CLASSES_AT_T):
                true = batch["det_dyn_class"][:, k] > 0.5
                hit = (d_dyn & true).sum().reshape(1)
                self._add(f"{agent}_dyn/recall_d_dyn_t0", hit, true.sum().reshape(1))
        self.n_samples += int(gt.shape[0])

    def update_diversity(self, samples: list[Mapping[str, torch.Tensor]], key: str = "veh") -> None:
        """Add K >= 2 sampled futures of one batch (e.g. K latent draws of the same inputs).

        Two scores of ``out[key] <B, T, H, W>`` across the K samples, per tau:
        ``diversity/{key}_1_minus_iou``: pooled mean pairwise 1 - IoU of the binarised grids
        (sum over pairs of |a xor b| / sum over pairs of |a or b|; 0 when all samples agree,
        ``None`` when no sample predicts anything); ``diversity/{key}_std``: mean per-cell
        standard deviation (population, over K) of the probabilities over all cells, and
        ``diversity/{key}_std_occupied`` over the cells some sample calls occupied (> threshold),
        because the empty background would otherwise drown the score.
        """
        if len(samples) < 2:
            raise ValueError(f"diversity needs at least 2 samples, got {len(samples)}")
        grids = []
        for k, s in enumerate(samples):
            if key not in s:
                raise ValueError(f"sample {k} has no {key!r} (keys: {sorted(s)})")
            grids.append(s[key])
        shape = grids[0].shape
        if any(g.shape != shape for g in grids) or len(shape) != 4:
            raise ValueError(
                f"samples' {key!r} must all be <B, T, H, W>, got {[tuple(g.shape) for g in grids]}"
            )
        stack = torch.stack([g.detach() for g in grids]).to(
            torch.float32 if grids[0].device.type == "mps" else torch.float64
        )
        if not torch.isfinite(stack).all():
            raise ValueError(f"samples' {key!r} contain NaN or inf")
        red = (0, 2, 3)
        b = stack > self.config.threshold
        xor = sum((b[i] ^ b[j]).sum(dim=red) for i, j in combinations(range(len(samples)), 2))
        union = sum((b[i] | b[j]).sum(dim=red) for i, j in combinations(range(len(samples)), 2))
        self._add(f"diversity/{key}_1_minus_iou", xor, union)
        std = stack.std(dim=0, unbiased=False)
        B, T, H, W = shape
        self._add(f"diversity/{key}_std", std.sum(dim=red), torch.full((T,), float(B * H * W)))
        occupied = b.any(dim=0)
        self._add(f"diversity/{key}_std_occupied", (std * occupied).sum(dim=red), occupied.sum(dim=red))
        self.n_diversity_batches += 1

    def merge(self, other: MetricAccumulator) -> None:
        """Add another accumulator's sums (e.g. one per worker)."""
        for name in other._num:
            self._add(name, other._num[name], other._den[name])
        self.n_samples += other.n_samples
        self.n_diversity_batches += other.n_diversity_batches
        self.dynamic_masks |= other.dynamic_masks
        self.flow_masks |= other.flow_masks

    # -- results --------------------------------------------------------------------------------
    def sums(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(num, den) <np.float64: T> of metric ``name`` (copies), None if it was never added."""
        if name not in self._num:
            return None
        return self._num[name].numpy().copy(), self._den[name].numpy().copy()

    def result(self) -> dict:
        """JSON-serialisable results:
        ``metrics[name] = {mean, pooled, per_tau, support, n_tau_undefined}``."""
        metrics = {}
        for name in sorted(self._num):
            num, den = self._num[name].tolist(), self._den[name].tolist()
            per_tau = [_ratio(n, d) for n, d in zip(num, den)]
            defined = [v for v in per_tau if v is not None]
            metrics[name] = {
                "mean": float(math.fsum(defined) / len(defined)) if defined else None,
                "pooled": _ratio(math.fsum(num), math.fsum(den)),
                "per_tau": per_tau,
                "support": den,
                "n_tau_undefined": len(per_tau) - len(defined),
            }
        n_tau = max((len(v) for v in self._num.values()), default=0)
        return {
            "n_samples": self.n_samples,
            "n_diversity_batches": self.n_diversity_batches,
            "tau_s": [self.config.dt_s * (k + 1) for k in range(n_tau)],
            "config": self.config.to_dict(),
            "dynamic_vehicle_mask": " + ".join(sorted(self.dynamic_masks)) or None,
            "flow_mask": " + ".join(sorted(self.flow_masks)) or None,
            "metrics": metrics,
        }


def diversity(
    samples: list[Mapping[str, torch.Tensor]], key: str = "veh", config: MetricConfig = MetricConfig()
) -> dict:
    """Diversity scores of K sampled futures of one batch (:meth:`MetricAccumulator.update_diversity`).

    :return: ``{name: {mean, pooled, per_tau, support, n_tau_undefined}}``.
    """
    acc = MetricAccumulator(config)
    acc.update_diversity(samples, key)
    return acc.result()["metrics"]


def _checked(
    out: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor], keys: frozenset[str]
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Shapes, ranges and finiteness at the boundary; returns float tensors on one device."""
    if "fut_veh" not in batch or "fut_flow" not in batch:
        raise ValueError("batch needs fut_veh and fut_flow (the vehicle and dynamic-vehicle ground truth)")
    B, T, H, W = batch["fut_veh"].shape
    device = out[next(iter(sorted(keys)))].device
    dtype = torch.float32 if device.type == "mps" else torch.float64  # exact-enough sums everywhere else
    need = {"fut_veh": (B, T, H, W), "fut_flow": (B, T, 2, H, W)}
    for optional in (DYNAMIC_FROM_RASTER, FLOW_DEFINED):
        if optional in batch:
            need[optional] = (B, T, H, W)
    if "ogm" in keys:
        need["fut_ogm"] = (B, T, 3, H, W)
    if "ogm" in keys or "w_dyn" in keys:
        need["fut_ped"] = need["fut_cyc"] = (B, T, 2, H, W)
    if "det" in keys and "det_dyn_class" in batch:
        need["det_dyn_class"] = (B, len(CLASSES_AT_T), H, W)
    gt = {}
    for name, shape in need.items():
        if name not in batch:
            raise ValueError(f"batch has no {name!r}, needed for outputs {sorted(keys)}")
        if tuple(batch[name].shape) != shape:
            raise ValueError(f"batch[{name!r}] must be {shape}, got {tuple(batch[name].shape)}")
        gt[name] = batch[name].to(device=device, dtype=dtype)
    shapes = {
        "veh": (B, T, H, W),
        "w_veh": (B, T, H, W),
        "w_dyn": (B, T, H, W),
        "flow": (B, T, 2, H, W),
        "ogm": (B, T, 3, H, W),
        "det": (B, 2, H, W),
    }
    pred = {}
    for name in keys:
        x = out[name].detach()
        if tuple(x.shape) != shapes[name]:
            raise ValueError(
                f"out[{name!r}] must be {shapes[name]} (from batch fut_veh), got {tuple(x.shape)}"
            )
        x = x.to(device=device, dtype=dtype)
        if not torch.isfinite(x).all():
            raise ValueError(f"out[{name!r}] contains NaN or inf")
        if name in PROB_KEYS and (x.min() < -1e-4 or x.max() > 1 + 1e-4):
            raise ValueError(
                f"out[{name!r}] must hold probabilities in [0, 1], got [{x.min():.4g}, {x.max():.4g}]"
            )
        pred[name] = x
    return pred, gt
