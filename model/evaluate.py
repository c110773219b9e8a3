"""``dogmflow evaluate``: the paper's Tables I and II (and more) for trained checkpoints.

Every checkpoint, a persistence reference and the ground truth's own flow are scored in one pass
over a split with :class:`model.metrics.MetricAccumulator`; horizon figures are each metric's
``mean`` (the mean of its defined per-tau values, as the paper averages over 2.5 s). Output::

    OUT/metrics.json   everything: per network the accumulator's result (per tau, support),
                       its checkpoint and config; the store, split and tau in seconds
    OUT/tables.md      Table I, Table II, "beyond the paper" and per-tau tables
    OUT/table_1.csv    Table I  (MSE columns x 1e-2, as printed)
    OUT/table_2.csv    Table II

References (``kind: "reference"`` in metrics.json):

* **Persistence**: the present repeated, from the inputs alone: ``veh_tau = S_t``,
  ``ogm_tau = O_t`` (the input DOGM at t), ``flow_tau = 0``; the score any forecaster must beat.
* **Ground truth**: the true vehicles and flow scored as a prediction; only its kinematic
  infeasibility is shown (how often real, annotated motion breaks the limits).

**The S source.** The input channel S is the LSS vehicle segmentation in the paper. A store whose S
is the ground-truth vehicle raster (``s_source`` ``gt``, or ``mixed`` when some scenes lacked LSS
output) makes D^veh trivial and inflates every vehicle metric, so :func:`evaluate` refuses it
unless ``allow_gt_s`` (``--allow-gt-s``), and every table's title names the S source.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field

import torch

from dogmflow.datasets.grid import SAMPLE_GRID, sample_grid_from
from dogmflow.datasets.shards import store_grid

from .checkpoint import check_trained_grid, load_config, resolve_checkpoint
from .config import ForecastConfig
from .metrics import MetricAccumulator, MetricConfig

PERSISTENCE = "Persistence (reference)"
GROUND_TRUTH = "Ground truth (reference)"
DASH = "–"
REFUSED_S = ("gt", "mixed")


def store_s_source(store: str) -> dict:
    """``{"kind": "lss" | "gt" | "mixed" | "unknown", "recorded": ...}`` from the store's config.

    ``recorded`` is the store's ``config.s_source`` as written by ``dogmflow shards`` (a dict with
    ``source`` for LSS / mixed, a text starting "ground-truth" for the vehicle raster); ``unknown``
    when the store does not record it (hand-made stores).
    """
    from dogmflow.datasets.shards import open_store

    recorded = (open_store(store).attrs.get("config") or {}).get("s_source")
    if isinstance(recorded, dict) and recorded.get("source") in ("lss", "mixed"):
        kind = recorded["source"]
    elif isinstance(recorded, str) and recorded.lower().startswith(("ground-truth", "gt")):
        kind = "gt"
    elif isinstance(recorded, str) and recorded.lower().startswith("lss"):
        kind = "lss"
    else:
        kind = "unknown"
    return {"kind": kind, "recorded": recorded}


def s_source_label(info: dict | None) -> str:
    """'S from LSS' / 'S = ground-truth vehicles' / ... for table titles."""
    kind = (info or {}).get("kind", "unknown")
    return {
        "lss": "S from LSS",
        "gt": "S = ground-truth vehicle raster (--allow-gt-s)",
        "mixed": "S mixed: LSS and ground-truth scenes (--allow-gt-s)",
    }.get(kind, "S source not recorded by the store")


def check_s_source(store: str, allow_gt_s: bool) -> dict:
    """The store's S source (:func:`store_s_source`); raises for ``gt`` / ``mixed`` unless allowed."""
    info = store_s_source(store)
    if info["kind"] in REFUSED_S and not allow_gt_s:
        raise ValueError(
            f"{store}: the input S is {'the ground-truth raster' if info['kind'] == 'gt' else 'mixed'}"
            f" (config s_source: {info['recorded']!r}), which makes D^veh trivial and inflates the vehicle "
            "metrics; build the store with dogmflow shards --s-source lss, or pass --allow-gt-s to score it "
            "anyway (the tables then say so)"
        )
    return info


