"""Bad input as a user or an attacker would give it: each case gets one clear error naming the
file or record, writes nothing outside the output, and changes no folder it did not create.

The dataroot is a copy of the repo's real nuScenes keyframe (one sweep, 69 boxes), edited.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest
from helpers import moving_car_samples

from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.names import path_inside, plain_name
from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
from dogmflow.datasets.publish import publish_folder, start_folder
from dogmflow.pipeline.cli import main

VERSION = "v1.0-derived"


def _in_a_process_of_its_own(body: str) -> tuple[list[str], int]:
    """(the lines ``body`` printed, its peak RSS in MB) from a fresh interpreter: the peak of the
    read alone. VmHWM, since ru_maxrss carries over from the parent."""
    import subprocess
    import sys

    peak = (
        "print([int(l.split()[1]) // 1024 for l in open('/proc/self/status') if l.startswith('VmHWM:')][0])\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", body + peak], capture_output=True, text=True, check=True, timeout=120
    )
    *lines, peak_mb = done.stdout.strip().splitlines()
    return lines, int(peak_mb)


#: A small, quick filter: the cases are about names and paths, not the DOGM.
LIGHT = ["--extent", "20", "--resolution", "0.2", "--particles", "10000", "--births", "1000"]


@pytest.fixture
def dataroot(realdata_dir, tmp_path) -> str:
    """A writable copy of the real keyframe's dataroot, under ``tmp_path/data``."""
    root = tmp_path / "data"
    shutil.copytree(realdata_dir / "nuscenes-scene0061-kf0", root)
    return str(root)


def _edit_table(root: str, table: str, edit) -> None:
    path = os.path.join(root, VERSION, f"{table}.json")
    with open(path) as f:
        records = json.load(f)
    edit(records)
    with open(path, "w") as f:
        json.dump(records, f)


def _tree(folder) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", ["../../x/evil", "ABSOLUTE"])
def test_a_scene_name_that_is_a_path_writes_nothing_outside_out(dataroot, tmp_path, capsys, name):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("the user's file")
    name = str(victim) if name == "ABSOLUTE" else name
    _edit_table(dataroot, "scene", lambda recs: recs[0].update(name=name))
    before = _tree(tmp_path)
    out = tmp_path / "out"
    argv = ["frames", "--dataroot", dataroot, "--version", VERSION, "--out", str(out / "frames")]
    assert main(argv + ["--workers", "1", *LIGHT]) != 0
    assert (victim / "keep.txt").read_text() == "the user's file"
    written = {p for p in _tree(tmp_path) if p not in before}
    assert written and all(p.startswith(str(out)) for p in written), written
    failures = json.loads((out / "frames" / "failures.json").read_text())
    assert (
        list(failures) == [name]
        and "scene.json" in failures[name]
        and "plain path component" in failures[name]
    )


def test_a_bad_scene_name_is_one_error_naming_the_table_and_record(dataroot):
    _edit_table(dataroot, "scene", lambda recs: recs[0].update(name="../evil"))
    adapter = NuScenesAdapter(dataroot, VERSION)
    with pytest.raises(
        DatasetError, match=r"scene\.json: scene record \w+: the name '\.\./evil' holds a path"
    ):
        adapter.load_scene("../evil")


@pytest.mark.parametrize("filename", ["/etc/hostname", "../outside.pcd.bin", "samples/../../outside.pcd.bin"])
def test_a_sensor_filename_outside_the_dataroot_is_refused(dataroot, filename):
    def edit(recs):
        lidar = next(r for r in recs if "LIDAR_TOP" in r["filename"])
        lidar["filename"] = filename

    _edit_table(dataroot, "sample_data", edit)
    with pytest.raises(DatasetError, match=r"sample_data\.json.*sample_data \w+ filename .* points outside"):
        NuScenesAdapter(dataroot, VERSION).load_scene("scene-0061")


def test_a_split_named_as_a_path_is_refused(dataroot):
    path = os.path.join(dataroot, VERSION, "splits.json")
    with open(path, "w") as f:
        json.dump({"../train": ["scene-0061"]}, f)
    with pytest.raises(DatasetError, match=r"splits\.json: a split of the split file: the name '\.\./train'"):
        NuScenesAdapter(dataroot, VERSION).splits()


