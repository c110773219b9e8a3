"""Where a walking pedestrian's and a cyclist's dynamic mass goes, from the DOGM to the sample.

For every keyframe of a frames scene (after the first second) and every moving pedestrian and
cyclist within ``RANGE_M`` of the ego, with its footprint grown by ``GROW_M`` (a LiDAR sees the
near face, the box is drawn around the body):

- ``dogm_dyn_mass``: the sum of P_dyn over its cells on the filter's own grid (0.1 m), in m^2
  (mass times cell area), and ``dogm_max_dyn``: the largest P_dyn there;
- ``crop_dyn_mass`` and ``crop_max_dyn``: the same on the sample grid after the crop's
  resampling (:func:`pipeline.labels.allocentric.resample_probabilities`, as the shards stage does);
- ``dogm_cells_over`` / ``crop_cells_over``: its cells with P_dyn > 0.5 on each grid (the metric's
  threshold).

Area-averaging keeps the mass (m^2) and spreads it over coarser cells: what it does to the 0.5
threshold is what this measures. Usage: ``python docs/results/ladder/small_agents.py FRAMES SCENE
[CELLS CELL_M] [OUT.json]``; the last line printed is one JSON object.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.categories import AgentClass
from dogmflow.datasets.frames_store import load_frames_scene, load_keyframe_grids
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.provenance import provenance
from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.pipeline.labels.allocentric import resample_probabilities
from dogmflow.pipeline.labels.ground_truth import footprint_cells, target_from_box
from dogmflow.pipeline.labels.network_input import UNKNOWN_FILL

RANGE_M = 25.0
GROW_M = 0.2
WARM_UP = 2  # keyframes (0.5 s each) before the filter has seen motion


def grown(box, by: float):
    from dataclasses import replace

    return replace(box, size_wlh=np.asarray(box.size_wlh) + np.array([2 * by, 2 * by, 0.0]))


def measure(frames: str, scene: str, sample_grid: GridSpec) -> dict:
    doc = load_frames_scene(frames, scene)
    dogm_grid = DogmConfig.from_dict(doc["dogm_config"]).grid
    rows: dict[str, list[dict]] = {"pedestrian": [], "cyclist": []}
    for k, kf in enumerate(doc["keyframes"]):
        if k < WARM_UP:
            continue
        P = load_keyframe_grids(frames, scene, k, names=("P",))["P"].astype(np.float32)
        crop = resample_probabilities(P, np.eye(4), dogm_grid, sample_grid, fill=UNKNOWN_FILL)
        ego_from_global = geometry.invert(kf["global_from_ego"])
        for box in kf["boxes"]:
            kind = {AgentClass.PEDESTRIAN: "pedestrian", AgentClass.CYCLIST: "cyclist"}.get(box.agent_class)
            if kind is None or not box.is_dynamic():
                continue
            pose = target_from_box(box, ego_from_global)
            if np.hypot(pose[0, 2], pose[1, 2]) > RANGE_M:
                continue
            entry = {"keyframe": k, "token": box.instance_token[:8], "speed_mps": round(box.speed, 2)}
            for name, grid, grids in (("dogm", dogm_grid, P), ("crop", sample_grid, crop)):
                r, c = footprint_cells(pose, grown(box, GROW_M).size_wlh, grid)
                dyn = grids[2][r, c]
                entry[f"{name}_dyn_mass"] = round(float(dyn.sum()) * grid.resolution**2, 4)
                entry[f"{name}_max_dyn"] = round(float(dyn.max()) if dyn.size else 0.0, 3)
                entry[f"{name}_cells_over"] = int((dyn > 0.5).sum())
                entry[f"{name}_cells"] = int(dyn.size)
            rows[kind].append(entry)
    return rows


def summary(entries: list[dict]) -> dict:
    if not entries:
        return {"n": 0}
    pick = lambda key: np.array([e[key] for e in entries], float)  # noqa: E731
    return {
        "n": len(entries),
        "dogm_dyn_mass_m2": round(float(pick("dogm_dyn_mass").mean()), 4),
        "crop_dyn_mass_m2": round(float(pick("crop_dyn_mass").mean()), 4),
        "dogm_max_dyn_mean": round(float(pick("dogm_max_dyn").mean()), 3),
        "crop_max_dyn_mean": round(float(pick("crop_max_dyn").mean()), 3),
        "share_with_a_dogm_cell_over_0.5": round(float((pick("dogm_cells_over") > 0).mean()), 3),
        "share_with_a_crop_cell_over_0.5": round(float((pick("crop_cells_over") > 0).mean()), 3),
    }


def main() -> None:
    frames, scene = sys.argv[1], sys.argv[2]
    cells = int(sys.argv[3]) if len(sys.argv) > 3 else 120
    cell_m = float(sys.argv[4]) if len(sys.argv) > 4 else 0.5
    grid = GridSpec(rows=cells, cols=cells, resolution=cell_m)
    rows = measure(frames, scene, grid)
    result = {
        "provenance": provenance(frames=os.path.abspath(frames), scene=scene, grid=grid.to_dict()),
        "summary": {kind: summary(entries) for kind, entries in rows.items()},
        "examples": {kind: entries[:3] for kind, entries in rows.items()},
    }
    if len(sys.argv) > 5:
        with open(sys.argv[5], "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
