"""Where a forecaster's P^veh stands against the references' operating points: binary precision
and recall of future vehicle cells at thresholds 0.05 .. 0.95, over the val split.

Thresholded persistence is one point (its grid is binary); persistence and constant velocity are
soft grids, swept like the network. A network whose curve passes above a reference's point
separates vehicles from the rest better than that reference does, whatever one threshold scores;
one whose curve passes below it cannot beat that reference on soft-IoU and soft-recall at once.
Sums are pooled over the batch, the cells and the horizon.

Usage: ``python docs/results/forecast-vs-baselines/pr_sweep.py RUN STORE --out F.json [--figure F.png]``
(2 torch threads; the prior path, z = the present distribution's mean, as ``dogmflow evaluate``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess

import torch
from tqdm import tqdm

from dogmflow.datasets.shards import ShardDataset
from dogmflow.model.data import make_loader
from dogmflow.model.metrics import dynamic_vehicle_mask
from dogmflow.model.predict import load_forecaster
from dogmflow.model.references import FORECASTS

THRESHOLDS = [round(0.05 * k, 2) for k in range(1, 20)]


class _Counts:
    def __init__(self, thresholds: list[float]) -> None:
        self.t = torch.tensor(thresholds)
        self.tp = torch.zeros(len(thresholds), dtype=torch.float64)
        self.fp = torch.zeros_like(self.tp)
        self.tp_dyn = torch.zeros_like(self.tp)
        self.positives = self.positives_dyn = 0.0

    def add(self, prob: torch.Tensor, truth: torch.Tensor, dynamic: torch.Tensor) -> None:
        p, g, d = prob.flatten().float(), truth.flatten() > 0.5, dynamic.flatten()
        hit = p[None, :] > self.t[:, None]  # <thresholds, cells>
        self.tp += (hit & g).sum(1).double()
        self.fp += (hit & ~g).sum(1).double()
        self.tp_dyn += (hit & d).sum(1).double()
        self.positives += float(g.sum())
        self.positives_dyn += float(d.sum())

    def curve(self) -> list[dict]:
        rows = []
        for t, tp, fp, tp_dyn in zip(
            self.t.tolist(), self.tp.tolist(), self.fp.tolist(), self.tp_dyn.tolist()
        ):
            rows.append(
                {
                    "threshold": round(t, 2),
                    "recall": tp / max(self.positives, 1.0),
                    "recall_dyn": tp_dyn / max(self.positives_dyn, 1.0),
                    "precision": tp / max(tp + fp, 1.0),
                    "iou": tp / max(self.positives + fp, 1.0),
                }
            )
        return rows


@torch.no_grad()
def sweep(run: str, store: str, max_batches: int | None = None) -> dict:
    model = load_forecaster(run)
    data = ShardDataset(store, "val")
    n_future = int(data[0]["fut_veh"].shape[0])
    counts = {k: _Counts(THRESHOLDS) for k in ("ours", "persistence", "constant_velocity")}
    counts["persistence_thresholded"] = _Counts([0.5])
    for batch in tqdm(itertools.islice(make_loader(data, 2, 0), max_batches), desc="pr sweep", unit="batch"):
        truth, dynamic = batch["fut_veh"], dynamic_vehicle_mask(batch)
        counts["ours"].add(model(batch)["veh"], truth, dynamic)
        for name in ("persistence", "persistence_thresholded", "constant_velocity"):
            counts[name].add(FORECASTS[name](batch, n_future, data.grid)["veh"], truth, dynamic)
    return {name: c.curve() for name, c in counts.items()}


def draw(curves: dict, path: str, title: str) -> None:
    """Precision against recall (all vehicles) and recall of the dynamic ones against recall."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    names = {
        "ours": "Ours",
        "constant_velocity": "constant velocity",
        "persistence": "persistence (soft S)",
        "persistence_thresholded": "persistence, S > 0.5",
    }
    for key, label in names.items():
        rows = curves[key]
        rec = [r["recall"] for r in rows]
        style = {"marker": "*", "markersize": 12, "linestyle": "none"} if len(rows) == 1 else {"marker": "."}
        axes[0].plot(rec, [r["precision"] for r in rows], label=label, **style)
        axes[1].plot(rec, [r["recall_dyn"] for r in rows], label=label, **style)
    for r in curves["ours"]:
        if r["threshold"] in (0.2, 0.5, 0.8):
            axes[0].annotate(f"{r['threshold']:g}", (r["recall"], r["precision"]), fontsize=8)
    axes[0].set(xlabel="recall of future vehicle cells", ylabel="precision", title="all vehicles")
    axes[1].set(
        xlabel="recall of future vehicle cells", ylabel="recall of dynamic vehicle cells", title="moving ones"
    )
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run")
    parser.add_argument("store")
    parser.add_argument("--out", required=True)
    parser.add_argument("--max-batches", type=int, help="the first N val batches only (a smoke test)")
    parser.add_argument("--figure", help="also draw the curves to this PNG")
    args = parser.parse_args()
    torch.set_num_threads(2)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    result = {
        "commit": commit,
        "run": args.run,
        "store": args.store,
        "split": "val",
        "curves": sweep(args.run, args.store, args.max_batches),
    }
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    if args.figure:
        draw(result["curves"], args.figure, f"val split of {args.store}, {args.run} (commit {commit})")
    point = result["curves"]["persistence_thresholded"][0]
    better = [r for r in result["curves"]["ours"] if r["recall"] >= point["recall"]]
    print(
        json.dumps({"persistence_thresholded": point, "ours_at_its_recall": better[-1] if better else None})
    )


if __name__ == "__main__":
    main()
