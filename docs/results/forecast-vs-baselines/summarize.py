"""The forecast-vs-baselines summary: ``dogmflow evaluate``'s report cut to the claim
it checks (the forecaster against the baselines).

    python docs/results/forecast-vs-baselines/summarize.py EVAL/metrics.json --world DATAROOT \
        --out docs/results/forecast-vs-baselines/metrics.json

writes ``{"commit", "store", "n_val_scenes", "val_layouts_held_out", "metrics": {key: {name:
value}}, "ci": {key: {name: [lo, hi]}}, "diff_ci": {reference: {name: [lo, hi]}}, "diff",
"better", "trained", "claim"}``: every headline metric of every forecaster with its per-scene
bootstrap interval, each difference Ours - reference with its interval, and whether the claim
holds (Ours beats constant velocity and thresholded persistence on soft-IoU, soft-recall,
soft-recall-dynamic and EPE, each interval clear of 0, with non-zero pedestrian and cyclist recall).
Where the evaluation scored thresholded twins (``--veh-threshold``), the same for Ours with P^veh
binarised: ``subject_thresholded``, ``diff_ci_thresholded``, ``diff_thresholded``,
``claim_thresholded``.
"""

from __future__ import annotations

import argparse
import json
import os

from dogmflow.datasets.provenance import provenance
from dogmflow.datasets.synthetic.world import held_out_by_layout, scene_streets

#: The references Ours must beat, and the metrics it must beat them on.
RIVALS = ("constant_velocity", "persistence_thresholded")
CLAIMED = ("soft_iou", "soft_recall", "soft_recall_dyn", "epe_m")


def _claim(boot: dict, subject: str, diff_ci: dict) -> dict:
    """Whether ``subject`` beats every rival on every claimed metric (intervals clear of 0), with
    non-zero pedestrian and cyclist recall: ``{"holds", check: bool}``."""
    ours = boot["metrics"][subject]
    checks = {f"beats_{o}_{m}": diff_ci[o][m]["better"] for o in RIVALS for m in CLAIMED}
    checks["ped_recall_nonzero"] = bool((ours["ped_recall"] or {}).get("value"))
    checks["cyc_recall_nonzero"] = bool((ours["cyc_recall"] or {}).get("value"))
    return {"holds": all(checks.values()), **checks}


def _thresholded(boot: dict) -> dict:
    """The thresholded twin's differences and claim (``dogmflow evaluate --veh-threshold``), if any."""
    twin = boot.get("subject_thresholded")
    if twin is None:
        return {}
    rows = boot["diff_ci_thresholded"]
    return {
        "subject_thresholded": twin,
        "diff_ci_thresholded": {o: {m: d["ci"] for m, d in r.items()} for o, r in rows.items()},
        "diff_thresholded": {o: {m: d["diff"] for m, d in r.items()} for o, r in rows.items()},
        "claim_thresholded": _claim(boot, twin, rows),
    }


def summarize(report: dict, world: str, version: str) -> dict:
    boot = report["bootstrap"]
    subject = boot["subject"]
    with open(os.path.join(world, version, "splits.json")) as f:
        splits = json.load(f)
    val_scenes = report["scenes"]
    nets = [n for n in report["networks"].values() if n.get("kind") == "network"]
    trained = {n["key"]: n.get("trained") for n in nets if "veh_threshold" not in n}
    thresholds = {n["key"]: n["veh_threshold"] for n in nets if "veh_threshold" in n}
    diff = {o: {m: d["diff"] for m, d in rows.items()} for o, rows in boot["diff_ci"].items()}
    better = {o: {m: d["better"] for m, d in rows.items()} for o, rows in boot["diff_ci"].items()}
    return {
        "commit": report["provenance"]["commit"],
        "evaluated_at": report["provenance"],
        "summarized_at": provenance(evaluation=report.get("files", {}).get("metrics")),
        "store": report["store"],
        "s_source": report["s_source"],
        "grid": report["grid"],
        "world": os.path.abspath(world),
        "n_val_scenes": len(val_scenes),
        "n_val_samples": report["n_samples"],
        "val_layouts_held_out": held_out_by_layout(scene_streets(world, version), splits)
        and sorted(val_scenes) == sorted(splits["val"]),
        "subject": subject,
        "level": boot["level"],
        "n_resamples": boot["n_resamples"],
        "metrics": {k: {m: (v or {}).get("value") for m, v in r.items()} for k, r in boot["metrics"].items()},
        "ci": {k: {m: (v or {}).get("ci") for m, v in r.items()} for k, r in boot["metrics"].items()},
        "diff_ci": {o: {m: d["ci"] for m, d in rows.items()} for o, rows in boot["diff_ci"].items()},
        "diff": diff,
        "better": better,
        "trained": trained,
        "veh_thresholds": thresholds,
        "claim": _claim(boot, subject, boot["diff_ci"]),
        **_thresholded(boot),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("evaluation", help="metrics.json of dogmflow evaluate")
    p.add_argument("--world", required=True, help="the synthetic dataroot the store was made from")
    p.add_argument("--version", default="v1.0-synthetic")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    with open(a.evaluation) as f:
        report = json.load(f)
    doc = summarize(report, a.world, a.version)
    with open(a.out, "w") as f:
        json.dump(doc, f, indent=1)
    print(json.dumps({k: doc[k] for k in ("claim", "claim_thresholded") if k in doc}))


if __name__ == "__main__":
    main()