def metric_config_for(store: str) -> MetricConfig:
    """The metric settings of a store's grid (the EPE's cell unit, the kinematic tests' cells)."""
    from dataclasses import replace

    cell = store_grid(store).resolution
    base = MetricConfig()
    return replace(base, cell_m=cell, limits=replace(base.limits, resolution_m=cell))


# -- tables ---------------------------------------------------------------------------------------
@dataclass
class Table:
    """A table of rows ``(label, cells)``; a cell is a float, ``None`` (printed ``–``) or text."""

    title: str
    columns: list[str]  # header, the row label's column first
    rows: list[tuple[str, list]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    digits: int = 3

    def _text(self, v) -> str:
        if v is None:
            return DASH
        return f"{v:.{self.digits}f}" if isinstance(v, float) else str(v)

    def markdown(self) -> str:
        lines = [
            f"### {self.title}",
            "",
            "| " + " | ".join(self.columns) + " |",
            "|" + "|".join(["---"] + [":---:"] * (len(self.columns) - 1)) + "|",
        ]
        lines += [
            "| " + " | ".join([label] + [self._text(v) for v in cells]) + " |" for label, cells in self.rows
        ]
        if self.notes:
            lines += [""] + [f"*{n}*  " for n in self.notes]
        return "\n".join(lines) + "\n"

    def write_csv(self, path: str) -> None:
        """Full-precision numbers; a null is an empty field."""
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            for label, cells in self.rows:
                w.writerow(
                    [label] + ["" if v is None else (repr(v) if isinstance(v, float) else v) for v in cells]
                )


def metric(result: dict, name: str, scale: float = 1.0, which: str = "mean") -> float | None:
    """The horizon figure (``mean``) of metric ``name`` in an accumulator result, or None."""
    entry = result["metrics"].get(name)
    if entry is None or entry[which] is None:
        return None
    return float(entry[which]) * scale


def _null_note(table: Table, undefined: list[str]) -> None:
    text = f"{DASH}: not predicted by that network"
    if undefined:
        text += (
            "; or undefined because the split has no ground-truth cells of that kind (support 0 at every "
            f"tau; see metrics.json): {', '.join(sorted(set(undefined)))}"
        )
    table.notes.append(text + ".")


def _cells(result: dict, names: list[tuple[str, float]], undefined: list[str]) -> list:
    cells = []
    for name, scale in names:
        v = metric(result, name, scale)
        if v is None and name in result["metrics"]:
            undefined.append(name)
        cells.append(v)
    return cells


TABLE_1 = [
    ("veh/soft_iou", 1.0),
    ("veh/soft_recall", 1.0),
    ("veh/soft_recall_dyn", 1.0),
    ("flow/epe", 1.0),
    ("flow/epe_cells", 1.0),
    ("ogm/mse_unk", 100.0),
    ("ogm/mse_dyn", 100.0),
    ("ogm/mse_stat", 100.0),
]
BINARY = ["iou", "recall", "recall_dyn"]
VEHICLE_GRIDS = [("veh", "P^veh"), ("w_veh_p_veh", "W^veh·P^veh"), ("w_veh", "W^veh")]
BEYOND = [
    ("ped_dyn/recall_o_dyn", 1.0),
    ("ped_dyn/recall_w_dyn", 1.0),
    ("cyc_dyn/recall_o_dyn", 1.0),
    ("cyc_dyn/recall_w_dyn", 1.0),
    ("kinematic_pred/any", 1.0),
    ("kinematic_gt/any", 1.0),
    ("diversity/veh_1_minus_iou", 1.0),
    ("diversity/veh_std_occupied", 1.0),
]
PER_TAU = [
    "veh/soft_iou",
    "veh/soft_recall",
    "veh/soft_recall_dyn",
    "veh/recall",
    "w_veh/recall",
    "w_veh/recall_dyn",
    "flow/epe",
    "flow/epe_cells",
    "ogm/mse_unk",
    "ogm/mse_dyn",
    "ogm/mse_stat",
    "ped_dyn/recall_o_dyn",
    "ped_dyn/recall_w_dyn",
]


def epe_cells_header(cell_m: float) -> str:
    return f"EPE (cells of {cell_m:g} m) ↓"


def table_1(networks: dict, s_label: str = "", cell_m: float = 0.25) -> Table:
    """Table I: vehicles (soft), dynamic vehicles, EPE (m and cells) and DOGM MSE x 1e-2, horizon means."""
    t = Table(
        _titled("Table I: vehicle, flow and DOGM prediction (mean over the horizon)", s_label),
        [
            "Network",
            "soft-IoU ↑",
            "soft-recall ↑",
            "soft-recall dynamic ↑",
            "EPE (m) ↓",
            epe_cells_header(cell_m),
            "MSE unknown ×1e-2 ↓",
            "MSE dynamic ×1e-2 ↓",
            "MSE static ×1e-2 ↓",
        ],
    )
    undefined: list[str] = []
    for label, net in networks.items():
        if net["kind"] == "network" or label == PERSISTENCE:
            t.rows.append((label, _cells(net["result"], TABLE_1, undefined)))
    _null_note(t, undefined)
    return t


def table_2(networks: dict, s_label: str = "") -> Table:
    """Table II: binary IoU / recall / recall-dynamic (p > 0.5); Ours: P^veh, W^veh P^veh, W^veh."""
    t = Table(
        _titled(
            "Table II: vehicle prediction as binary classification (p > 0.5, mean over the horizon)", s_label
        ),
        ["Network", "IoU ↑", "Recall ↑", "Recall-Dynamic ↑"],
    )
    undefined: list[str] = []
    for label, net in networks.items():
        if not (net["kind"] == "network" or label == PERSISTENCE):
            continue
        grids = [(k, name) for k, name in VEHICLE_GRIDS if f"{k}/iou" in net["result"]["metrics"]]
        for key, name in grids:
            row = f"{label} {name}" if net.get("arch") == "dogmflow" else label
            t.rows.append((row, _cells(net["result"], [(f"{key}/{m}", 1.0) for m in BINARY], undefined)))
    _null_note(t, undefined)
    return t


def table_beyond(networks: dict, s_label: str = "") -> Table:
    """Agent-agnostic recall, kinematic infeasibility and diversity (not in the paper's tables)."""
    t = Table(
        _titled("Beyond the paper: agent-agnostic recall, kinematic infeasibility, diversity", s_label),
        [
            "Network",
            "Ped R-dyn O^dyn ↑",
            "Ped R-dyn W^dyn ↑",
            "Cyc R-dyn O^dyn ↑",
            "Cyc R-dyn W^dyn ↑",
            "infeasible flow, predicted moving cells ↓",
            "infeasible flow, true dynamic cells ↓",
            "diversity 1-IoU (K samples)",
            "diversity std (occupied)",
        ],
    )
    undefined: list[str] = []
    for label, net in networks.items():
        t.rows.append((label, _cells(net["result"], BEYOND, undefined)))
    _null_note(t, undefined)
    t.notes.append(
        "Infeasible: share of cells whose implied speed, acceleration or curvature exceeds the vehicle "
        "limits (model.kinematics); the ground-truth row scores the annotated flow itself. Diversity: over "
        "K draws of z (evaluate --samples K), pairwise 1 - IoU of P^veh > 0.5 and the per-cell std."
    )
    return t


#: the unit of each per-tau metric, printed with its name
PER_TAU_UNITS = {"flow/epe": "m", "flow/epe_cells": "cells"}


def _with_unit(name: str) -> str:
    unit = "×1e-2" if name.startswith("ogm/") else PER_TAU_UNITS.get(name)
    return f"{name} ({unit})" if unit else name


def table_per_tau(networks: dict, tau_s: list[float], s_label: str = "") -> Table:
    """The main metrics at each future step (MSE x 1e-2; each metric's unit beside its name)."""
    t = Table(
        _titled("Per future step tau (MSE ×1e-2)", s_label),
        ["Network", "metric (unit)"] + [f"τ={s:.1f} s" for s in tau_s] + ["mean"],
    )
    for label, net in networks.items():
        if net["kind"] != "network" and label != PERSISTENCE:
            continue
        for name in PER_TAU:
            entry = net["result"]["metrics"].get(name)
            if entry is None:
                continue
            scale = 100.0 if name.startswith("ogm/") else 1.0
            values = [None if v is None else v * scale for v in entry["per_tau"]]
            t.rows.append((label, [_with_unit(name)] + values + [metric(net["result"], name, scale)]))
    t.notes.append(f"{DASH}: no ground-truth cells of that kind at that tau (support 0).")
    return t


def _titled(title: str, s_label: str) -> str:
    return f"{title}; {s_label}" if s_label else title


def grid_label(grid: dict | None) -> str:
    """'grid 120 x 120 at 0.5 m (60 m)' for table titles: a preset's figures are not the paper's."""
    g = sample_grid_from(grid)
    preset = "" if g == SAMPLE_GRID else ", not the paper's 240 x 240 at 0.25 m"
    return f"grid {g.rows} x {g.cols} at {g.resolution:g} m ({g.rows * g.resolution:g} m{preset})"


def all_tables(report: dict) -> dict[str, Table]:
    nets = report["networks"]
    s_label = s_source_label(report.get("s_source")) + "; " + grid_label(report.get("grid"))
    cell_m = float(report.get("metric_config", {}).get("cell_m", 0.25))
    return {
        "table_1": table_1(nets, s_label, cell_m),
        "table_2": table_2(nets, s_label),
        "beyond": table_beyond(nets, s_label),
        "per_tau": table_per_tau(nets, report["tau_s"], s_label),
        "training": table_training(nets, s_label),
    }


def table_training(networks: dict, s_label: str = "") -> Table:
    """What each network's checkpoint trained: optimizer steps, epochs and wall minutes."""
    t = Table(
        _titled("Training of each evaluated checkpoint", s_label),
        ["Network", "steps", "epochs done", "wall time (min)"],
    )
    for label, net in networks.items():
        if net["kind"] == "network":
            trained = net.get("trained") or {}
            t.rows.append((label, [trained.get("steps"), trained.get("epoch"), trained.get("minutes")]))
    t.notes.append("Minutes of training and validation, counted across resumes (trainer_state.json).")
    return t


# -- networks and references ----------------------------------------------------------------------
def network_label(cfg: ForecastConfig) -> str:
    """The paper's name of a configuration: "PredNet (4 ch)", "PredRNN (6 ch)", "Ours"."""
    if cfg.arch == "dogmflow":
        return "Ours"
    names = {"prednet": "PredNet", "predrnn": "PredRNN"}
    if cfg.arch not in names:
        raise ValueError(f"unknown architecture {cfg.arch!r}")
    return f"{names[cfg.arch]} ({int(cfg.baseline.get('frame_channels', 4))} ch)"


def _unique_labels(checkpoints: list[str], cfgs: list[ForecastConfig]) -> list[str]:
    """Paper labels; a label two checkpoints share gets the run folder (then the step) appended."""
    labels = [network_label(c) for c in cfgs]
    folders = [resolve_checkpoint(c) for c in checkpoints]
    runs = [os.path.basename(os.path.dirname(os.path.dirname(f))) or os.path.basename(f) for f in folders]
    out = [f"{lab} ({run})" if labels.count(lab) > 1 else lab for lab, run in zip(labels, runs)]
    out = [f"{lab} {os.path.basename(f)}" if out.count(lab) > 1 else lab for lab, f in zip(out, folders)]
    return [
        f"{lab} #{k + 1}" if out.count(lab) > 1 else lab for k, lab in enumerate(out)
    ]  # one checkpoint twice


def _trained(folder: str) -> dict:
    """How long a checkpoint trained: ``{"steps", "epoch", "minutes"}`` from its trainer state."""
    from dogmflow.datasets.publish import TRAINER_STATE

    try:
        with open(os.path.join(folder, TRAINER_STATE)) as f:
            state = json.load(f)
    except (OSError, ValueError):
        return {}
    return {
        "steps": state.get("step"),
        "epoch": state.get("epoch"),
        # checkpoints from before the wall-time count have none
        "minutes": round(float(state["seconds"]) / 60.0, 2) if "seconds" in state else None,
    }


def persistence_forecast(batch: dict, n_future: int) -> dict[str, torch.Tensor]:
    """The present repeated: ``veh <B, T, H, W>`` = S at t, ``ogm <B, T, 3, H, W>`` = input O at t,
    ``flow <B, T, 2, H, W>`` = 0 (metres), from ``inputs <B, 3, 6, H, W>`` alone."""
    x = batch["inputs"][:, -1]
    B, _, H, W = x.shape
    return {
        "veh": x[:, 5:6].expand(B, n_future, H, W).clamp(0, 1),
        "ogm": x[:, None, :3].expand(B, n_future, 3, H, W).clamp(0, 1),
        "flow": torch.zeros(B, n_future, 2, H, W, dtype=x.dtype, device=x.device),
    }


@torch.no_grad()
def evaluate(
    checkpoints: list[str],
    store: str,
    out_dir: str,
    split: str = "val",
    batch_size: int = 2,
    samples: int = 0,
    max_batches: int | None = None,
    persistence: bool = True,
    progress: bool = True,
    workers: int = 0,
    device: str | None = None,
    seed: int = 0,
    allow_gt_s: bool = False,
) -> dict:
    """Score ``checkpoints`` (run or checkpoint folders) on ``store``'s ``split``; write the report.

    :param samples: K >= 2: also draw K futures per batch from the present distribution (Ours only)
        and score their diversity; 0: none.
    :param max_batches: stop after this many batches (None: the whole split).
    :param persistence: add the persistence and ground-truth references.
    :param allow_gt_s: score a store whose S is the ground-truth raster (``gt`` / ``mixed``);
        refused otherwise (:func:`check_s_source`).
    :return: the content of ``metrics.json``, plus ``files`` (the paths written).
    """
    from tqdm import tqdm

    from dogmflow.datasets.shards import ShardDataset

    from .data import make_loader, to_device
    from .predict import load_forecaster

    if not checkpoints and not persistence:
        raise ValueError("nothing to evaluate: no checkpoints and no persistence reference")
    if samples == 1 or samples < 0:
        raise ValueError(f"--samples must be 0 or at least 2 (diversity compares draws), got {samples}")
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    s_source = check_s_source(store, allow_gt_s)
    metric_config = metric_config_for(store)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    grid = store_grid(store)
    for c in checkpoints:
        check_trained_grid(c, grid)
    cfgs = [load_config(c) for c in checkpoints]
    models = [load_forecaster(c, device) for c in checkpoints]
    labels = _unique_labels(checkpoints, cfgs)
    data = ShardDataset(store, split)
    if len(data) == 0:
        raise ValueError(f"split {split!r} of {store} has no samples")
    n_future = int(data[0]["fut_veh"].shape[0])
    accs = {lab: MetricAccumulator(metric_config) for lab in labels}
    if persistence:
        accs[PERSISTENCE], accs[GROUND_TRUTH] = (
            MetricAccumulator(metric_config),
            MetricAccumulator(metric_config),
        )
    torch.manual_seed(seed)  # the latent draws of --samples
    loader = make_loader(data, batch_size, workers)
    total = len(loader) if max_batches is None else min(len(loader), max_batches)
    for k, batch in enumerate(
        tqdm(loader, total=total, desc=f"evaluate {split}", unit="batch", disable=not progress)
    ):
        if k >= total:
            break
        batch = to_device(batch, device)
        for lab, model in zip(labels, models):
            accs[lab].update(model(batch), batch)
            if samples >= 2 and getattr(model, "arch", "") == "dogmflow":
                accs[lab].update_diversity(model.draw_futures(batch, samples), "veh")
        if persistence:
            accs[PERSISTENCE].update(persistence_forecast(batch, n_future), batch)
            accs[GROUND_TRUTH].update({"veh": batch["fut_veh"], "flow": batch["fut_flow"]}, batch)

    networks: dict[str, dict] = {}
    for lab, ckpt, cfg in zip(labels, checkpoints, cfgs):
        folder = resolve_checkpoint(ckpt)
        networks[lab] = {
            "kind": "network",
            "arch": cfg.arch,
            "checkpoint": os.path.abspath(folder),
            "trained": _trained(folder),
            "config": cfg.to_dict(),
            "result": accs[lab].result(),
        }
    if persistence:
        networks[PERSISTENCE] = {
            "kind": "reference",
            "arch": "persistence",
            "result": accs[PERSISTENCE].result(),
            "description": "veh = S at t, ogm = input O at t, flow = 0, for every tau",
        }
        networks[GROUND_TRUTH] = {
            "kind": "reference",
            "arch": "ground_truth",
            "result": accs[GROUND_TRUTH].result(),
            "description": "the true vehicles and flow scored as a prediction",
        }
    first = next(iter(networks.values()))["result"]
    report = {
        "store": os.path.abspath(store),
        "split": split,
        "s_source": s_source,
        "grid": grid.to_dict(),
        "dynamic_vehicle_mask": first.get("dynamic_vehicle_mask"),
        "checkpoints": [os.path.abspath(c) for c in checkpoints],
        "batches": total,
        "samples": samples,
        "n_samples": first["n_samples"],
        "tau_s": first["tau_s"],
        "metric_config": first["config"],
        "networks": networks,
    }
    report["files"] = write_report(report, out_dir)
    return report


def write_report(report: dict, out_dir: str) -> dict[str, str]:
    """``metrics.json``, ``tables.md``, ``table_1.csv`` and ``table_2.csv`` in ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    files = {
        "metrics": os.path.join(out_dir, "metrics.json"),
        "tables": os.path.join(out_dir, "tables.md"),
        "table_1": os.path.join(out_dir, "table_1.csv"),
        "table_2": os.path.join(out_dir, "table_2.csv"),
    }
    with open(files["metrics"], "w") as f:
        json.dump({k: v for k, v in report.items() if k != "files"}, f, indent=1)
    tables = all_tables(report)
    head = (
        f"# Evaluation on {report['store']} ({report['split']}, {report['n_samples']} samples)\n\n"
        f"**{s_source_label(report.get('s_source'))}; {grid_label(report.get('grid'))}** "
        "(store config s_source: "
        f"{(report.get('s_source') or {}).get('recorded')!r}). "
        f"Dynamic vehicles: {report.get('dynamic_vehicle_mask')}. "
        "EPE in metres and in grid cells, as each column says. "
        "Horizon figures are the mean of the per-tau values over t+0.5 .. t+2.5 s.\n\n"
    )
    with open(files["tables"], "w") as f:
        f.write(head + "\n".join(t.markdown() for t in tables.values()))
    tables["table_1"].write_csv(files["table_1"])
    tables["table_2"].write_csv(files["table_2"])
    return files
