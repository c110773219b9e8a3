"""The evaluation's tables (``tables.md`` and the CSVs of ``dogmflow evaluate``) from its report.

Rows are the forecasters, in the report's order: the checkpoints, then the references
(:mod:`model.references`); the ground truth scored as a prediction appears only in the table of
kinematic infeasibility and diversity. Every title names the S source and the grid, since neither
is the paper's unless it says so.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field

from dogmflow.datasets.grid import SAMPLE_GRID, sample_grid_from

DASH = "–"
#: ``kind`` of a report entry: a trained checkpoint, a reference forecast, the ground truth itself
NETWORK, REFERENCE, GROUND_TRUTH_KIND = "network", "reference", "ground_truth"


def is_forecaster(net: dict) -> bool:
    """A row of the forecasting tables: a checkpoint or a reference, not the ground truth."""
    return net["kind"] in (NETWORK, REFERENCE)


def is_twin(net: dict) -> bool:
    """A network's thresholded twin (``evaluate --veh-threshold``): its P^veh differs from the
    network's, nothing else does, so it has P^veh rows only and no training of its own."""
    return "veh_threshold" in net


def s_source_label(info: dict | None) -> str:
    """'S from LSS' / 'S = ground-truth vehicles' / ... for table titles."""
    kind = (info or {}).get("kind", "unknown")
    return {
        "lss": "S from LSS",
        "gt": "S = ground-truth vehicle raster (--allow-gt-s)",
        "mixed": "S mixed: LSS and ground-truth scenes (--allow-gt-s)",
    }.get(kind, "S source not recorded by the store")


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
        if is_forecaster(net):
            t.rows.append((label, _cells(net["result"], TABLE_1, undefined)))
    _null_note(t, undefined)
    t.notes.append(_undefined_flow_note(networks))
    return t


def _undefined_flow_note(networks: dict) -> str:
    """What the EPE leaves out: the dynamic vehicle cells without a defined flow, from any row."""
    text = "EPE: over the dynamic vehicle cells whose backward flow is defined (a box at tau - 1 too)"
    for net in networks.values():
        entry = net["result"]["metrics"].get("flow/undefined_share")
        if entry is not None and entry["pooled"] is not None:
            cells = int(sum(entry["support"]))
            left_out = round(entry["pooled"] * cells)
            share = 100 * entry["pooled"]
            return text + f"; {left_out} of {cells} cells ({share:.1f} %) have none: left out."
    return text + "."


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
        if not is_forecaster(net):
            continue
        grids = [(k, name) for k, name in VEHICLE_GRIDS if f"{k}/iou" in net["result"]["metrics"]]
        for key, name in grids[:1] if is_twin(net) else grids:
            row = f"{label} {name}" if net.get("arch") == "dogmflow" and not is_twin(net) else label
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
        if not is_twin(net):  # its flow, O^dyn and W^dyn are its network's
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
        if not is_forecaster(net):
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
        "intervals": table_intervals(report, s_label),
        "differences": table_differences(report, s_label),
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
        if net["kind"] == NETWORK and not is_twin(net):
            trained = net.get("trained") or {}
            t.rows.append((label, [trained.get("steps"), trained.get("epoch"), trained.get("minutes")]))
    t.notes.append("Minutes of training and validation, counted across resumes (trainer_state.json).")
    return t


#: The headline columns with intervals: (bootstrap key, header)
HEADLINE_COLUMNS = [
    ("soft_iou", "soft-IoU ↑"),
    ("soft_recall", "soft-recall ↑"),
    ("soft_recall_dyn", "soft-recall dyn ↑"),
    ("iou", "IoU ↑"),
    ("recall_dyn", "recall dyn ↑"),
    ("epe_m", "EPE (m) ↓"),
    ("ped_recall", "ped R-dyn O^dyn ↑"),
    ("cyc_recall", "cyc R-dyn O^dyn ↑"),
    ("ped_recall_w", "ped R-dyn W^dyn ↑"),
    ("cyc_recall_w", "cyc R-dyn W^dyn ↑"),
]


def _with_interval(value: float | None, ci: list[float] | None) -> str | None:
    if value is None:
        return None
    return f"{value:.3f}" + (f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else "")


def _bootstrap_note(boot: dict) -> str:
    return (
        f"[lo, hi]: {100 * boot['level']:.0f} % percentile interval of {boot['n_resamples']} bootstrap "
        f"replicates over the {boot['n_scenes']} scenes (model.bootstrap; seed {boot['seed']})."
    )


def table_intervals(report: dict, s_label: str = "") -> Table:
    """The headline metrics of every forecaster with per-scene bootstrap intervals."""
    t = Table(
        _titled("Headline metrics with intervals", s_label), ["Forecaster"] + [h for _, h in HEADLINE_COLUMNS]
    )
    boot = report.get("bootstrap")
    if not boot:
        return t
    for label, net in report["networks"].items():
        rows = boot["metrics"].get(net.get("key"))
        if rows is None:
            continue
        t.rows.append(
            (label, [_with_interval(**rows[k]) if rows.get(k) else None for k, _ in HEADLINE_COLUMNS])
        )
    t.notes.append(_bootstrap_note(boot))
    return t


def table_differences(report: dict, s_label: str = "") -> Table:
    """``subject - other`` for every other forecaster, with the paired interval; ✓ where the whole
    interval favours the subject."""
    boot = report.get("bootstrap") or {}
    subject = boot.get("subject")
    names = {net.get("key"): label for label, net in report["networks"].items()}
    t = Table(
        _titled(f"Differences: {names.get(subject, subject)} minus each other forecaster", s_label),
        ["Other"] + [h for _, h in HEADLINE_COLUMNS],
    )
    for other, rows in (boot.get("diff_ci") or {}).items():
        cells = []
        for k, _ in HEADLINE_COLUMNS:
            entry = rows.get(k)
            text = _with_interval(entry["diff"], entry["ci"]) if entry else None
            cells.append(None if text is None else text + (" ✓" if entry["better"] else ""))
        t.rows.append((names.get(other, other), cells))
    if boot:
        t.notes.append(
            _bootstrap_note(boot) + " Paired: both scored on the same scene draw. ✓: the interval "
            "lies wholly on the subject's better side (above 0, below for EPE)."
        )
    return t
