"""Evaluation, figures and ablation on the moving-car store (tests/conftest.py), tiny networks."""

from __future__ import annotations

import csv
import json
import os

import cv2
import numpy as np
import pytest
import torch
from helpers import moving_car_samples, tiny_config

from dogmflow.model.config import ForecastConfig
from dogmflow.model.evaluate import _unique_labels, evaluate, network_label
from dogmflow.model.scoring import CONSTANT_VELOCITY, GROUND_TRUTH, PERSISTENCE, PERSISTENCE_THRESHOLDED
from dogmflow.model.tables import all_tables
from dogmflow.model.train import train

torch.set_num_threads(1)

STEPS = tiny_config(max_steps=1, batch_size=2, epochs=1, val_every_epoch=False)
TINY_PREDRNN = {"hidden": 8, "layers": 1, "frame_channels": 4}


def _csv(path: str) -> tuple[list[str], dict[str, list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], {r[0]: r[1:] for r in rows[1:]}


def _num(cell: str) -> float | None:
    return None if cell == "" else float(cell)


@pytest.fixture(scope="module")
def runs(forecast_store, tmp_path_factory) -> dict[str, str]:
    """Ours and a 4-channel PredRNN, one training step each."""
    root = tmp_path_factory.mktemp("runs")
    ours, rnn = str(root / "ours"), str(root / "rnn4")
    train(STEPS, forecast_store, ours, progress=False)
    train(
        STEPS.with_overrides({"arch": "predrnn", "baseline": TINY_PREDRNN}),
        forecast_store,
        rnn,
        progress=False,
    )
    return {"ours": ours, "rnn": rnn}


@pytest.fixture(scope="module")
def report(runs, forecast_store, tmp_path_factory) -> dict:
    out = str(tmp_path_factory.mktemp("eval"))
    return evaluate([runs["ours"], runs["rnn"]], forecast_store, out, samples=2, progress=False)


# -- persistence: a known answer -----------------------------------------------------------------
def test_persistence_matches_the_hand_computed_moving_car(forecast_store, tmp_path):
    """The 16 x 8-cell car moves 4 cells per step: after k steps 16 - 4k of its 16 rows overlap
    its present footprint (none from k = 4), the union spans 16 + 4k rows."""
    report = evaluate([], forecast_store, str(tmp_path), progress=False)
    m = report["networks"][PERSISTENCE]["result"]["metrics"]
    k = np.arange(1, 6)
    overlap, union = np.maximum(16 - 4 * k, 0), 16 + 4 * k
    np.testing.assert_allclose(m["veh/iou"]["per_tau"], overlap / union, rtol=0, atol=1e-12)
    assert m["veh/iou"]["per_tau"][0] == pytest.approx(12 / 20)
    np.testing.assert_allclose(m["veh/soft_iou"]["per_tau"], overlap / union, atol=1e-12)  # S is {0, 1}
    np.testing.assert_allclose(m["veh/recall"]["per_tau"], overlap / 16, atol=1e-12)
    np.testing.assert_allclose(
        m["veh/recall_dyn"]["per_tau"], overlap / 16, atol=1e-12
    )  # every car cell moves
    assert m["veh/iou"]["mean"] == pytest.approx(np.mean(overlap / union))
    np.testing.assert_allclose(m["flow/epe"]["per_tau"], 1.0, atol=1e-12)  # zero flow vs 1 m backward
    # O_dyn = 0.9 (float16 in the store) on the car; cells it left or entered: 2 x 4k rows x 8 columns
    moved = np.minimum(2 * 4 * k * 8, 2 * 16 * 8)
    expected = float(np.float16(0.9)) ** 2 * moved / (240 * 240)
    np.testing.assert_allclose(m["ogm/mse_dyn"]["per_tau"], expected, rtol=1e-9)
    # O_unk is 0.2, and 0.1 under the car (the three sum to 1): it differs on the same cells
    unk_step = float(np.float16(0.2)) - float(np.float16(np.float32(1.0) - np.float32(0.9)))
    np.testing.assert_allclose(m["ogm/mse_unk"]["per_tau"], unk_step**2 * moved / (240 * 240), rtol=1e-6)
    assert m["ogm/mse_stat"]["mean"] == 0.0
    # no pedestrians in the store: undefined, never 0
    assert m["ped_dyn/recall_o_dyn"]["mean"] is None and m["ped_dyn/recall_o_dyn"]["n_tau_undefined"] == 5
    _, rows = _csv(os.path.join(tmp_path, "table_1.csv"))
    assert _num(rows[PERSISTENCE][0]) == pytest.approx(np.mean(overlap / union))
    assert _num(rows[PERSISTENCE][6]) == pytest.approx(100 * expected.mean())
    assert _num(rows[PERSISTENCE][4]) == pytest.approx(1.0 / 0.25)  # EPE 1 m = 4 cells of 0.25 m
    # the ground truth's own flow is kinematically feasible (constant 2 m/s straight ahead)
    gt = report["networks"][GROUND_TRUTH]["result"]["metrics"]
    assert gt["kinematic_gt/any"]["mean"] == 0.0


def test_constant_velocity_is_exact_on_the_car_at_constant_speed(forecast_store, tmp_path):
    """The store's car reads vx = 2 m/s in the DOGM and moves 4 cells of 0.25 m per 0.5 s: constant
    velocity puts it exactly where it goes, with its exact backward flow (-1 m along x)."""
    report = evaluate([], forecast_store, str(tmp_path), progress=False, n_resamples=200)
    m = report["networks"][CONSTANT_VELOCITY]["result"]["metrics"]
    np.testing.assert_allclose(m["veh/iou"]["per_tau"], 1.0, atol=1e-12)
    np.testing.assert_allclose(m["veh/recall_dyn"]["per_tau"], 1.0, atol=1e-12)
    np.testing.assert_allclose(m["flow/epe"]["per_tau"], 0.0, atol=1e-6)
    assert m["flow/undefined_share"]["mean"] == 0.0  # the store's car is seen at every step
    thresholded = report["networks"][PERSISTENCE_THRESHOLDED]["result"]["metrics"]
    persistence = report["networks"][PERSISTENCE]["result"]["metrics"]
    assert thresholded["veh/iou"]["per_tau"] == persistence["veh/iou"]["per_tau"]  # S is {0, 1} here
    # the bootstrap (one val scene: every interval is its point) and where the result came from
    boot = report["bootstrap"]
    assert boot["n_scenes"] == 1 and boot["subject"] is None and boot["diff_ci"] == {}  # no checkpoint
    cv = boot["metrics"]["constant_velocity"]["soft_iou"]
    assert cv["value"] == pytest.approx(1.0) and cv["ci"] == pytest.approx([1.0, 1.0])
    assert report["provenance"]["commit"] and report["provenance"]["store"] == os.path.abspath(forecast_store)
    assert report["scenes"] == ["scene-b"]
    with open(os.path.join(tmp_path, "tables.md")) as f:
        md = f.read()
    assert "Headline metrics with intervals" in md
    assert f"Made at commit `{report['provenance']['commit']}`" in md


# -- labels ---------------------------------------------------------------------------------------
def test_networks_are_labelled_like_the_paper():
    assert network_label(ForecastConfig()) == "Ours"
    assert network_label(ForecastConfig(arch="prednet")) == "PredNet (4 ch)"
    assert network_label(ForecastConfig(arch="predrnn")) == "PredRNN (4 ch)"
    assert network_label(ForecastConfig(arch="predrnn", baseline={"frame_channels": 6})) == "PredRNN (6 ch)"


@pytest.mark.slow
def test_two_checkpoints_with_one_label_get_their_run_folder(runs, tmp_path):
    other = str(tmp_path / "ours-b")
    train(STEPS, runs_store(runs), other, progress=False)
    assert _unique_labels([runs["ours"], other], [ForecastConfig()] * 2) == ["Ours (ours)", "Ours (ours-b)"]
    assert _unique_labels([runs["ours"]] * 2, [ForecastConfig()] * 2) == [
        "Ours (ours) step_00000001 #1",
        "Ours (ours) step_00000001 #2",
    ]


def runs_store(runs: dict) -> str:
    with open(os.path.join(runs["ours"], "config.json")) as f:
        return json.load(f)["store"]


# -- tables ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_tables_have_the_papers_rows_and_columns_and_equal_metrics_json(report):
    folder = os.path.dirname(report["files"]["metrics"])
    with open(report["files"]["metrics"]) as f:
        saved = json.load(f)
    assert saved["split"] == "val" and saved["n_samples"] == 2 and saved["tau_s"] == [0.5, 1.0, 1.5, 2.0, 2.5]
    assert saved["networks"]["Ours"]["config"]["arch"] == "dogmflow"
    nets = saved["networks"]

    def mean(label, name):
        return nets[label]["result"]["metrics"][name]["mean"]

    header, rows = _csv(os.path.join(folder, "table_1.csv"))
    assert header == [
        "Network",
        "soft-IoU ↑",
        "soft-recall ↑",
        "soft-recall dynamic ↑",
        "EPE (m) ↓",
        "EPE (cells of 0.25 m) ↓",
        "MSE unknown ×1e-2 ↓",
        "MSE dynamic ×1e-2 ↓",
        "MSE static ×1e-2 ↓",
    ]
    assert list(rows) == ["Ours", "PredRNN (4 ch)", PERSISTENCE, PERSISTENCE_THRESHOLDED, CONSTANT_VELOCITY]
    names = [
        ("veh/soft_iou", 1),
        ("veh/soft_recall", 1),
        ("veh/soft_recall_dyn", 1),
        ("flow/epe", 1),
        ("flow/epe_cells", 1),
        ("ogm/mse_unk", 100),
        ("ogm/mse_dyn", 100),
        ("ogm/mse_stat", 100),
    ]
    for label in ("Ours", PERSISTENCE):
        for cell, (name, scale) in zip(rows[label], names):
            assert _num(cell) == pytest.approx(scale * mean(label, name), rel=1e-12)
    assert rows["PredRNN (4 ch)"][3] == rows["PredRNN (4 ch)"][4] == ""  # 4 channels: no flow, no EPE
    assert _num(rows["PredRNN (4 ch)"][0]) == pytest.approx(mean("PredRNN (4 ch)", "veh/soft_iou"))

    header, rows = _csv(os.path.join(folder, "table_2.csv"))
    assert header == ["Network", "IoU ↑", "Recall ↑", "Recall-Dynamic ↑"]
    assert list(rows) == [
        "Ours P^veh",
        "Ours W^veh·P^veh",
        "Ours W^veh",
        "PredRNN (4 ch)",
        PERSISTENCE,
        PERSISTENCE_THRESHOLDED,
        CONSTANT_VELOCITY,
    ]
    for label, key in (("Ours P^veh", "veh"), ("Ours W^veh·P^veh", "w_veh_p_veh"), ("Ours W^veh", "w_veh")):
        for cell, m in zip(rows[label], ("iou", "recall", "recall_dyn")):
            assert _num(cell) == pytest.approx(mean("Ours", f"{key}/{m}"), rel=1e-12)

    with open(report["files"]["tables"]) as f:
        md = f.read()
    for title in ("Table I", "Table II", "Beyond the paper", "Per future step"):
        assert title in md
        title_line = next(line for line in md.splitlines() if line.startswith(f"### {title}"))
        # the test store says nothing of its S; its grid is the paper's
        assert title_line.endswith("S source not recorded by the store; grid 240 x 240 at 0.25 m (60 m)")
    assert "flow/epe (m)" in md and "flow/epe_cells (cells)" in md
    beyond = md[md.index("### Beyond the paper") :].splitlines()
    ours_beyond = next(line for line in beyond if line.startswith("| Ours |"))
    assert "–" in ours_beyond  # no pedestrians in the store
    assert "undefined because the split has no ground-truth cells" in md and "ped_dyn/recall_w_dyn" in md
    assert f"| {mean('Ours', 'diversity/veh_std_occupied'):.3f} |" in ours_beyond
    # Ours is the subject of the differences, each the difference of the two rows' point values
    boot = saved["bootstrap"]
    assert boot["subject"] == "ours" and set(boot["diff_ci"]) == {
        "predrnn_4ch",
        "persistence",
        "persistence_thresholded",
        "constant_velocity",
    }
    diff = boot["diff_ci"]["constant_velocity"]["soft_iou"]["diff"]
    assert diff == pytest.approx(mean("Ours", "veh/soft_iou") - mean(CONSTANT_VELOCITY, "veh/soft_iou"))
    assert "epe_m" not in boot["diff_ci"]["predrnn_4ch"]  # 4 channels predict no flow
    assert "Differences: Ours minus each other forecaster" in md


@pytest.mark.slow
def test_diversity_is_scored_over_the_k_draws_for_ours_only(report):
    nets = report["networks"]
    assert nets["Ours"]["result"]["n_diversity_batches"] == 1  # 2 val samples, batch 2, one batch
    assert nets["Ours"]["result"]["metrics"]["diversity/veh_std"]["mean"] > 0  # z ~ P differs per draw
    assert "diversity/veh_std" not in nets["PredRNN (4 ch)"]["result"]["metrics"]


# -- ablation -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_ablation_writes_table_3_and_skips_a_finished_row(forecast_store, tmp_path, monkeypatch):
    import dogmflow.model.train as train_module
    from dogmflow.model.ablate import ablate

    out = str(tmp_path / "abl")
    result = ablate(forecast_store, out, STEPS, rows=["P", "full"], progress=False)
    assert {k: v["trained"] for k, v in result["rows"].items()} == {"P": True, "full": True}
    header, rows = _csv(os.path.join(out, "table_3.csv"))
    assert header[:8] == ["Row", "D^veh", "D^dyn", "P^veh", "P^flow", "Z^ogm", "W^veh loss", "W^dyn loss"]
    assert header[8:] == [
        "EPE (m) ↓",
        "EPE (cells) ↓",
        "MSE O^unk ×1e-2 ↓",
        "MSE O^dyn ×1e-2 ↓",
        "MSE O^stat ×1e-2 ↓",
        "Veh IoU ↑",
        "Veh Recall ↑",
        "Veh R-dyn ↑",
        "Warped R-dyn Veh (W^veh) ↑",
        "Warped R-dyn Ped (W^dyn) ↑",
        "Warped R-dyn Cyc (W^dyn) ↑",
    ]
    assert rows["P"][:7] == ["", "", "✓", "✓", "", "", ""]
    assert rows["full"][:7] == ["✓"] * 7
    assert rows["P"][9:12] == ["", "", ""] and rows["P"][15] == ""  # no Z^ogm, no W^veh
    with open(os.path.join(out, "full", "eval", "metrics.json")) as f:
        m = json.load(f)["networks"]["Ours"]["result"]["metrics"]
    assert _num(rows["full"][7]) == pytest.approx(m["flow/epe"]["mean"])
    assert _num(rows["full"][8]) == pytest.approx(m["flow/epe_cells"]["mean"])
    assert _num(rows["full"][10]) == pytest.approx(100 * m["ogm/mse_dyn"]["mean"])
    assert _num(rows["full"][15]) == pytest.approx(m["w_veh/recall_dyn"]["mean"])
    assert os.path.isfile(os.path.join(out, "table_3.md"))

    def no_training(*a, **k):
        raise AssertionError("a finished row was retrained")

    monkeypatch.setattr(train_module, "train", no_training)
    again = ablate(forecast_store, out, STEPS, rows=["P", "full"], progress=False)
    assert {k: v["trained"] for k, v in again["rows"].items()} == {"P": False, "full": False}
    assert again["table"].rows == result["table"].rows
    with pytest.raises(ValueError, match="other settings"):
        ablate(forecast_store, out, STEPS.with_overrides({"train.lr": 1e-2}), rows=["P"], progress=False)


# -- command line ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_evaluate_command_writes_metrics_tables_and_figures(runs, forecast_store, tmp_path, capsys):
    from dogmflow.pipeline.cli import main

    out = str(tmp_path / "eval")
    assert (
        main(
            ["evaluate", runs["ours"], runs["rnn"], "--store", forecast_store, "--out", out, "--no-progress"]
            + ["--veh-threshold", "0.5"]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "Table I" in printed and "Table II" in printed and os.path.join(out, "tables.md") in printed
    assert "Ours, P^veh > 0.5" in printed and "PredRNN (4 ch), P^veh > 0.5" in printed  # the twins' rows
    for name in ("metrics.json", "tables.md", "table_1.csv", "table_2.csv"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    figures = os.path.join(out, "figures")
    for name, min_shape in (
        ("fig5_panel.png", (2000, 1800)),
        ("fig6_unknown.png", (400, 1200)),
        ("fig7_dynamic_recall.png", (400, 1000)),
        ("vehicle_recall.png", (400, 1000)),
    ):
        image = cv2.imread(os.path.join(figures, name))
        assert image is not None and image.shape[0] >= min_shape[0] and image.shape[1] >= min_shape[1], name
        assert image.std() > 5, f"{name} is blank"
        assert f"figure: {os.path.join(figures, name)}" in printed
    assert os.path.getsize(os.path.join(figures, "fig5_panel.gif")) > 0


# -- the S source ---------------------------------------------------------------------------------
def _store_with_s(tmp_path, s_source) -> str:

    from dogmflow.pipeline.sample_store import create_store, write_scene

    path = str(tmp_path / "store.zarr")
    create_store(
        path, dataset="synthetic", config={"s_source": s_source}, manifest={"train/a": 2, "val/b": 2}
    )
    write_scene(path, "train", "a", moving_car_samples(2, seed=0))
    write_scene(path, "val", "b", moving_car_samples(2, seed=1))
    return path


@pytest.mark.parametrize(
    "s_source, kind",
    [
        ("ground-truth vehicle raster (--s-source gt)", "gt"),
        ({"source": "mixed", "lss_scenes": ["a"], "ground_truth_scenes": ["b"], "checkpoints": []}, "mixed"),
    ],
)
def test_evaluate_and_ablate_refuse_a_store_whose_s_is_ground_truth(tmp_path, s_source, kind):
    from dogmflow.model.ablate import ablate
    from dogmflow.model.evaluate import store_s_source

    store = _store_with_s(tmp_path, s_source)
    assert store_s_source(store)["kind"] == kind
    with pytest.raises(ValueError, match="--allow-gt-s"):
        evaluate([], store, str(tmp_path / "eval"), progress=False)
    assert not os.path.exists(tmp_path / "eval")  # refused before anything is written
    with pytest.raises(ValueError, match="--allow-gt-s"):
        ablate(store, str(tmp_path / "abl"), STEPS, rows=["P"], progress=False)
    assert not os.path.exists(tmp_path / "abl" / "P")  # refused before any training
    report = evaluate([], store, str(tmp_path / "eval"), progress=False, allow_gt_s=True)
    assert report["s_source"]["kind"] == kind
    with open(report["files"]["tables"]) as f:
        md = f.read()
    assert "### Table I" in md and "(--allow-gt-s)" in md.split("### Table I")[1].splitlines()[0]


def test_an_lss_store_is_scored_and_named_in_the_tables(tmp_path):
    store = _store_with_s(tmp_path, {"source": "lss", "checkpoints": ["lss/step_1"], "grid": {}})
    report = evaluate([], store, str(tmp_path / "eval"), progress=False)
    with open(report["files"]["tables"]) as f:
        md = f.read()
    titles = [line for line in md.splitlines() if line.startswith("### ")]
    assert titles and all(line.endswith("S from LSS; grid 240 x 240 at 0.25 m (60 m)") for line in titles)
    assert report["dynamic_vehicle_mask"] == "fut_veh_dyn"


@pytest.mark.slow
def test_the_command_line_refuses_a_gt_store_unless_allowed(runs, tmp_path, capsys):
    from dogmflow.pipeline.cli import main

    store = _store_with_s(tmp_path, "ground-truth vehicle raster (--s-source gt)")
    args = ["evaluate", runs["ours"], "--store", store, "--out", str(tmp_path / "eval"), "--no-progress"]
    assert main(args + ["--no-figures"]) != 0
    assert "--allow-gt-s" in capsys.readouterr().err
    assert main(args + ["--no-figures", "--allow-gt-s"]) == 0
    assert "S = ground-truth vehicle raster" in capsys.readouterr().out


def test_a_thresholded_twin_scores_the_binary_grid_and_gets_its_own_differences(
    runs, forecast_store, tmp_path
):
    """--veh-threshold 0.5: the twin's soft-IoU and soft-recall are the network's binary IoU and
    recall at 0.5 (the soft metrics of a {0, 1} grid), its flow is the network's, and its
    differences to the references come on the same resamples."""
    report = evaluate(
        [runs["ours"]], forecast_store, str(tmp_path), progress=False, n_resamples=200, veh_threshold=0.5
    )
    raw, twin = report["networks"]["Ours"], report["networks"]["Ours, P^veh > 0.5"]
    assert twin["key"] == "ours_thresholded" and twin["veh_threshold"] == 0.5 and twin["kind"] == "network"
    r, t = raw["result"]["metrics"], twin["result"]["metrics"]
    assert t["veh/soft_iou"]["per_tau"] == pytest.approx(r["veh/iou"]["per_tau"], abs=1e-9)
    assert t["veh/soft_recall"]["per_tau"] == pytest.approx(r["veh/recall"]["per_tau"], abs=1e-9)
    assert t["flow/epe"]["per_tau"] == r["flow/epe"]["per_tau"]
    boot = report["bootstrap"]
    assert boot["subject"] == "ours" and boot["subject_thresholded"] == "ours_thresholded"
    assert set(boot["diff_ci_thresholded"]) == set(boot["metrics"]) - {"ours_thresholded"}
    # the twin minus the raw network is minus the raw network minus the twin, on the same draws
    a = boot["diff_ci_thresholded"]["ours"]["soft_iou"]
    b = boot["diff_ci"]["ours_thresholded"]["soft_iou"]
    assert a["diff"] == pytest.approx(-b["diff"]) and a["ci"] == pytest.approx([-b["ci"][1], -b["ci"][0]])
    tables = all_tables(report)
    twin_rows = [row for row, _ in tables["table_2"].rows if row.startswith("Ours, P^veh")]
    assert twin_rows == ["Ours, P^veh > 0.5"]  # P^veh only: its W^veh is the network's
    assert [row for row, _ in tables["training"].rows] == ["Ours"]  # it trained nothing of its own
    assert "Ours, P^veh > 0.5" not in [row for row, _ in tables["beyond"].rows]
    with pytest.raises(ValueError, match="threshold must lie in"):
        evaluate([runs["ours"]], forecast_store, str(tmp_path / "bad"), progress=False, veh_threshold=1.5)
