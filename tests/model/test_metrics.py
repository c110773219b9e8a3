"""The paper's metrics, kinematic feasibility and diversity on tiny hand-made grids (answers by hand)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torchmetrics.functional.classification import binary_jaccard_index, binary_recall

from dogmflow.model.kinematics import KinematicLimits, violations
from dogmflow.model.metrics import MetricAccumulator, diversity, dynamic_vehicle_mask

torch.set_num_threads(1)


def empty_batch(B: int = 1, T: int = 2, H: int = 4, W: int = 4) -> dict[str, torch.Tensor]:
    return {
        "fut_veh": torch.zeros(B, T, H, W),
        "fut_flow": torch.zeros(B, T, 2, H, W),
        "fut_ogm": torch.zeros(B, T, 3, H, W),
        "fut_ped": torch.zeros(B, T, 2, H, W),
        "fut_cyc": torch.zeros(B, T, 2, H, W),
    }


def vehicle_case() -> tuple[dict, dict]:
    """tau=1: 4 GT vehicle cells, 2 of them dynamic; tau=2: no vehicle at all."""
    batch = empty_batch()
    batch["fut_veh"][0, 0, :2, :2] = 1
    batch["fut_flow"][0, 0, 0, 0, 0] = 0.5  # dynamic
    batch["fut_flow"][0, 0, :, 0, 1] = torch.tensor([0.3, -0.4])  # |f| = 0.5: dynamic
    batch["fut_flow"][0, 0, 0, 1, 0] = 0.1  # below 0.25 m: a static (jittering) vehicle
    veh = torch.zeros(1, 2, 4, 4)
    veh[0, 0, 0, 0], veh[0, 0, 0, 1], veh[0, 0, 1, 0], veh[0, 0, 3, 3] = 0.9, 0.4, 0.6, 0.8
    veh[0, 1] = 0.2
    w_veh = torch.zeros(1, 2, 4, 4)
    w_veh[0, 0, 0, 0] = w_veh[0, 0, 0, 1] = w_veh[0, 0, 1, 1] = w_veh[0, 0, 2, 0] = 1.0
    flow = torch.zeros(1, 2, 2, 4, 4)
    flow[0, 0, :, 0, 0] = torch.tensor([0.5, 0.3])  # error 0.3
    flow[0, 0, :, 0, 1] = torch.tensor([0.0, 0.4])  # error |(-0.3, 0.8)| = sqrt(0.73)
    flow[0, 0, :, 1, 0] = torch.tensor([1.0, 0.0])  # a static GT cell: not in the EPE
    return {"veh": veh, "w_veh": w_veh, "flow": flow}, batch


def test_dynamic_vehicle_mask_thresholds_the_centroid_displacement():
    _, batch = vehicle_case()
    mask = dynamic_vehicle_mask(batch)
    assert mask[0, 0].nonzero().tolist() == [[0, 0], [0, 1]] and not mask[0, 1].any()


def test_vehicle_soft_and_binary_metrics_by_hand():
    out, batch = vehicle_case()
    acc = MetricAccumulator()
    acc.update(out, batch)
    m = acc.result()["metrics"]
    # tau=1: sum p g = 0.9 + 0.4 + 0.6 = 1.9; sum p = 2.7; sum g = 4; union = 2.7 + 4 - 1.9 = 4.8.
    # tau=2: no GT; sum p = 16 * 0.2 = 3.2 = union.
    assert m["veh/soft_iou"]["per_tau"] == pytest.approx([1.9 / 4.8, 0.0])
    assert m["veh/soft_iou"]["mean"] == pytest.approx((1.9 / 4.8) / 2)
    assert m["veh/soft_iou"]["pooled"] == pytest.approx(1.9 / 8.0)
    assert (
        m["veh/soft_recall"]["per_tau"][0] == pytest.approx(0.475)
        and m["veh/soft_recall"]["per_tau"][1] is None
    )
    assert (
        m["veh/soft_recall"]["mean"] == pytest.approx(0.475) and m["veh/soft_recall"]["n_tau_undefined"] == 1
    )
    assert m["veh/soft_recall_dyn"]["per_tau"][0] == pytest.approx((0.9 + 0.4) / 2)
    # binary P^veh > 0.5: (0,0), (1,0), (3,3) -> TP 2, FP 1, FN 2.
    assert m["veh/iou"]["per_tau"][0] == pytest.approx(2 / 5)
    assert m["veh/iou"]["per_tau"][1] is None  # nothing predicted, nothing there: undefined, not 1
    assert m["veh/recall"]["per_tau"][0] == pytest.approx(0.5)
    assert m["veh/precision"]["per_tau"][0] == pytest.approx(2 / 3)
    assert m["veh/recall_dyn"]["per_tau"][0] == pytest.approx(0.5)
    # W^veh > 0.5 on (0,0), (0,1), (1,1), (2,0): TP 3, FP 1, FN 1; both dynamic cells hit.
    assert m["w_veh/iou"]["per_tau"][0] == pytest.approx(0.6)
    assert m["w_veh/recall"]["per_tau"][0] == pytest.approx(0.75)
    assert m["w_veh/recall_dyn"]["per_tau"][0] == pytest.approx(1.0)
    # W^veh P^veh: 0.9, 0.4, 0, 0 on those cells -> only (0,0) survives.
    assert m["w_veh_p_veh/iou"]["per_tau"][0] == pytest.approx(0.25)
    assert m["w_veh_p_veh/recall"]["per_tau"][0] == pytest.approx(0.25)
    assert m["w_veh_p_veh/recall_dyn"]["per_tau"][0] == pytest.approx(0.5)
    # EPE over the two dynamic cells: (0.3 + sqrt(0.73)) / 2; none at tau=2.
    assert m["flow/epe"]["per_tau"][0] == pytest.approx((0.3 + math.sqrt(0.73)) / 2)
    assert m["flow/epe"]["per_tau"][1] is None and m["flow/epe"]["support"] == [2.0, 0.0]


def test_dogm_mse_and_agent_agnostic_recall_by_hand():
    batch = empty_batch()
    ogm = torch.zeros(1, 2, 3, 4, 4)
    ogm[:, :, 0] = 1.0  # unk predicted 1; GT 1 except 4 cells -> 4 / 16
    batch["fut_ogm"][:, :, 0] = 1.0
    batch["fut_ogm"][0, :, 0, 0, :] = 0.0
    batch["fut_ogm"][0, :, 1, 1, 1] = 1.0  # stat predicted 0: (1 + 0.25) / 16
    batch["fut_ogm"][0, :, 1, 2, 2] = 0.5
    ogm[:, :, 2] = 0.2  # dyn GT 0: 0.04 each, except (2,2) at tau=1 predicted 0.7
    ogm[0, 0, 2, 2, 2] = 0.7
    batch["fut_ped"][0, 0, :, 2, 2] = batch["fut_ped"][0, 0, :, 2, 3] = 1  # dynamic pedestrians
    batch["fut_ped"][0, 1, :, 3, 0] = 1
    batch["fut_ped"][0, 1, 0, 3, 3] = 1  # a standing pedestrian: not in the dynamic recall
    w_dyn = torch.zeros(1, 2, 4, 4)
    w_dyn[0, 0, 2, 2] = w_dyn[0, 0, 2, 3] = 0.9
    w_dyn[0, 1, 3, 0] = 0.51
    acc = MetricAccumulator()
    acc.update({"ogm": ogm, "w_dyn": w_dyn}, batch)
    m = acc.result()["metrics"]
    assert m["ogm/mse_unk"]["per_tau"] == pytest.approx([0.25, 0.25])
    assert m["ogm/mse_stat"]["per_tau"] == pytest.approx([1.25 / 16, 1.25 / 16])
    assert m["ogm/mse_dyn"]["per_tau"] == pytest.approx([(15 * 0.04 + 0.49) / 16, 0.04])
    assert m["ogm/mse_dyn"]["mean"] == pytest.approx(((15 * 0.04 + 0.49) / 16 + 0.04) / 2)
    assert m["ped_dyn/recall_o_dyn"]["per_tau"] == pytest.approx([0.5, 0.0])
    assert m["ped_dyn/recall_w_dyn"]["per_tau"] == pytest.approx([1.0, 1.0])
    assert m["cyc_dyn/recall_o_dyn"]["per_tau"] == [None, None] and m["cyc_dyn/recall_o_dyn"]["mean"] is None
    assert "veh/iou" not in m and "flow/epe" not in m  # only what the architecture predicts


def test_empty_ground_truth_over_the_whole_set_is_null_with_its_count_and_valid_json():
    acc = MetricAccumulator()
    zeros = {
        "veh": torch.zeros(2, 2, 4, 4),
        "w_veh": torch.zeros(2, 2, 4, 4),
        "flow": torch.zeros(2, 2, 2, 4, 4),
    }
    acc.update(zeros, empty_batch(B=2))
    res = acc.result()
    text = json.dumps(res, allow_nan=False)  # raises on any NaN
    m = json.loads(text)["metrics"]
    for name in ("veh/iou", "veh/recall", "veh/recall_dyn", "veh/soft_iou", "flow/epe", "w_veh/iou"):
        assert m[name]["per_tau"] == [None, None] and m[name]["mean"] is None and m[name]["pooled"] is None, (
            name
        )
        assert m[name]["n_tau_undefined"] == 2 and m[name]["support"] == [0.0, 0.0], name
    assert res["n_samples"] == 2
    # Another batch with ground truth makes them defined; the empty samples change nothing.
    out, batch = vehicle_case()
    acc.update({k: out[k] for k in zeros}, batch)
    alone = MetricAccumulator()
    alone.update({k: out[k] for k in zeros}, batch)
    assert acc.result()["metrics"]["veh/recall"]["per_tau"][0] == pytest.approx(0.5)
    assert acc.result()["metrics"]["veh/iou"] == alone.result()["metrics"]["veh/iou"]


def random_case(B: int, seed: int, T: int = 5, H: int = 16, W: int = 16) -> tuple[dict, dict]:
    g = torch.Generator().manual_seed(seed)
    batch = {
        "fut_veh": (torch.rand(B, T, H, W, generator=g) > 0.7).float(),
        "fut_ogm": torch.rand(B, T, 3, H, W, generator=g),
        "fut_ped": (torch.rand(B, T, 2, H, W, generator=g) > 0.9).float(),
        "fut_cyc": (torch.rand(B, T, 2, H, W, generator=g) > 0.9).float(),
    }
    batch["fut_flow"] = torch.randn(B, T, 2, H, W, generator=g) * batch["fut_veh"].unsqueeze(2)
    out = {
        "veh": torch.rand(B, T, H, W, generator=g),
        "w_veh": torch.rand(B, T, H, W, generator=g),
        "w_dyn": torch.rand(B, T, H, W, generator=g),
        "ogm": torch.rand(B, T, 3, H, W, generator=g),
        "flow": torch.randn(B, T, 2, H, W, generator=g),
    }
    return out, batch


def test_accumulating_batches_equals_one_big_batch():
    out, batch = random_case(B=5, seed=3)
    whole = MetricAccumulator()
    whole.update(out, batch)
    parts = MetricAccumulator()
    for sl in (slice(0, 2), slice(2, 3), slice(3, 5)):
        parts.update({k: v[sl] for k, v in out.items()}, {k: v[sl] for k, v in batch.items()})
    a, b = whole.result(), parts.result()
    assert a["n_samples"] == b["n_samples"] == 5 and a["metrics"].keys() == b["metrics"].keys()
    for name, ma in a["metrics"].items():
        for x, y in zip(
            ma["per_tau"] + [ma["mean"], ma["pooled"]],
            b["metrics"][name]["per_tau"] + [b["metrics"][name]["mean"], b["metrics"][name]["pooled"]],
        ):
            assert (x is None and y is None) or x == pytest.approx(y, rel=1e-12, abs=1e-12), name
    merged = MetricAccumulator()
    merged.merge(parts)
    assert merged.result()["metrics"] == b["metrics"]


def test_binary_iou_and_recall_agree_with_torchmetrics():
    out, batch = random_case(B=3, seed=7)
    acc = MetricAccumulator()
    acc.update(out, batch)
    m = acc.result()["metrics"]
    gt = batch["fut_veh"].long()
    for name, pred in (
        ("veh", out["veh"]),
        ("w_veh", out["w_veh"]),
        ("w_veh_p_veh", out["w_veh"] * out["veh"]),
    ):
        for tau in range(5):
            iou = binary_jaccard_index(pred[:, tau], gt[:, tau], threshold=0.5).item()
            rec = binary_recall(pred[:, tau], gt[:, tau], threshold=0.5).item()
            assert abs(m[f"{name}/iou"]["per_tau"][tau] - iou) < 1e-6
            assert abs(m[f"{name}/recall"]["per_tau"][tau] - rec) < 1e-6
        assert abs(m[f"{name}/iou"]["pooled"] - binary_jaccard_index(pred, gt, threshold=0.5).item()) < 1e-6
    dyn = dynamic_vehicle_mask(batch).long()
    rdyn = binary_recall(out["veh"][:, 2], dyn[:, 2], threshold=0.5).item()
    assert abs(m["veh/recall_dyn"]["per_tau"][2] - rdyn) < 1e-6


def test_inputs_are_checked_at_the_boundary():
    out, batch = vehicle_case()
    acc = MetricAccumulator()
    with pytest.raises(ValueError, match="out\\['veh'\\] must be"):
        acc.update({"veh": out["veh"][:, :1]}, batch)
    with pytest.raises(ValueError, match="probabilities"):
        acc.update({"veh": out["veh"] * 2}, batch)
    with pytest.raises(ValueError, match="NaN"):
        acc.update({"veh": torch.full_like(out["veh"], float("nan"))}, batch)
    with pytest.raises(ValueError, match="fut_ogm"):
        acc.update({"ogm": torch.zeros(1, 2, 3, 4, 4)}, {k: batch[k] for k in ("fut_veh", "fut_flow")})
    acc.update({"veh": out["veh"]}, batch)
    with pytest.raises(ValueError, match="keys changed"):
        acc.update(out, batch)


def kinematic_flow() -> torch.Tensor:
    """<1, 2, 2, 32, 32>: one speeding cell (tau=1), one hard-accelerating and one sharp-turning cell
    (tau=2)."""
    flow = torch.zeros(1, 2, 2, 32, 32)
    flow[0, 0, :, 2, 2] = torch.tensor([-25.0, 0.0])  # 50 m/s
    # Accelerating: tau=2 at (4,8) moved 3 m along +x (6 m/s) from (4 + 3/0.25, 8) = (16, 8),
    # which moved 0.5 m (1 m/s) at tau=1: (6 - 1) / 0.5 = 10 m/s^2 > 8.
    flow[0, 1, :, 4, 8] = torch.tensor([-3.0, 0.0])
    flow[0, 0, :, 16, 8] = torch.tensor([-0.5, 0.0])
    # Turning: tau=2 at (4,20) moved 1.5 m along +x (3 m/s) from (10, 20), which moved at 3 m/s
    # heading 30 deg left: heading change pi/6 over 1.5 m = 0.349 1/m > 0.3; the speed change
    # 2 * 3 * sin(15 deg) / 0.5 = 3.1 m/s^2 is feasible.
    flow[0, 1, :, 4, 20] = torch.tensor([-1.5, 0.0])
    flow[0, 0, :, 10, 20] = -0.5 * torch.tensor([3 * math.cos(math.pi / 6), 3 * math.sin(math.pi / 6)])
    flow[0, 1, :, 30, 30] = torch.tensor([-3.0, 0.0])  # origin row 42: outside, not judged
    return flow


def test_kinematic_violations_by_hand():
    v = violations(kinematic_flow(), KinematicLimits())
    speed_bad, _ = v["speed"]
    accel_bad, accel_def = v["accel"]
    curv_bad, curv_def = v["curvature"]
    assert speed_bad.nonzero().tolist() == [[0, 0, 2, 2]]
    assert not accel_def[:, 0].any() and accel_def[:, 1].sum() == 32 * 32 - 1 and not accel_def[0, 1, 30, 30]
    # (2,2) at tau=2 has zero flow: it stayed put, but at tau=1 it came at 50 m/s: a 100 m/s^2 stop.
    assert accel_bad.nonzero().tolist() == [[0, 1, 2, 2], [0, 1, 4, 8]]
    assert curv_def[0, 1].nonzero().tolist() == [[4, 20]]  # the only cell fast at both steps
    assert curv_bad.nonzero().tolist() == [[0, 1, 4, 20]]
    assert v["any"][0][0].nonzero().tolist() == [[0, 2, 2], [1, 2, 2], [1, 4, 8], [1, 4, 20]]
    # A looser curvature limit clears the turn.
    assert not violations(kinematic_flow(), KinematicLimits(max_curvature_per_m=0.4))["curvature"][0].any()


def test_kinematic_shares_over_ground_truth_dynamic_vehicles():
    batch = empty_batch(T=2, H=32, W=32)
    # tau=1: the speeder and the origins of the tau=2 cells; tau=2: accelerating, turning, parked.
    for tau, r, c in ((0, 2, 2), (0, 16, 8), (0, 10, 20), (0, 0, 0), (1, 4, 8), (1, 4, 20), (1, 0, 0)):
        batch["fut_veh"][0, tau, r, c] = 1
        batch["fut_flow"][0, tau, 0, r, c] = -1.0
    acc = MetricAccumulator()
    acc.update({"flow": kinematic_flow()}, batch)
    m = acc.result()["metrics"]
    assert m["kinematic_gt/speed"]["per_tau"] == pytest.approx([0.25, 0.0])
    assert m["kinematic_gt/accel"]["per_tau"][0] is None  # tau=1 has no previous flow
    assert m["kinematic_gt/accel"]["per_tau"][1] == pytest.approx(1 / 3)
    assert m["kinematic_gt/curvature"]["per_tau"] == [None, pytest.approx(1.0)]
    assert m["kinematic_gt/any"]["per_tau"] == pytest.approx([0.25, 2 / 3])
    # Without the accelerating car's origin among the tau=1 vehicles, its step is not judged.
    batch["fut_veh"][0, 0, 16, 8] = 0
    acc = MetricAccumulator()
    acc.update({"flow": kinematic_flow()}, batch)
    m = acc.result()["metrics"]
    assert m["kinematic_gt/accel"]["per_tau"][1] == pytest.approx(0.0) and m["kinematic_gt/accel"][
        "support"
    ] == [0.0, 2.0]


def test_diversity_by_hand():
    a = {"veh": torch.tensor([[0.9, 0.9], [0.0, 0.0]]).view(1, 1, 2, 2)}
    b = {"veh": torch.tensor([[0.9, 0.0], [0.9, 0.0]]).view(1, 1, 2, 2)}
    d = diversity([a, b])
    assert d["diversity/veh_1_minus_iou"]["per_tau"] == pytest.approx([2 / 3])  # xor 2, union 3
    assert d["diversity/veh_std"]["per_tau"] == pytest.approx([0.9 / 4])  # two cells of std 0.45
    assert d["diversity/veh_std_occupied"]["per_tau"] == pytest.approx([0.9 / 3])
    same = diversity([a, a, a])
    assert same["diversity/veh_1_minus_iou"]["per_tau"] == [0.0] and same["diversity/veh_std"]["per_tau"] == [
        0.0
    ]
    nothing = diversity([{"veh": torch.zeros(1, 1, 2, 2)}] * 2)
    assert nothing["diversity/veh_1_minus_iou"]["per_tau"] == [None]
    with pytest.raises(ValueError, match="at least 2"):
        diversity([a])


def test_a_vehicle_that_appears_at_tau_counts_in_recall_dynamic_through_fut_veh_dyn():
    """A moving car enters the grid at tau = 2: no backward flow there (its origin is off the grid),
    but the stored raster calls it dynamic, so recall-dynamic scores it; the EPE leaves it out when
    the batch says where the flow is defined (fut_flow_valid), and counts it as undefined."""
    batch = empty_batch(T=2)
    batch["fut_veh"][0, 1, 0, :2] = 1  # appears at tau = 2, 2 cells
    batch["fut_veh_dyn"] = batch["fut_veh"].clone()
    out = {"veh": torch.zeros(1, 2, 4, 4), "flow": torch.zeros(1, 2, 2, 4, 4)}
    out["veh"][0, 1, 0, 0] = 0.9  # one of the two found
    out["flow"][0, 1, 0, 0, :2] = 0.5  # 0.5 m error on both cells (the true flow is 0)
    acc = MetricAccumulator()
    acc.update(out, batch)
    res = acc.result()
    m = res["metrics"]
    assert res["dynamic_vehicle_mask"] == "fut_veh_dyn"
    assert m["veh/recall_dyn"]["per_tau"] == [None, 0.5]
    assert m["veh/recall_dyn"]["support"] == [0.0, 2.0]
    assert m["flow/epe"]["per_tau"][1] == pytest.approx(0.5)  # no fut_flow_valid: scored as if flow 0
    assert res["flow_mask"].startswith("every dynamic vehicle cell")
    batch["fut_flow_valid"] = torch.zeros_like(batch["fut_veh"])  # its flow is defined nowhere
    defined = MetricAccumulator()
    defined.update(out, batch)
    d = defined.result()
    assert d["flow_mask"] == "fut_flow_valid"
    assert d["metrics"]["flow/epe"]["per_tau"] == [None, None]  # nothing left to score
    assert d["metrics"]["flow/undefined_share"]["per_tau"] == [None, 1.0]
    assert d["metrics"]["flow/undefined_share"]["support"] == [0.0, 2.0]
    assert d["metrics"]["veh/recall_dyn"]["per_tau"] == [None, 0.5]  # recall still counts it
    del batch["fut_flow_valid"]
    # the flow-threshold mask of stores without the raster misses it entirely
    del batch["fut_veh_dyn"]
    old = MetricAccumulator()
    old.update(out, batch)
    assert old.result()["metrics"]["veh/recall_dyn"]["support"] == [0.0, 0.0]
    assert "no fut_veh_dyn" in old.result()["dynamic_vehicle_mask"]


def test_epe_is_reported_in_metres_and_in_cells_of_the_grid():
    from dogmflow.model.metrics import MetricConfig

    out, batch = vehicle_case()
    batch["fut_veh_dyn"] = dynamic_vehicle_mask(batch).float()
    for cell in (0.25, 0.5):
        acc = MetricAccumulator(MetricConfig(cell_m=cell))
        acc.update(out, batch)
        m = acc.result()["metrics"]
        metres = (0.3 + math.sqrt(0.73)) / 2
        assert m["flow/epe"]["per_tau"][0] == pytest.approx(metres)
        assert m["flow/epe_cells"]["per_tau"][0] == pytest.approx(metres / cell)


def test_d_dyn_recall_at_t0_per_class_from_det_dyn_class():
    batch = empty_batch(T=2)
    batch["fut_veh"][0, 0, 0, 0] = 1
    det_dyn_class = torch.zeros(1, 3, 4, 4)
    det_dyn_class[0, 1, 2, :] = 1  # 4 dynamic pedestrian cells at t
    det_dyn_class[0, 2, 3, 0] = 1  # 1 dynamic cyclist cell
    batch["det_dyn_class"] = det_dyn_class
    det = torch.zeros(1, 2, 4, 4)
    det[0, 1, 2, :3] = 0.8  # D^dyn finds 3 of the 4 pedestrian cells, not the cyclist
    acc = MetricAccumulator()
    acc.update({"veh": torch.zeros(1, 2, 4, 4), "det": det}, batch)
    m = acc.result()["metrics"]
    assert m["ped_dyn/recall_d_dyn_t0"]["per_tau"] == [0.75]
    assert m["cyc_dyn/recall_d_dyn_t0"]["per_tau"] == [0.0]
    assert m["veh_dyn/recall_d_dyn_t0"]["per_tau"] == [None]  # no dynamic vehicle at t
