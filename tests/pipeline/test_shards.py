"""The Zarr v3 sample store: atomic per-scene writes, the reader, and verify catching bad stores."""

from __future__ import annotations

import os

import numpy as np
import pytest

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.shards import SCHEMA_VERSION, ShardDataset, array_specs, open_store
from dogmflow.pipeline.cli import main
from dogmflow.pipeline.sample_store import create_store, write_scene
from dogmflow.pipeline.verify import verify_store


def valid_samples(n, seed=0):
    """Samples that obey the schema's invariants (probabilities, labels, flow only on vehicles)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (shape, dtype) in array_specs().items():
        out[name] = np.zeros((n,) + shape, dtype)
    raw = rng.random((n, 3, 4, 240, 240)).astype(np.float32)
    P = raw / raw.sum(axis=2, keepdims=True)  # [free, stat, dyn, unk]
    out["inputs"][:, :, 0], out["inputs"][:, :, 1], out["inputs"][:, :, 2] = (
        P[:, :, 3],
        P[:, :, 1],
        P[:, :, 2],
    )
    out["inputs"][:, :, 3:5] = rng.normal(0, 3, (n, 3, 2, 240, 240))
    out["inputs"][:, :, 5] = rng.random((n, 3, 240, 240))
    out["fut_veh"][:, :, 100:110, 50:60] = 1
    out["fut_flow"][:, :, 0, 100:110, 50:60] = 2.0
    out["fut_ogm"][:] = out["inputs"][:, :1, :3].repeat(5, axis=1)
    out["det"][:, 0, 100:110, 50:60] = 1
    out["meta"][:, 0] = np.arange(n)
    return out


MANIFEST = {"train/scene-0001": 3, "train/scene-0002": 2, "val/scene-0003": 2}


@pytest.fixture()
def store(tmp_path):
    path = str(tmp_path / "store.zarr")
    create_store(path, dataset="synthetic", config={"test": True}, manifest=MANIFEST)
    write_scene(path, "train", "scene-0001", valid_samples(3))
    write_scene(path, "train", "scene-0002", valid_samples(2, seed=1))
    write_scene(path, "val", "scene-0003", valid_samples(2, seed=2))
    return path


def test_a_valid_store_verifies_and_reads_back(store):
    report = verify_store(store, {"train/scene-0001": 3, "train/scene-0002": 2, "val/scene-0003": 2})
    assert report.ok, report.problems
    assert report.balance["vehicle"] == pytest.approx(100 / 240**2) and report.bytes_per_split["train"] > 0
    data = ShardDataset(store, "train")
    assert len(data) == 5
    item = data[4]
    assert item["inputs"].shape == (3, 6, 240, 240) and item["fut_flow"].shape == (5, 2, 240, 240)
    assert item["scene"] == "scene-0002"
    expected = valid_samples(2, seed=1)["inputs"][1].astype(np.float32)
    np.testing.assert_array_equal(item["inputs"].numpy(), expected)
    attrs = open_store(store).attrs
    assert (
        attrs["schema_version"] == SCHEMA_VERSION == 3
        and attrs["grid"]["rows"] == 240
        and attrs["code_version"]
    )


def test_counts_against_the_manifest(store):
    report = verify_store(
        store, {"train/scene-0001": 4, "train/scene-0002": 2, "val/scene-0003": 2, "val/scene-0009": 1}
    )
    assert not report.ok
    assert any("train/scene-0001" in p for p in report.problems) and any(
        "scene-0009" in p for p in report.problems
    )


def test_an_unknown_schema_is_refused(store):
    import zarr

    zarr.open_group(store, mode="r+").attrs["schema_version"] = 99
    with pytest.raises(DatasetError, match="unknown schema version 99"):
        ShardDataset(store, "train")
    assert not verify_store(store).ok


def test_a_corrupted_shard_fails_verify_and_is_named(store, capsys):
    shard = os.path.join(store, "train", "scene-0002", "inputs", "c", "0", "0", "0", "0", "0")
    assert os.path.isfile(shard)
    with open(shard, "r+b") as f:
        f.truncate(os.path.getsize(shard) // 2)
    assert main(["verify", store]) == 1
    printed = capsys.readouterr().out
    assert "PROBLEM train/scene-0002" in printed and "FAILED" in printed
    assert "train/scene-0001" in printed  # the others are still checked


def test_bad_values_are_caught(tmp_path):
    path = str(tmp_path / "bad.zarr")
    create_store(path, dataset="synthetic", config={})
    bad = valid_samples(2)
    bad["fut_flow"][1, 2, 1, 10, 10] = 0.5  # flow where there is no vehicle
    bad["inputs"][0, 1, 3, 5, 5] = np.nan
    write_scene(path, "train", "scene-0001", bad)
    problems = " ".join(verify_store(path).problems)
    assert "flow off agents in samples 1" in problems and "NaN or inf in samples 0" in problems


def test_an_interrupted_write_is_invisible_and_reported(store):
    leftover = os.path.join(store, "train", ".scene-0004.partial-12345")
    os.makedirs(leftover)
    assert len(ShardDataset(store, "train")) == 5  # readers never see it
    report = verify_store(store)
    assert any("incomplete" in p for p in report.problems)


def test_writing_a_scene_again_replaces_it(store):
    write_scene(store, "train", "scene-0001", valid_samples(1, seed=5))
    assert len(ShardDataset(store, "train", allow_incomplete=True)) == 3
    assert verify_store(store, {**MANIFEST, "train/scene-0001": 1}).ok


def _flip_bit(path: str, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([byte ^ 0x10]))


def test_a_flipped_bit_fails_verify_naming_the_array_and_chunk(store):
    """Schema 1 had no checksum: 8 of 12 such flips passed verify with values off by up to 7e3."""
    shard = os.path.join(store, "train", "scene-0002", "fut_flow", "c", "0", "0", "0", "0", "0")
    size = os.path.getsize(shard)
    index_bytes = 2 * 16 + 4  # two chunks (samples) in this shard, then the index at the end
    _flip_bit(shard, (size - index_bytes) // 4)  # inside the first chunk's compressed bytes
    report = verify_store(store)
    assert not report.ok
    assert any(
        p.startswith("train/scene-0002/fut_flow: chunk 0 (sample 0) is corrupt") for p in report.problems
    )
    assert not any("scene-0001" in p or "scene-0003" in p for p in report.problems)


@pytest.mark.parametrize("array", ["inputs", "fut_cyc"])  # fut_cyc is all zeros: its file must exist too
def test_a_deleted_shard_file_fails_verify(store, array):
    """Zarr reads a missing shard as zeros: schema 1 stores passed verify and trained on zeros."""
    shard = os.path.join(store, "val", "scene-0003", array, "c", "0", "0", "0", "0")
    shard = shard if os.path.isfile(shard) else os.path.join(shard, "0")
    assert os.path.isfile(shard)
    os.remove(shard)
    problems = verify_store(store).problems
    assert any(p.startswith(f"val/scene-0003/{array}: shard file c/0/") and "missing" in p for p in problems)


def test_a_run_killed_after_one_of_two_scenes_is_incomplete(tmp_path):
    """The manifest is written before the first scene: a store a killed run left says so."""
    path = str(tmp_path / "store.zarr")
    create_store(path, dataset="synthetic", config={}, manifest={"train/a": 2, "val/b": 2})
    write_scene(path, "train", "a", valid_samples(2))  # ... and the run dies here
    report = verify_store(path)
    assert not report.ok and any("val/b" in p and "missing from the store" in p for p in report.problems)
    assert main(["verify", path]) == 1
    with pytest.raises(DatasetError, match="incomplete.*val/b"):
        ShardDataset(path, "train")
    assert len(ShardDataset(path, "train", allow_incomplete=True)) == 2
    write_scene(path, "val", "b", valid_samples(2, seed=3))  # the rerun completes it
    assert verify_store(path).ok and len(ShardDataset(path, "val")) == 2


def test_a_store_without_a_manifest_is_refused(tmp_path):
    path = str(tmp_path / "store.zarr")
    create_store(path, dataset="synthetic", config={})
    write_scene(path, "train", "a", valid_samples(1))
    with pytest.raises(DatasetError, match="no manifest"):
        ShardDataset(path, "train")
    assert any("no manifest" in p for p in verify_store(path).problems)


def test_leftover_partials_of_dead_writers_are_cleaned_with_a_log_line(store, caplog):
    import logging
    import subprocess
    import sys

    from dogmflow.pipeline.sample_store import begin_run

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    dead_pid = int(dead.stdout)  # that process has exited
    left = os.path.join(store, "train", f".scene-0004.partial-{dead_pid}")
    live = os.path.join(store, "train", f".scene-0005.partial-{os.getpid()}")  # a running writer
    elsewhere = os.path.join(
        store, "val", f".scene-0006.partial-{dead_pid}@another-node"
    )  # not ours to judge
    for folder in (left, live, elsewhere):
        os.makedirs(folder)
    assert any(f"writer PID {dead_pid}, which is gone" in p for p in verify_store(store).problems)
    with caplog.at_level(logging.INFO, logger="dogmflow.pipeline.sample_store"):
        removed = begin_run(store, MANIFEST)
    assert removed == [left] and not os.path.exists(left)
    assert os.path.isdir(live) and os.path.isdir(elsewhere)
    assert any(f"writer PID {dead_pid}" in r.getMessage() and left in r.getMessage() for r in caplog.records)
    os.rmdir(live)
    os.rmdir(elsewhere)
    assert verify_store(store).ok


@pytest.mark.parametrize(
    "version, change", [(1, r"no det_dyn_class / fut_veh_dyn"), (2, r"no fut_flow_valid array")]
)
def test_an_old_schema_store_gives_a_clear_error(store, version, change):
    import zarr

    zarr.open_group(store, mode="r+").attrs["schema_version"] = version
    with pytest.raises(DatasetError, match=rf"schema version {version} \({change}.*--rebuild"):
        ShardDataset(store, "train")
    assert any(f"schema version {version}" in p for p in verify_store(store).problems)


@pytest.mark.slow  # frames + shards of 3 scenes: about 20 s
def test_frames_and_shards_end_to_end_and_a_killed_run_resumes(small_world, tmp_path, capsys):
    import signal
    import subprocess
    import sys

    import zarr

    world, frames, store = small_world, tmp_path / "frames", tmp_path / "store.zarr"
    small = ["--extent", "40", "--resolution", "0.2", "--particles", "60000", "--births", "6000"]
    assert (
        main(
            [
                "frames",
                "--dataroot",
                str(world),
                "--version",
                "v1.0-synthetic",
                "--out",
                str(frames),
                "--workers",
                "2",
            ]
            + small
        )
        == 0
    )
    assert (
        main(
            ["frames", "--dataroot", str(world), "--version", "v1.0-synthetic", "--out", str(frames)] + small
        )
        == 0
    )  # all skipped
    # shards, SIGKILLed by the runner's hook right after the first scene is published
    cmd = [
        sys.executable,
        "-m",
        "dogmflow.pipeline.cli",
        "shards",
        "--frames",
        str(frames),
        "--out",
        str(store),
        "--workers",
        "1",
    ]
    env = {**os.environ, "DOGMFLOW_KILL_AFTER_UNITS": "1"}
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, timeout=300)
    assert proc.returncode == -signal.SIGKILL
    written_before = [p.name for split in ("train", "val") for p in (store / split).iterdir() if p.is_dir()]
    assert written_before == ["scene-0001"]
    killed = verify_store(str(store))  # the manifest went in before the first scene
    assert not killed.ok and sum("missing from the store" in p for p in killed.problems) == 2
    with pytest.raises(DatasetError, match="incomplete"):
        ShardDataset(str(store), "train")
    assert main(["shards", "--frames", str(frames), "--out", str(store), "--workers", "1"]) == 0  # resumes
    root = zarr.open_group(str(store), mode="r")
    manifest = dict(root.attrs["manifest"])
    assert sum(manifest.values()) == 3 * 6  # 6 s scenes: 13 keyframes, 6 complete windows each
    report = verify_store(str(store), manifest)
    assert report.ok, report.problems
    assert report.counts == manifest  # no loss, no duplicates
    assert len(ShardDataset(str(store), "train")) + len(ShardDataset(str(store), "val")) == 18

    # A --rebuild in which one scene fails, the run's verify and a standalone one agree, and the
    # scene is recorded as failed. With the same settings its old group is still good and stays;
    # with other settings (here the flow) it holds another configuration's samples and goes.
    (frames / "scene-0002" / "kf_003.npz").write_bytes(b"not a zip")
    rebuild = ["shards", "--frames", str(frames), "--out", str(store), "--workers", "1", "--rebuild"]
    for extra, kept in (([], True), (["--flow", "rigid"], False)):
        capsys.readouterr()
        assert main(rebuild + extra) == 1
        assert "verify OK" in capsys.readouterr().out
        root = zarr.open_group(str(store), mode="r")
        assert "scene-0002" in root.attrs["failures"]
        assert any("scene-0002" in root[split] for split in ("train", "val")) == kept
        assert verify_store(str(store)).ok


@pytest.mark.slow  # starts Ray
def test_the_ray_backend_on_a_local_instance(small_world, tmp_path):
    """frames + shards through Ray tasks on a local Ray instance this test starts."""
    world, frames, store = small_world, tmp_path / "frames", tmp_path / "store.zarr"
    small = ["--extent", "40", "--resolution", "0.2", "--particles", "40000", "--births", "4000"]
    ray_args = ["--backend", "ray", "--workers", "2"]
    import ray

    # one local instance for both stages (the runner uses one that is running, and leaves it running)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert (
            main(
                ["frames", "--dataroot", str(world), "--version", "v1.0-synthetic", "--out", str(frames)]
                + small
                + ray_args
            )
            == 0
        )
        assert ray.is_initialized()
        assert main(["shards", "--frames", str(frames), "--out", str(store)] + ray_args) == 0
    finally:
        ray.shutdown()
    report = verify_store(str(store))
    assert report.ok and sum(report.counts.values()) == 3 * 6


def test_a_store_made_another_way_is_detected(tmp_path):
    """The shards stage refuses to mix scenes whose S (or flow) came from another source."""
    from dogmflow.pipeline.sample_store import store_config_changes

    path = str(tmp_path / "s.zarr")
    config = {"flow_mode": "centroid", "s_source": {"source": "lss", "checkpoints": ["a/step_1"]}}
    assert store_config_changes(path, config) == set()  # no store yet
    create_store(path, dataset="synthetic", config=config)
    assert store_config_changes(path, config) == set()
    assert store_config_changes(path, {**config, "s_source": "ground-truth vehicle raster"}) == {"s_source"}
    assert store_config_changes(path, {**config, "flow_mode": "rigid"}) == {"flow_mode"}
