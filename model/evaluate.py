"""``dogmflow evaluate``: the paper's Tables I and II (and more) for trained checkpoints.

Every checkpoint, the references and the ground truth's own flow are scored in one pass over a
split with :class:`model.metrics.MetricAccumulator`, one accumulator per scene; horizon figures are
each metric's ``mean`` (the mean of its defined per-tau values, as the paper averages over 2.5 s),
and the headline metrics carry per-scene bootstrap intervals (:mod:`model.bootstrap`), with every
difference "Ours - other" and its interval. Output::

    OUT/metrics.json   everything: per forecaster (``networks``, each with a short ``key``) the
                       accumulator's result (per tau, support), its checkpoint and config; the
                       ``bootstrap`` intervals; the store, split, tau in seconds and ``provenance``
                       (the commit, the store and the store's own commit)
    OUT/tables.md      Table I, Table II, the intervals, "beyond the paper" and per-tau tables
    OUT/table_1.csv    Table I  (MSE columns x 1e-2, as printed)
    OUT/table_2.csv    Table II

References (``kind: "reference"``; :mod:`model.references`): persistence, thresholded persistence
and constant velocity from the DOGM. The ground truth (``kind: "ground_truth"``) is scored as a
prediction only for its kinematic infeasibility (how often real, annotated motion breaks the limits).

**The S source.** The input channel S is the LSS vehicle segmentation in the paper. A store whose S
is the ground-truth vehicle raster (``s_source`` ``gt``, or ``mixed`` when some scenes lacked LSS
output) makes D^veh trivial and inflates every vehicle metric, so :func:`evaluate` refuses it
unless ``allow_gt_s`` (``--allow-gt-s``), and every table's title names the S source.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable

import torch

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.provenance import provenance
from dogmflow.datasets.shards import store_grid

from .bootstrap import bootstrap_report
from .checkpoint import check_trained_grid, load_config, resolve_checkpoint
from .config import ForecastConfig
from .metrics import MetricAccumulator, MetricConfig
from .references import constant_velocity_forecast, persistence_forecast
from .tables import GROUND_TRUTH_KIND, NETWORK, REFERENCE, all_tables, grid_label, s_source_label

PERSISTENCE = "Persistence (reference)"
PERSISTENCE_THRESHOLDED = "Persistence, S > 0.5 (reference)"
CONSTANT_VELOCITY = "Constant velocity (reference)"
GROUND_TRUTH = "Ground truth (reference)"
#: the reference forecasts: label -> (key, what it predicts, forecast(batch, n_future, grid))
REFERENCES: dict[str, tuple[str, str, Callable[[dict, int, GridSpec], dict]]] = {
    PERSISTENCE: (
        "persistence",
        "veh = S at t, ogm = input O at t, flow = 0, for every tau",
        lambda batch, n, grid: persistence_forecast(batch, n),
    ),
    PERSISTENCE_THRESHOLDED: (
        "persistence_thresholded",
        "veh = [S > 0.5] at t, ogm = input O at t, flow = 0, for every tau",
        lambda batch, n, grid: persistence_forecast(batch, n, threshold=0.5),
    ),
    CONSTANT_VELOCITY: (
        "constant_velocity",
        "O_dyn at t moved by the DOGM's V for tau x 0.5 s, S by the local dynamic velocity (bilinear "
        "splatting); O_unk, O_stat kept; flow = -(local velocity of the landed dynamic mass) x 0.5 s",
        lambda batch, n, grid: constant_velocity_forecast(batch, n, grid),
    ),
}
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


def forecaster_key(label: str) -> str:
    """The short key of a forecaster's label: "Ours" -> "ours", "PredNet (4 ch)" -> "prednet_4ch"."""
    return re.sub(r"_+", "_", re.sub(r"[^a-z0-9]+", "_", label.lower().replace(" ch)", "ch)"))).strip("_")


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
    n_resamples: int = 2000,
) -> dict:
    """Score ``checkpoints`` (run or checkpoint folders) on ``store``'s ``split``; write the report.

    :param samples: K >= 2: also draw K futures per batch from the present distribution (Ours only)
        and score their diversity; 0: none.
    :param max_batches: stop after this many batches (None: the whole split).
    :param persistence: add the references (:data:`REFERENCES`) and the ground truth.
    :param allow_gt_s: score a store whose S is the ground-truth raster (``gt`` / ``mixed``);
        refused otherwise (:func:`check_s_source`).
    :param n_resamples: bootstrap replicates of the per-scene intervals (seeded by ``seed``).
    :return: the content of ``metrics.json``, plus ``files`` (the paths written).
    """
    from tqdm import tqdm

    from dogmflow.datasets.shards import ShardDataset, open_store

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
    scores = SceneScores(metric_config)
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
            draws = None
            if samples >= 2 and getattr(model, "arch", "") == "dogmflow":
                draws = model.draw_futures(batch, samples)
            scores.update(lab, model(batch), batch, draws)
        if persistence:
            for lab, (_, _, forecast) in REFERENCES.items():
                scores.update(lab, forecast(batch, n_future, grid), batch)
            scores.update(GROUND_TRUTH, {"veh": batch["fut_veh"], "flow": batch["fut_flow"]}, batch)

    networks: dict[str, dict] = {}
    for lab, ckpt, cfg in zip(labels, checkpoints, cfgs):
        folder = resolve_checkpoint(ckpt)
        networks[lab] = {
            "kind": NETWORK,
            "key": forecaster_key(lab),
            "arch": cfg.arch,
            "checkpoint": os.path.abspath(folder),
            "trained": _trained(folder),
            "config": cfg.to_dict(),
            "result": scores.total(lab).result(),
        }
    if persistence:
        for lab, (key, description, _) in REFERENCES.items():
            networks[lab] = {
                "kind": REFERENCE,
                "key": key,
                "arch": key,
                "result": scores.total(lab).result(),
                "description": description,
            }
        networks[GROUND_TRUTH] = {
            "kind": GROUND_TRUTH_KIND,
            "key": "ground_truth",
            "arch": "ground_truth",
            "result": scores.total(GROUND_TRUTH).result(),
            "description": "the true vehicles and flow scored as a prediction",
        }
    forecasters = {
        n["key"]: scores.accs[lab] for lab, n in networks.items() if n["kind"] != GROUND_TRUTH_KIND
    }
    ours = [networks[lab]["key"] for lab, cfg in zip(labels, cfgs) if cfg.arch == "dogmflow"]
    subject = (ours or [networks[lab]["key"] for lab in labels] or [None])[0]
    first = next(iter(networks.values()))["result"]
    report = {
        "provenance": provenance(
            store=os.path.abspath(store), store_code_version=open_store(store).attrs.get("code_version")
        ),
        "store": os.path.abspath(store),
        "split": split,
        "scenes": sorted(next(iter(scores.accs.values()))),
        "s_source": s_source,
        "grid": grid.to_dict(),
        "dynamic_vehicle_mask": first.get("dynamic_vehicle_mask"),
        "flow_mask": first.get("flow_mask"),
        "checkpoints": [os.path.abspath(c) for c in checkpoints],
        "batches": total,
        "samples": samples,
        "n_samples": first["n_samples"],
        "tau_s": first["tau_s"],
        "metric_config": first["config"],
        "networks": networks,
        "bootstrap": bootstrap_report(forecasters, subject, n_resamples=n_resamples, seed=seed),
    }
    report["bootstrap"]["subject"] = subject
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
    made = report.get("provenance") or {}
    n_scenes = f", {len(report['scenes'])} scenes" if report.get("scenes") else ""
    head = (
        f"# Evaluation on {report['store']} ({report['split']}, {report['n_samples']} samples{n_scenes})\n\n"
        f"Made at commit `{made.get('commit')}` ({made.get('made_utc')}) from a store written at "
        f"`{made.get('store_code_version')}`.\n\n"
        f"**{s_source_label(report.get('s_source'))}; {grid_label(report.get('grid'))}** "
        "(store config s_source: "
        f"{(report.get('s_source') or {}).get('recorded')!r}). "
        f"Dynamic vehicles: {report.get('dynamic_vehicle_mask')}; EPE on: {report.get('flow_mask')}. "
        "EPE in metres and in grid cells, as each column says. "
        "Horizon figures are the mean of the per-tau values over t+0.5 .. t+2.5 s.\n\n"
    )
    with open(files["tables"], "w") as f:
        f.write(head + "\n".join(t.markdown() for t in tables.values()))
    tables["table_1"].write_csv(files["table_1"])
    tables["table_2"].write_csv(files["table_2"])
    return files
