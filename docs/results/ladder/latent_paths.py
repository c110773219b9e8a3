"""Ours on one split with z from the prior (the paper's evaluation) and from the posterior.

In training the network decodes z ~ Q(z | h_t, Y_1:T), which sees the future; it is scored with
z = the mean of P(z | h_t). When a run fits its training samples through Q but not through P,
the gap between the two rows says so. Also the mean |flow| the network predicts on the dynamic
vehicle cells against the true mean.

Usage: ``python docs/results/ladder/latent_paths.py CHECKPOINT STORE [SPLIT] [OUT.json]``; the last
line printed is one JSON object.
"""

from __future__ import annotations

import json
import os
import sys

import torch

from dogmflow.datasets.provenance import provenance
from dogmflow.datasets.shards import ShardDataset
from dogmflow.model.checkpoint import resolve_checkpoint
from dogmflow.model.data import make_loader
from dogmflow.model.evaluate import metric_config_for
from dogmflow.model.kinematics import planar_norm
from dogmflow.model.metrics import MetricAccumulator, dynamic_vehicle_mask
from dogmflow.model.predict import load_forecaster

METRICS = ("veh/soft_iou", "veh/soft_recall_dyn", "veh/recall_dyn", "w_veh/recall_dyn", "flow/epe")


@torch.no_grad()
def main() -> None:
    checkpoint, store = sys.argv[1], sys.argv[2]
    split = sys.argv[3] if len(sys.argv) > 3 else "val"
    torch.set_num_threads(2)
    model = load_forecaster(checkpoint)
    accs = {
        "prior_mean": MetricAccumulator(metric_config_for(store)),
        "posterior_mean": MetricAccumulator(metric_config_for(store)),
    }
    flow_sums = {k: [0.0, 0.0] for k in accs}  # sum |predicted flow| on dynamic vehicle cells, cells
    true_sum = [0.0, 0.0]
    for batch in make_loader(ShardDataset(store, split), 2, 0):
        h, skips = model.encode_past(batch["inputs"])
        mu_p, _ = model.present(h)
        mu_q, _ = model.future_distribution(h, batch)
        dyn = dynamic_vehicle_mask(batch)
        true_sum[0] += float((planar_norm(batch["fut_flow"], 2) * dyn).sum())
        true_sum[1] += float(dyn.sum())
        reference = model.prior(batch)
        for name, z in (("prior_mean", mu_p), ("posterior_mean", mu_q)):
            out = model.decode(model.rollout(h, z), skips, reference)
            accs[name].update(out, batch)
            flow_sums[name][0] += float((planar_norm(out["flow"], 2) * dyn).sum())
            flow_sums[name][1] += float(dyn.sum())
    rows = {}
    for name, acc in accs.items():
        m = acc.result()["metrics"]
        rows[name] = {k: round(m[k]["mean"], 4) for k in METRICS if k in m and m[k]["mean"] is not None}
        rows[name]["mean_flow_on_dynamic_m"] = round(flow_sums[name][0] / max(flow_sums[name][1], 1), 3)
    result = {
        "provenance": provenance(
            store=os.path.abspath(store),
            split=split,
            checkpoint=os.path.abspath(resolve_checkpoint(checkpoint)),
        ),
        "true_mean_flow_on_dynamic_m": round(true_sum[0] / max(true_sum[1], 1), 3),
        "rows": rows,
    }
    if len(sys.argv) > 4:
        with open(sys.argv[4], "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