@pytest.mark.parametrize("name", ["", ".", "..", "a/b", "/abs", ".hidden", "a\x00b", "a\nb", "x" * 256, 7])
def test_plain_name_refuses_anything_but_one_path_component(name):
    with pytest.raises(DatasetError, match="plain path component"):
        plain_name(name, "scene record t", path="scene.json")


def test_plain_names_and_paths_under_the_root_pass():
    assert plain_name("scene-0061", "scene") == "scene-0061"
    assert path_inside("/data", "samples/LIDAR_TOP/a.bin", "f") == "/data/samples/LIDAR_TOP/a.bin"
    assert path_inside("/data", "samples/../sweeps/a.bin", "f") == "/data/samples/../sweeps/a.bin"


def test_publish_replaces_only_a_folder_it_wrote(tmp_path):
    final = tmp_path / "scene-0001"
    final.mkdir()
    (final / "notes.txt").write_text("the user's own folder")
    tmp = start_folder(str(final))
    (open(os.path.join(tmp, "COMPLETE"), "w")).close()
    with pytest.raises(DatasetError, match="refusing to replace it: it holds no COMPLETE"):
        publish_folder(tmp, str(final), marker="COMPLETE")
    assert (final / "notes.txt").read_text() == "the user's own folder" and not os.path.exists(tmp)
    (final / "COMPLETE").write_text("")  # a folder it did write is replaced
    tmp = start_folder(str(final))
    (open(os.path.join(tmp, "COMPLETE"), "w")).close()
    publish_folder(tmp, str(final), marker="COMPLETE")
    assert sorted(os.listdir(final)) == ["COMPLETE"]


def test_a_sparse_2gb_sweep_is_refused_by_its_size_without_reading_it(tmp_path):
    """A 2 GB file that takes a few kB on disk: refused with its name, at a peak RSS under 1 GB."""

    path = tmp_path / "sparse.pcd.bin"
    with open(path, "wb") as f:
        f.truncate(2_000_000_000)  # 100 M points of zeros, none of them on disk
    (message,), peak_mb = _in_a_process_of_its_own(
        "from dogmflow.datasets.errors import DatasetError\n"
        "from dogmflow.datasets.sensor_io import read_lidar_bin\n"
        "try:\n"
        f"    read_lidar_bin({str(path)!r}, scene='s')\n"
        "except DatasetError as exc:\n"
        "    print(exc)\n"
    )
    assert str(path) in message and "100000000 points" in message and "more than the 2000000" in message
    assert peak_mb < 1024


def _duplicate_first_annotation(root: str, shift_m: float) -> str:
    def edit(recs):
        twin = json.loads(json.dumps(recs[0]))
        twin["translation"][0] += shift_m
        recs.append(twin)

    _edit_table(root, "sample_annotation", edit)
    with open(os.path.join(root, VERSION, "sample_annotation.json")) as f:
        return json.load(f)[0]["token"]


def test_a_token_naming_two_different_records_is_an_error_naming_table_and_token(dataroot):
    token = _duplicate_first_annotation(dataroot, shift_m=3.0)
    with pytest.raises(
        DatasetError, match=rf"sample_annotation\.json: token {token} names 2 different records"
    ):
        NuScenesAdapter(dataroot, VERSION)


def test_an_exact_duplicate_record_is_a_warning(dataroot, caplog):
    token = _duplicate_first_annotation(dataroot, shift_m=0.0)
    with caplog.at_level("WARNING"):
        adapter = NuScenesAdapter(dataroot, VERSION)
    assert any("sample_annotation.json: 1 tokens appear more than once" in r.message for r in caplog.records)
    assert token in caplog.text and len(adapter.load_scene("scene-0061").frames[0].boxes) == 69


def _frames_argv(root: str, out, *extra: str) -> list[str]:
    return ["frames", "--dataroot", root, "--version", VERSION, "--out", str(out), "--workers", "1", *extra]


