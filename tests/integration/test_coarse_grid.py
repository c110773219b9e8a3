"""The CPU preset grid (120 x 120 cells of 0.5 m) end to end, and training for a wall-time budget.

A store records its sample grid; the writer, the verifier, the reader, ``train`` (which builds the
network for the store's grid and saves it in the config), the metrics (EPE in cells of 0.5 m) and the
tables (which name the grid) all follow it. ``train.max_minutes`` stops a run on wall time, counted
across resumes, so that networks can race for the same budget.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from helpers import moving_car_samples, tiny_config

from dogmflow.datasets.grid import COARSE_SAMPLE_GRID, SAMPLE_GRID
from dogmflow.datasets.shards import ShardDataset, store_grid
from dogmflow.pipeline.sample_store import create_store, store_config_changes, write_scene
from dogmflow.pipeline.verify import verify_store


def coarse_samples(n: int, seed: int) -> dict:
    """The moving-car samples at half the resolution: every second cell (metres stay metres)."""
    fine = moving_car_samples(n, seed)
    return {k: v if k == "meta" else np.ascontiguousarray(v[..., ::2, ::2]) for k, v in fine.items()}


@pytest.fixture(scope="module")
def coarse_store(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("coarse") / "store.zarr")
    config = {"flow_mode": "centroid", "grid": COARSE_SAMPLE_GRID.to_dict()}
    create_store(
        path,
        "synthetic",
        config,
        grid=COARSE_SAMPLE_GRID,
        manifest={"train/scene-a": 4, "val/scene-b": 2},
    )
    write_scene(path, "train", "scene-a", coarse_samples(4, 0))
    write_scene(path, "val", "scene-b", coarse_samples(2, 1))
    return path


def test_a_store_keeps_its_grid_and_refuses_samples_of_another(coarse_store, tmp_path):
    assert store_grid(coarse_store) == COARSE_SAMPLE_GRID
    report = verify_store(coarse_store)  # the moving-car DOGM is not normalised: only shapes matter
    assert report.counts == {"train/scene-a": 4, "val/scene-b": 2}
    assert not [p for p in report.problems if "shape" in p], report.problems
    item = ShardDataset(coarse_store, "val")[0]
    assert item["inputs"].shape == (3, 6, 120, 120) and item["fut_flow"].shape == (5, 2, 120, 120)
    with pytest.raises(ValueError, match="schema says"):
        write_scene(coarse_store, "train", "scene-c", moving_car_samples(1))  # 240 x 240 samples
    # another grid is a changed setting (the shards stage then wants --rebuild)
    paper = {"flow_mode": "centroid", "grid": SAMPLE_GRID.to_dict()}
    assert store_config_changes(coarse_store, paper) == {"grid"}


@pytest.mark.slow
def test_train_builds_the_network_for_the_stores_grid_and_stops_on_its_time_budget(
    coarse_store, tmp_path, monkeypatch
):
    import dogmflow.model.train as train_module
    from dogmflow.model.evaluate import evaluate
    from dogmflow.model.train import train

    # train's clock is a fake one that moves 10 s at every reading: the budget logic is tested
    # on counted time, never on how fast this machine is
    readings = iter(range(0, 10**6, 10))
    monkeypatch.setattr(train_module, "time", SimpleNamespace(perf_counter=lambda: float(next(readings))))

    run = str(tmp_path / "run")
    # a budget of 15 s: the first step spends it; the run checkpoints and stops mid-epoch
    result = train(tiny_config(max_minutes=0.25, batch_size=2), coarse_store, run, progress=False)
    assert result.steps == 1
    with open(os.path.join(run, "config.json")) as f:
        assert json.load(f)["grid"] == COARSE_SAMPLE_GRID.to_dict()
    latest = os.path.join(run, "checkpoints", "latest")
    with open(os.path.join(run, "checkpoints", open(latest).read().strip(), "trainer_state.json")) as f:
        first = json.load(f)
    assert first["step"] == 1  # the budget stopped it mid-epoch (an epoch is 2 steps)

    # resumed with a budget of exactly the time already spent, it trains nothing: the clock goes
    # on from the saved time, not from zero
    used = tiny_config(max_minutes=first["seconds"] / 60.0, batch_size=2)
    assert train(used, coarse_store, run, resume=True, progress=False).steps == 1

    # resumed with more budget, it goes on: 2 epochs of 2 steps each
    more = tiny_config(max_minutes=60.0, batch_size=2, epochs=2)
    result = train(more, coarse_store, run, resume=True, progress=False)
    assert result.steps == 4

    # a rerun of a run whose budget is spent trains nothing and keeps its checkpoint
    spent = train(tiny_config(max_minutes=1e-6, batch_size=2, epochs=9), coarse_store, run, resume=True)
    assert spent.steps == 4 and spent.checkpoint.endswith("step_00000004")

    # a config for another grid than the store's is refused, naming both
    with pytest.raises(ValueError, match="not the store's"):
        train(
            replace(more, grid=SAMPLE_GRID.to_dict()), coarse_store, str(tmp_path / "other"), progress=False
        )

    # the curves: time/minutes grows across the resume, and every panel is drawn against it
    from dogmflow.model.curves import plot_curves, read_scalars

    scalars = read_scalars(run)
    steps, minutes = scalars["time/minutes"]
    assert list(steps) == [1, 2, 3, 4] and np.all(np.diff(minutes) > 0)
    assert "val/veh/soft_iou/mean" in scalars and not any(t.startswith("val/config") for t in scalars)
    png = plot_curves({"Ours": run}, str(tmp_path / "curves.png"), "a test run")
    import cv2

    picture = cv2.imread(png)
    assert picture is not None and picture.shape[1] > 4.5 * picture.shape[0]  # 4 panels side by side
    assert (picture < 200).any(axis=2).mean() > 0.02  # lines and text, not a blank canvas
    with open(tmp_path / "curves.json") as f:  # where the picture came from
        made = json.load(f)
    assert made["commit"] and made["runs"]["Ours"]["store"] == os.path.abspath(coarse_store)
    assert made["runs"]["Ours"]["last_step"] == 4

    report = evaluate([run], coarse_store, str(tmp_path / "eval"), progress=False)
    assert report["grid"] == COARSE_SAMPLE_GRID.to_dict()
    assert report["metric_config"]["cell_m"] == 0.5  # EPE in cells of the store's grid
    assert report["networks"]["Ours"]["trained"]["steps"] == 4
    tables = open(report["files"]["tables"]).read()
    assert "grid 120 x 120 at 0.5 m (60 m, not the paper's 240 x 240 at 0.25 m)" in tables
    assert "| Ours | 4 | 2 |" in tables  # the training table: steps, epochs
