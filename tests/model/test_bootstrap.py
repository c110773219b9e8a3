"""Per-scene bootstrap intervals (model/bootstrap.py): invariants and known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dogmflow.model.bootstrap import bootstrap_report, horizon_mean, point, scene_sums
from dogmflow.model.metrics import MetricAccumulator


def _scene(found: float, seed: int) -> tuple[dict, dict]:
    """One batch of 2 futures: 8 dynamic vehicle cells; the forecast finds them with ``found``."""
    g = torch.Generator().manual_seed(seed)
    batch = {"fut_veh": torch.zeros(1, 2, 4, 4), "fut_flow": torch.zeros(1, 2, 2, 4, 4)}
    batch["fut_veh"][0, :, :2] = 1
    batch["fut_veh_dyn"] = batch["fut_veh"].clone()
    noise = 0.05 * torch.rand(1, 2, 4, 4, generator=g)
    out = {"veh": (found * batch["fut_veh"] + noise).clamp(0, 1), "flow": torch.zeros(1, 2, 2, 4, 4)}
    return out, batch


def _per_scene(levels: list[float]) -> dict[str, MetricAccumulator]:
    accs = {}
    for k, level in enumerate(levels):
        out, batch = _scene(level, k)
        accs[f"scene-{k}"] = MetricAccumulator()
        accs[f"scene-{k}"].update(out, batch)
    return accs


def test_the_point_value_is_the_accumulators_own_horizon_mean():
    per_scene = _per_scene([0.2, 0.5, 0.9])
    merged = MetricAccumulator()
    for acc in per_scene.values():
        merged.merge(acc)
    sums = scene_sums(per_scene, "veh/soft_iou")
    assert sums[0].shape == (3, 2)
    assert point(sums) == pytest.approx(merged.result()["metrics"]["veh/soft_iou"]["mean"])


def test_horizon_mean_skips_undefined_steps():
    num, den = np.array([[1.0, 5.0, 0.0]]), np.array([[2.0, 0.0, 4.0]])
    assert horizon_mean(num, den)[0] == pytest.approx((0.5 + 0.0) / 2)
    assert np.isnan(horizon_mean(np.zeros((1, 2)), np.zeros((1, 2)))[0])


def test_a_forecaster_against_itself_differs_by_exactly_zero_and_a_better_one_is_found_better():
    weak, strong = _per_scene([0.2, 0.3, 0.25, 0.35]), _per_scene([0.6, 0.7, 0.65, 0.8])
    report = bootstrap_report({"ours": strong, "same": strong, "weak": weak}, "ours", n_resamples=500)
    assert report["n_scenes"] == 4
    same = report["diff_ci"]["same"]["soft_recall"]
    assert same["ci"] == [0.0, 0.0] and same["diff"] == 0.0 and not same["better"]
    better = report["diff_ci"]["weak"]["soft_recall"]
    assert better["better"] and better["ci"][0] > 0.2
    lo, hi = report["metrics"]["ours"]["soft_recall"]["ci"]
    assert lo <= report["metrics"]["ours"]["soft_recall"]["value"] <= hi
    assert report["diff_ci"]["weak"]["epe_m"]["ci"] == [0.0, 0.0]  # both predict flow 0 on a flow of 0


def test_one_scene_that_disagrees_widens_the_interval():
    steady = bootstrap_report({"a": _per_scene([0.5] * 6)}, None, n_resamples=500)
    mixed = bootstrap_report({"a": _per_scene([0.5] * 5 + [1.0])}, None, n_resamples=500)
    width = lambda r: np.diff(r["metrics"]["a"]["soft_recall"]["ci"])[0]  # noqa: E731
    assert width(mixed) > 5 * width(steady)


def test_forecasters_on_different_scenes_are_refused():
    with pytest.raises(ValueError, match="same scenes"):
        bootstrap_report({"a": _per_scene([0.5, 0.6]), "b": _per_scene([0.5])}, "a")


def test_the_warped_small_agent_recall_is_scored_only_for_forecasters_that_warp():
    """W^dyn exists only for a network with a warp: the references get None there, and no difference."""
    batch = {"fut_veh": torch.zeros(1, 2, 4, 4), "fut_flow": torch.zeros(1, 2, 2, 4, 4)}
    batch["fut_veh_dyn"] = batch["fut_veh"].clone()
    batch["fut_ogm"] = torch.zeros(1, 2, 3, 4, 4)
    batch["fut_ped"] = torch.zeros(1, 2, 2, 4, 4)
    batch["fut_ped"][0, :, :, 0, :2] = 1  # one walking pedestrian: 2 dynamic cells per step
    batch["fut_cyc"] = torch.zeros(1, 2, 2, 4, 4)
    ogm = torch.zeros(1, 2, 3, 4, 4)
    warped = torch.zeros(1, 2, 4, 4)
    warped[0, :, 0, 0] = 0.9  # W^dyn finds one of the two cells; O^dyn finds none
    outs = {
        "net": {"veh": batch["fut_veh"], "flow": batch["fut_flow"], "ogm": ogm, "w_dyn": warped},
        "ref": {"veh": batch["fut_veh"], "flow": batch["fut_flow"], "ogm": ogm},
    }
    per_scene = {}
    for key, out in outs.items():
        per_scene[key] = {"scene-0": MetricAccumulator(), "scene-1": MetricAccumulator()}
        for acc in per_scene[key].values():
            acc.update(out, batch)
    report = bootstrap_report(per_scene, "net", n_resamples=50)
    net, ref = report["metrics"]["net"], report["metrics"]["ref"]
    assert net["ped_recall_w"]["value"] == pytest.approx(0.5) and net["ped_recall"]["value"] == 0.0
    assert ref["ped_recall_w"] is None and ref["ped_recall"]["value"] == 0.0
    assert "ped_recall_w" not in report["diff_ci"]["ref"] and "ped_recall" in report["diff_ci"]["ref"]