def test_a_rerun_with_other_settings_is_refused_naming_the_keys(dataroot, tmp_path, capsys):
    out = tmp_path / "frames"
    assert main(_frames_argv(dataroot, out, *LIGHT)) == 0
    config = (out / "frames_config.json").read_text()
    other = [*LIGHT[:-4], "--particles", "12000", "--births", "1000"]
    capsys.readouterr()
    assert main(_frames_argv(dataroot, out, *other)) == 2
    err = capsys.readouterr().err
    assert "built with other settings (dogm_config.n_particles)" in err and "--rebuild" in err
    assert (out / "frames_config.json").read_text() == config  # not rewritten to settings no scene has
    assert main(_frames_argv(dataroot, out, *other, "--rebuild")) == 0
    assert json.loads((out / "scene-0061" / "scene.json").read_text())["dogm_config"]["n_particles"] == 12000


def test_shards_refuse_a_frames_store_that_mixes_dogm_settings(dataroot, tmp_path, capsys):
    out = tmp_path / "frames"
    assert main(_frames_argv(dataroot, out, *LIGHT)) == 0
    shutil.copytree(out / "scene-0061", out / "scene-0062")  # as if resumed with other settings
    doc = json.loads((out / "scene-0062" / "scene.json").read_text())
    doc["dogm_config"]["n_particles"] = 60000
    (out / "scene-0062" / "scene.json").write_text(json.dumps(doc))
    store = tmp_path / "store.zarr"
    capsys.readouterr()
    assert main(["shards", "--frames", str(out), "--out", str(store), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "mixes DOGM settings: scene-0062 differs from scene-0061 in n_particles" in err
    assert not store.exists()


@pytest.mark.parametrize("stage", ["frames", "shards"])
def test_a_second_writer_of_one_folder_is_refused_while_the_first_runs(dataroot, tmp_path, capsys, stage):
    from dogmflow.datasets.locks import exclusive_writer

    frames, store = tmp_path / "frames", tmp_path / "store.zarr"
    assert main(_frames_argv(dataroot, frames, *LIGHT)) == 0
    lock = frames / ".dogmflow.lock" if stage == "frames" else tmp_path / "store.zarr.lock"
    argv = _frames_argv(dataroot, frames, *LIGHT, "--rebuild")
    if stage == "shards":
        argv = ["shards", "--frames", str(frames), "--out", str(store), "--workers", "1"]
    before = _tree(frames)
    capsys.readouterr()
    with exclusive_writer(str(lock), "the first run's folder"):  # the first writer, still running
        assert main(argv) == 2
    assert f"another process (pid {os.getpid()}) is writing this" in capsys.readouterr().err
    assert _tree(frames) == before and not store.exists()
    assert main(argv) == 0  # and once it has ended, the same command runs


@pytest.fixture
def store_copy(forecast_store, tmp_path) -> str:
    """A copy of the small moving-car store (4 train, 2 val samples), to be broken."""
    path = tmp_path / "store.zarr"
    shutil.copytree(forecast_store, path)
    return str(path)


def _shard_files(store: str, split: str, scene: str, array: str) -> list[str]:
    root = os.path.join(store, split, scene, array, "c")
    return sorted(os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs)


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_train_and_evaluate_refuse_a_store_that_fails_verify(store_copy, tmp_path, capsys, command):
    os.remove(_shard_files(store_copy, "train", "scene-a", "fut_flow")[0])
    os.remove(_shard_files(store_copy, "val", "scene-b", "fut_flow")[0])
    out = tmp_path / "run"
    argv = ["train", "--store", store_copy, "--out", str(out), "--config", "tiny", "--max-steps", "1"]
    if command == "evaluate":
        argv = ["evaluate", str(tmp_path / "no-run"), "--store", store_copy, "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "fails verification" in err and "fut_flow" in err and "--no-verify" in err, err
    assert not out.exists()


def test_a_corrupt_chunk_names_its_array_scene_and_sample(store_copy):
    from dogmflow.datasets.shards import ShardDataset

    shard = _shard_files(store_copy, "train", "scene-a", "inputs")[0]
    with open(shard, "r+b") as f:  # one flipped byte in the first chunk's compressed bytes
        f.seek(40)
        byte = f.read(1)
        f.seek(40)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(DatasetError, match=r"cannot read inputs of sample 0 of train/scene-a: "):
        ShardDataset(store_copy, "train")[0]
    shutil.rmtree(os.path.join(store_copy, "train", "scene-a", "meta"))
    with pytest.raises(DatasetError, match=r"cannot read meta of sample 1 of train/scene-a: "):
        ShardDataset(store_copy, "train")[1]


def test_verify_says_which_scene_is_missing_in_words(store_copy):
    from dogmflow.pipeline.verify import verify_store

    shutil.rmtree(os.path.join(store_copy, "val", "scene-b"))
    problems = verify_store(store_copy, {"train/scene-a": 4, "val/scene-b": 2}).problems
    assert "val/scene-b: missing from the store, the manifest says 2 samples" in problems
    assert not any("None" in p for p in problems)


def _zstd_bomb(claimed: int) -> bytes:
    """A valid zstd frame of ``claimed`` zero bytes in RLE blocks: a few bytes per 128 KiB."""
    block = 128 * 1024
    frame = bytearray((0xFD2FB528).to_bytes(4, "little") + bytes([0xE0]) + claimed.to_bytes(8, "little"))
    left = claimed
    while left:
        n = min(block, left)
        left -= n
        frame += ((n << 3) | (1 << 1) | (1 if not left else 0)).to_bytes(3, "little") + b"\0"
    return bytes(frame)


def _bomb_shard(path: str, claimed: int) -> None:
    """Replace a one-chunk shard file by one whose chunk is a zstd bomb, checksums intact."""
    import google_crc32c
    import numpy as np

    frame = _zstd_bomb(claimed)
    chunk = frame + np.uint32(google_crc32c.value(frame)).tobytes()
    index = np.array([0, len(chunk)], "<u8").tobytes()
    with open(path, "wb") as f:
        f.write(chunk + index + np.uint32(google_crc32c.value(index)).tobytes())


def test_a_zstd_bomb_is_refused_before_it_inflates(tmp_path):
    """A 30 KB chunk that inflates to 1e9 bytes: verify and the reader name it, at a peak RSS
    under 1 GB (they read it in a process of their own here, to measure that)."""

    from dogmflow.pipeline.sample_store import create_store, write_scene

    store = str(tmp_path / "store.zarr")
    create_store(store, dataset="synthetic", config={}, manifest={"train/scene-a": 1})
    write_scene(store, "train", "scene-a", moving_car_samples(1))
    (shard,) = _shard_files(store, "train", "scene-a", "fut_flow")
    _bomb_shard(shard, 10**9)
    assert os.path.getsize(shard) < 64_000
    (verified, read), peak_mb = _in_a_process_of_its_own(
        "from dogmflow.datasets.errors import DatasetError\n"
        "from dogmflow.datasets.shards import ShardDataset\n"
        "from dogmflow.pipeline.verify import verify_store\n"
        f"print([p for p in verify_store({store!r}).problems if 'fut_flow' in p][0])\n"
        "try:\n"
        f"    ShardDataset({store!r}, 'train')[0]\n"
        "except DatasetError as exc:\n"
        "    print(exc)\n"
    )
    assert "claims 1000000000 bytes" in verified and "refused before inflating" in verified
    assert "cannot read fut_flow of sample 0 of train/scene-a" in read and "claims 1000000000 bytes" in read
    assert peak_mb < 1024


class _Payload:
    """An object that a pickle could only rebuild by running this module's code."""

    def __reduce__(self):
        return (os.getcwd, ())


@pytest.fixture(scope="module")
def _one_step_run(forecast_store, tmp_path_factory) -> str:
    run = str(tmp_path_factory.mktemp("trained") / "run")
    assert (
        main(["train", "--store", forecast_store, "--out", run, "--config", "tiny", "--max-steps", "1"]) == 0
    )
    return run


@pytest.fixture
def trained_run(_one_step_run, tmp_path) -> str:
    """A copy of a run folder with one checkpoint of the tiny network (1 step), to be broken."""
    run = str(tmp_path / "run")
    shutil.copytree(_one_step_run, run)
    return run


def _resume(store: str, run: str) -> list[str]:
    return ["train", "--store", store, "--out", run, "--config", "tiny", "--max-steps", "2", "--resume"]


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        ("step", "step must be an integer in [0, 2**53], got 1e+300"),
        ("state", "cannot read the trainer state"),
        ("pickle", "holds more than tensors (a pickle that would run code on loading): refused"),
        ("latest", "the latest pointer: the name '../../elsewhere' holds a path separator"),
    ],
)
def test_a_bad_checkpoint_is_one_line_and_resumes_nothing(store_copy, trained_run, capsys, broken, message):
    import torch

    from dogmflow.datasets.publish import read_latest

    ckpt = read_latest(os.path.join(trained_run, "checkpoints"))
    if broken == "step":
        state = json.loads(open(os.path.join(ckpt, "trainer_state.json")).read())
        with open(os.path.join(ckpt, "trainer_state.json"), "w") as f:
            json.dump({**state, "step": 1e300}, f)
    elif broken == "state":
        with open(os.path.join(ckpt, "trainer_state.json"), "w") as f:
            f.write('{"step": 1, ')
    elif broken == "pickle":
        torch.save({"state": _Payload()}, os.path.join(ckpt, "optimizer.pt"))
    else:
        with open(os.path.join(trained_run, "checkpoints", "latest"), "w") as f:
            f.write("../../elsewhere")
    before = _tree(__import__("pathlib").Path(trained_run))
    capsys.readouterr()
    assert main(_resume(store_copy, trained_run)) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and len(err.strip().splitlines()) == 1, err
    assert "weights_only=False" not in err
    assert _tree(__import__("pathlib").Path(trained_run)) == before


def _front_jpeg(realdata_dir) -> bytes:
    (path,) = (realdata_dir / "nuscenes-scene0061-kf0" / "samples" / "CAM_FRONT").glob("*.jpg")
    return path.read_bytes()


def test_a_jpeg_cut_short_and_closed_with_its_marker_is_refused(realdata_dir, tmp_path):
    from dogmflow.datasets.sensor_io import read_image_rgb

    data = _front_jpeg(realdata_dir)
    path = tmp_path / "cut.jpg"
    path.write_bytes(data[: len(data) * 6 // 10] + b"\xff\xd9")
    with pytest.raises(DatasetError, match=r"cut\.jpg: camera image is corrupt: libjpeg says 'Corrupt JPEG"):
        read_image_rgb(str(path))


def test_a_huge_jpeg_is_refused_from_its_header_before_decoding(realdata_dir, tmp_path):
    from dogmflow.datasets.sensor_io import read_image_rgb

    data = bytearray(_front_jpeg(realdata_dir))
    sof = data.index(b"\xff\xc0")  # baseline frame header: length, precision, height, width
    for side in (30000, 8000):  # PIL refuses the first itself, unless a library lifted its bound
        data[sof + 5 : sof + 9] = side.to_bytes(2, "big") * 2
        path = tmp_path / "huge.jpg"
        path.write_bytes(bytes(data))
        with pytest.raises(DatasetError, match=r"huge\.jpg: camera image .*more than the 50000000 pixels"):
            read_image_rgb(str(path))


def test_a_png_named_jpg_is_read_with_a_warning_not_called_truncated(tmp_path, caplog):
    import cv2
    import numpy as np

    from dogmflow.datasets.sensor_io import read_image_rgb

    picture = np.zeros((9, 16, 3), np.uint8)
    picture[:, :, 2] = 200  # red, in OpenCV's BGR
    path = tmp_path / "cam.jpg"
    path.write_bytes(cv2.imencode(".png", picture)[1].tobytes())
    with caplog.at_level("WARNING"):
        rgb = read_image_rgb(str(path))
    assert rgb.shape == (9, 16, 3) and rgb[0, 0, 0] == 200
    assert "is a PNG file, not the JPEG its name says" in caplog.text


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ('dogm.resolution="fine"', "'resolution' in section 'dogm' of config tiny must be a number"),
        (
            "model.train.bf16=maybe",
            "'bf16' in section 'train' of section 'model' of config tiny must be true",
        ),
        (
            "model.train.max_steps=2.5",
            "'max_steps' in section 'train' of section 'model' of config tiny must be an integer or null, "
            "got 2.5",
        ),
        ("dogm.rows=true", "'rows' in section 'dogm' of config tiny must be an integer, got True"),
    ],
)
def test_set_values_have_their_types_checked_naming_the_key(tmp_path, capsys, setting, message):
    out = tmp_path / "out"
    argv = ["run", "--dataroot", str(tmp_path), "--version", "v", "--out", str(out), "--config", "tiny"]
    assert main(argv + ["--set", setting]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_an_unknown_section_of_a_run_config_names_itself(tmp_path, capsys):
    config = tmp_path / "mine.json"
    config.write_text(json.dumps({"description": "mine", "dogm": {"rows": 100}, "extra": {}}))
    argv = ["frames", "--dataroot", str(tmp_path), "--version", "v", "--out", str(tmp_path / "f")]
    assert main(argv + ["--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'extra' in config" in err and "'description'" not in err.split(";")[0]


def test_shards_takes_config_and_set_as_every_stage_does(dataroot, tmp_path):
    from dogmflow.datasets.shards import store_grid

    frames, store = tmp_path / "frames", tmp_path / "store.zarr"
    assert main(_frames_argv(dataroot, frames, *LIGHT)) == 0
    argv = [
        "shards",
        "--frames",
        str(frames),
        "--out",
        str(store),
        "--config",
        "tiny",
        "--set",
        "shards.cells=100",
    ]
    assert main(argv) in (0, 1)  # one keyframe makes no sample; the store and its grid exist
    assert (store_grid(str(store)).rows, store_grid(str(store)).resolution) == (100, 0.5)


def test_shards_refuse_to_write_a_store_into_a_folder_of_other_files(dataroot, tmp_path, capsys):
    frames = tmp_path / "frames"
    assert main(_frames_argv(dataroot, frames, *LIGHT)) == 0
    before = _tree(__import__("pathlib").Path(dataroot))
    capsys.readouterr()
    assert main(["shards", "--frames", str(frames), "--out", dataroot, "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "no zarr.json, not a sample store: refusing to write a store into it" in err
    assert _tree(__import__("pathlib").Path(dataroot)) == before


@pytest.mark.parametrize("command", ["train-lss", "evaluate", "train"])
def test_an_output_that_is_a_file_is_refused_before_the_work(store_copy, tmp_path, capsys, command):
    out = tmp_path / "out"
    out.write_text("a file")
    argv = {
        "train-lss": ["train-lss", "--frames", str(tmp_path / "frames"), "--out", str(out)],
        "evaluate": ["evaluate", str(tmp_path / "run"), "--store", store_copy, "--out", str(out)],
        "train": ["train", "--store", store_copy, "--out", str(out), "--config", "tiny"],
    }[command]
    assert main(argv) == 2
    assert f"{out}: the output exists and is not a folder" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("attribute", "value", "message"),
    [
        ("grid", {"rows": 200000, "cols": 200000, "resolution": 0.25}, "past 4096 a side"),
        ("grid", "120x120", "a sample grid must be {rows, cols, resolution}"),
        ("manifest", "everything", "attribute manifest must be"),
        ("config", "paper", "attribute config must be a JSON object"),
    ],
)
def test_a_store_whose_attributes_lie_is_refused_naming_its_zarr_json(store_copy, attribute, value, message):
    from dogmflow.datasets.shards import ShardDataset

    path = os.path.join(store_copy, "zarr.json")
    doc = json.loads(open(path).read())
    doc["attributes"][attribute] = value
    with open(path, "w") as f:
        json.dump(doc, f)
    with pytest.raises(DatasetError, match=rf"zarr\.json: .*{__import__('re').escape(message)}"):
        ShardDataset(store_copy, "train")


def test_a_box_of_1e30_m_is_refused_naming_its_annotation(dataroot):
    _edit_table(dataroot, "sample_annotation", lambda recs: recs[0].update(size=[1e30, 1e30, 1.7]))
    with pytest.raises(DatasetError, match=r"sample_annotation.*a side over 100 m is no agent"):
        NuScenesAdapter(dataroot, VERSION).load_scene("scene-0061")


def test_a_jumping_ego_pose_is_a_warning_naming_the_scene_and_sweep(caplog):
    import numpy as np

    from dogmflow.datasets.records import Frame, LidarSweep
    from dogmflow.dogm_filter.config import DogmConfig
    from dogmflow.dogm_filter.filter import DogmFilter

    cfg = DogmConfig(rows=50, cols=50, resolution=0.4, n_particles=2000, n_births=200)
    sweep = LidarSweep(
        points=np.zeros((3, 0), np.float32), intensity=np.zeros(0, np.float32), origin=np.zeros(3)
    )
    flt = DogmFilter(cfg)
    for i, x in enumerate((0.0, 1.0, 51.0)):
        pose = np.eye(4)
        pose[0, 3] = x
        frame = Frame(f"sd-{i}", 1_000_000 + 100_000 * i, pose, np.eye(4), "", False, scene="scene-x")
        with caplog.at_level("WARNING"):
            dogm = flt.process(frame, sweep)
    assert dogm.reset
    assert "scene 'scene-x', sample_data sd-2, the ego pose jumps 50.0 m in 0.100 s" in caplog.text


@pytest.mark.parametrize(
    ("table", "content", "message"),
    [
        ("sensor", '{"token": "a"}', "the table must be a JSON list of records, not a dict"),
        (
            "sensor",
            '[{"channel": "LIDAR_TOP"}]',
            "record 0 of the table is not an object with a string token",
        ),
        ("visibility", "[" * 100_000 + "]" * 100_000, "the JSON is nested too deeply to be a table"),
    ],
)
def test_a_malformed_table_is_named_with_what_is_wrong(dataroot, table, content, message):
    with open(os.path.join(dataroot, VERSION, f"{table}.json"), "w") as f:
        f.write(content)
    with pytest.raises(DatasetError, match=rf"{table}\.json: {message}"):
        NuScenesAdapter(dataroot, VERSION)


def test_a_table_past_the_size_bound_is_refused_before_it_is_parsed(dataroot, monkeypatch):
    monkeypatch.setenv("DOGMFLOW_MAX_TABLE_BYTES", "30000")  # only sample_annotation.json is larger
    with pytest.raises(
        DatasetError, match=r"sample_annotation\.json: table is 36862 bytes, more than the 30000"
    ):
        NuScenesAdapter(dataroot, VERSION)


def test_encoder_weights_with_the_tiny_encoder_are_refused_not_ignored(tmp_path, capsys):
    weights = tmp_path / "b0.safetensors"
    weights.write_bytes(b"")
    argv = ["train-lss", "--frames", str(tmp_path / "frames"), "--out", str(tmp_path / "lss")]
    assert main(argv + ["--config", "tiny", "--encoder-weights", str(weights)]) == 2
    err = capsys.readouterr().err
    assert "are EfficientNet-B0's, and the encoder is 'tiny'" in err and not (tmp_path / "lss").exists()


def test_inspect_and_online_refuse_a_scene_named_as_a_path(dataroot, tmp_path, capsys):
    """The other commands that write per scene: inspect names the record and skips the scene,
    online refuses it; neither writes outside its --out."""
    _edit_table(dataroot, "scene", lambda recs: recs[0].update(name="../../x/evil"))
    before = _tree(tmp_path)
    pictures = tmp_path / "pictures"
    assert main(["inspect", "--dataroot", dataroot, "--version", VERSION, "--out", str(pictures)]) == 1
    assert "SKIPPED ../../x/evil: " in capsys.readouterr().out  # every split is read, so it is found
    argv = ["online", "--dataroot", dataroot, "--version", VERSION, "--scene", "../../x/evil"]
    argv += [
        "--lss",
        str(tmp_path / "lss"),
        "--model",
        str(tmp_path / "model"),
        "--out",
        str(tmp_path / "on"),
    ]
    assert main(argv) == 2
    assert "scene.json: scene record" in capsys.readouterr().err
    written = {p for p in _tree(tmp_path) if p not in before}
    assert all(p.startswith((str(pictures), str(tmp_path / "on"))) for p in written), written
