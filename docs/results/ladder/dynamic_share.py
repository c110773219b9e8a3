"""How much of a store the dynamic vehicles are, and how much of the flow loss's mask.

Over every sample of every split: the share of all cells that are vehicle cells, dynamic vehicle
cells (``model.metrics.dynamic_vehicle_mask``) and cells in eq. 5's flow mask (true flow != 0 or
true O_stat > 0.5, ``model.losses.masked_flow_l1``); and the dynamic vehicles' share of the vehicle
cells and of that mask; and the ceiling of the agent-agnostic recall of O^dyn: the share of the
dynamic pedestrians' and cyclists' footprint cells where the *target* O^dyn (``fut_ogm``) itself
passes 0.5, which a forecast that matched its targets exactly would score.

Usage: ``python docs/results/ladder/dynamic_share.py STORE [OUT.json]``; the last line printed is
one JSON object.
"""

from __future__ import annotations

import json
import os
import sys

import torch

from dogmflow.datasets.provenance import provenance
from dogmflow.datasets.shards import ShardDataset, open_store
from dogmflow.model.metrics import dynamic_vehicle_mask


def main() -> None:
    store = sys.argv[1]
    counts = {"cells": 0, "vehicle": 0, "dynamic_vehicle": 0, "flow_mask": 0, "flow_undefined": 0}
    counts.update(
        {f"{a}_dyn": 0 for a in ("ped", "cyc")} | {f"{a}_dyn_target_over": 0 for a in ("ped", "cyc")}
    )
    for split in open_store(store).group_keys():
        data = ShardDataset(store, split)
        for k in range(len(data)):
            item = {key: v[None] for key, v in data[k].items() if torch.is_tensor(v)}
            vehicle = item["fut_veh"] > 0.5
            dynamic = dynamic_vehicle_mask(item)
            mask = (item["fut_flow"].abs().sum(dim=2) > 0) | (item["fut_ogm"][:, :, 1] > 0.5)
            counts["cells"] += vehicle.numel()
            counts["vehicle"] += int(vehicle.sum())
            counts["dynamic_vehicle"] += int(dynamic.sum())
            counts["flow_mask"] += int(mask.sum())
            counts["flow_undefined"] += int((dynamic & (item["fut_flow_valid"] < 0.5)).sum())
            for agent in ("ped", "cyc"):
                moving = item[f"fut_{agent}"][:, :, 1] > 0.5
                counts[f"{agent}_dyn"] += int(moving.sum())
                counts[f"{agent}_dyn_target_over"] += int((moving & (item["fut_ogm"][:, :, 2] > 0.5)).sum())
    shares = {
        "vehicle_of_cells": counts["vehicle"] / counts["cells"],
        "dynamic_vehicle_of_cells": counts["dynamic_vehicle"] / counts["cells"],
        "dynamic_of_vehicle": counts["dynamic_vehicle"] / max(counts["vehicle"], 1),
        "dynamic_of_flow_mask": counts["dynamic_vehicle"] / max(counts["flow_mask"], 1),
        "undefined_of_dynamic": counts["flow_undefined"] / max(counts["dynamic_vehicle"], 1),
        "ped_recall_ceiling": counts["ped_dyn_target_over"] / max(counts["ped_dyn"], 1),
        "cyc_recall_ceiling": counts["cyc_dyn_target_over"] / max(counts["cyc_dyn"], 1),
    }
    result = {
        "provenance": provenance(store=os.path.abspath(store)),
        "counts": counts,
        "shares": {k: round(v, 5) for k, v in shares.items()},
    }
    if len(sys.argv) > 2:
        with open(sys.argv[2], "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
