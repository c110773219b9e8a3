"""``dogmflow evaluate``: the paper's Tables I and II (and more) for trained checkpoints.

Every checkpoint, the references and the ground truth's own flow are scored in one pass over a
split (:func:`model.scoring.score_split`), one accumulator per scene; horizon figures are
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

import torch

from dogmflow.datasets.provenance import provenance
from dogmflow.datasets.shards import store_grid

from .bootstrap import bootstrap_report, subject_differences
from .checkpoint import check_trained_grid, load_config, resolve_checkpoint
from .config import ForecastConfig
from .metrics import MetricConfig
from .scoring import GROUND_TRUTH, REFERENCES, SceneScores, score_split, thresholded_label
from .tables import GROUND_TRUTH_KIND, NETWORK, REFERENCE, all_tables, grid_label, s_source_label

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
    veh_threshold: float | None = None,
) -> dict:
    """Score ``checkpoints`` (run or checkpoint folders) on ``store``'s ``split``; write the report.

    :param samples: K >= 2: also draw K futures per batch from the present distribution (Ours only)
        and score their diversity; 0: none.
    :param max_batches: stop after this many batches (None: the whole split).
    :param persistence: add the references (:data:`model.scoring.REFERENCES`) and the ground truth.
    :param allow_gt_s: score a store whose S is the ground-truth raster (``gt`` / ``mixed``);
        refused otherwise (:func:`check_s_source`).
    :param n_resamples: bootstrap replicates of the per-scene intervals (seeded by ``seed``).
    :param veh_threshold: also score every network with P^veh binarised at this threshold
        (:func:`model.scoring.thresholded_vehicles`, key ``<key>_thresholded``), with its own
        differences to every other forecaster (``bootstrap.diff_ci_thresholded``).
    :return: the content of ``metrics.json``, plus ``files`` (the paths written).
    """
    from dogmflow.datasets.shards import ShardDataset

    from .predict import load_forecaster

    _check_arguments(checkpoints, persistence, samples, batch_size, veh_threshold)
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
    scores = SceneScores(metric_config)
    # label of a thresholded twin -> (its network's label, the threshold)
    twins = (
        {}
        if veh_threshold is None
        else {thresholded_label(lab, veh_threshold): (lab, veh_threshold) for lab in labels}
    )
    total = score_split(
        dict(zip(labels, models)),
        data,
        scores,
        grid,
        device,
        batch_size=batch_size,
        samples=samples,
        max_batches=max_batches,
        references=persistence,
        workers=workers,
        seed=seed,
        progress=progress,
        desc=f"evaluate {split}",
        veh_threshold=veh_threshold,
    )
    networks = _forecaster_entries(labels, checkpoints, cfgs, scores, persistence, twins)
    ours = [networks[lab]["key"] for lab, cfg in zip(labels, cfgs) if cfg.arch == "dogmflow"]
    subject = (ours or [networks[lab]["key"] for lab in labels] or [None])[0]
    run = {"store": store, "split": split, "s_source": s_source, "grid": grid, "checkpoints": checkpoints}
    twin_subject = next(
        (networks[t]["key"] for t, (lab, _) in twins.items() if networks[lab]["key"] == subject), None
    )
    report = _report(run, scores, networks, total, samples, (subject, twin_subject), n_resamples, seed)
    report["files"] = write_report(report, out_dir)
    return report


def _check_arguments(
    checkpoints: list[str], persistence: bool, samples: int, batch_size: int, veh_threshold: float | None
) -> None:
    """Refuse what :func:`evaluate` cannot score, before anything is loaded."""
    if veh_threshold is not None and not 0.0 < veh_threshold < 1.0:
        raise ValueError(f"the P^veh threshold must lie in (0, 1), got {veh_threshold}")
    if not checkpoints and not persistence:
        raise ValueError("nothing to evaluate: no checkpoints and no persistence reference")
    if samples == 1 or samples < 0:
        raise ValueError(f"--samples must be 0 or at least 2 (diversity compares draws), got {samples}")
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")


def _forecaster_entries(
    labels: list[str],
    checkpoints: list[str],
    cfgs: list[ForecastConfig],
    scores: SceneScores,
    references: bool,
    twins: dict[str, tuple[str, float]] | None = None,
) -> dict[str, dict]:
    """``networks`` of the report: label -> kind, key, arch, the totals' result and what it is
    (a network's checkpoint, training and config; a reference's description). ``twins``: label
    of a thresholded twin -> (its network's label, the threshold): the network's entry, keyed
    ``<key>_thresholded``, with ``veh_threshold``."""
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
    for twin, (lab, threshold) in (twins or {}).items():
        networks[twin] = {
            **networks[lab],
            "key": networks[lab]["key"] + "_thresholded",
            "veh_threshold": threshold,
            "result": scores.total(twin).result(),
        }
    if not references:
        return networks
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
    return networks


def _per_scene(scores: SceneScores, networks: dict[str, dict]) -> dict[str, dict]:
    """The bootstrap's input: key -> {scene: accumulator} of every forecaster but the ground truth."""
    keyed = {n["key"]: scores.accs[lab] for lab, n in networks.items() if n["kind"] != GROUND_TRUTH_KIND}
    if len(keyed) != sum(n["kind"] != GROUND_TRUTH_KIND for n in networks.values()):
        raise ValueError(f"two forecasters share a key: {sorted(n['key'] for n in networks.values())}")
    return keyed


def _report(
    run: dict,
    scores: SceneScores,
    networks: dict[str, dict],
    batches: int,
    samples: int,
    subjects: tuple[str | None, str | None],
    n_resamples: int,
    seed: int,
) -> dict:
    """The content of ``metrics.json``: what was scored (``run``: store, split, s_source, grid,
    checkpoints) and how, every forecaster's result, and the bootstrap around ``subjects``: the
    subject's key and its thresholded twin's (None: no twin)."""
    from dogmflow.datasets.shards import open_store

    subject, twin_subject = subjects
    store = run["store"]
    forecasters = _per_scene(scores, networks)
    first = next(iter(networks.values()))["result"]
    report = {
        "provenance": provenance(
            store=os.path.abspath(store), store_code_version=open_store(store).attrs.get("code_version")
        ),
        "store": os.path.abspath(store),
        "split": run["split"],
        "scenes": sorted(next(iter(scores.accs.values()))),
        "s_source": run["s_source"],
        "grid": run["grid"].to_dict(),
        "dynamic_vehicle_mask": first.get("dynamic_vehicle_mask"),
        "flow_mask": first.get("flow_mask"),
        "checkpoints": [os.path.abspath(c) for c in run["checkpoints"]],
        "batches": batches,
        "samples": samples,
        "n_samples": first["n_samples"],
        "tau_s": first["tau_s"],
        "metric_config": first["config"],
        "networks": networks,
        "bootstrap": bootstrap_report(forecasters, subject, n_resamples=n_resamples, seed=seed),
    }
    report["bootstrap"]["subject"] = subject
    if twin_subject is not None:  # the subject's thresholded twin, on the same resamples
        report["bootstrap"]["subject_thresholded"] = twin_subject
        report["bootstrap"]["diff_ci_thresholded"] = subject_differences(
            forecasters, twin_subject, n_resamples, level=report["bootstrap"]["level"], seed=seed
        )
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
