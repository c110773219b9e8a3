"""The constant-velocity reference's spreads, scored on a store's train split (never on val).

Usage: ``python docs/results/constant-velocity/sweep.py STORE [OUT.json]``. Prints one line per
setting and, last, one JSON object (also written to OUT.json) with the provenance.
"""

from __future__ import annotations

import itertools
import json
import os
import sys

import torch

from dogmflow.datasets.provenance import provenance
from dogmflow.datasets.shards import ShardDataset, store_grid
from dogmflow.model.data import make_loader
from dogmflow.model.evaluate import metric_config_for
from dogmflow.model.metrics import MetricAccumulator
from dogmflow.model.references import ConstantVelocity, constant_velocity_forecast

METRICS = ("veh/soft_iou", "veh/soft_recall", "veh/soft_recall_dyn", "veh/iou", "flow/epe")
SPREADS_M = (0.0, 1.0, 2.0, 3.0)


def main() -> None:
    store = sys.argv[1]
    torch.set_num_threads(1)
    grid, config = store_grid(store), metric_config_for(store)
    settings = [
        ConstantVelocity(motion_spread_m=m, flow_spread_m=f)
        for m, f in itertools.product(SPREADS_M, SPREADS_M)
    ]
    accs = [MetricAccumulator(config) for _ in settings]
    data = ShardDataset(store, "train")
    with torch.no_grad():
        for batch in make_loader(data, 2, 0):
            for s, acc in zip(settings, accs):
                acc.update(constant_velocity_forecast(batch, batch["fut_veh"].shape[1], grid, s), batch)
    rows = []
    for s, acc in zip(settings, accs):
        m = acc.result()["metrics"]
        row = {"motion_spread_m": s.motion_spread_m, "flow_spread_m": s.flow_spread_m}
        row.update({name: round(m[name]["mean"], 4) for name in METRICS})
        rows.append(row)
        print(row)
    out = {
        "provenance": provenance(store=os.path.abspath(store), split="train", samples=len(data)),
        "rows": rows,
    }
    if len(sys.argv) > 2:
        with open(sys.argv[2], "w") as f:
            json.dump(out, f, indent=1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
