"""The stage runner and the stages on top of it: a failing unit is reported and the others go on,
a rerun skips what is complete, a full disk keeps what was written, and the kill hook fires at a
known point."""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dogmflow.pipeline.cli import main
from dogmflow.pipeline.executor import KILL_AFTER_ENV, run_units

SCENE = "scene-0061"
TINY_DOGM = ["--extent", "20", "--resolution", "0.2", "--particles", "4000", "--births", "400"]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_unit_is_reported_and_the_others_go_on(workers):
    seen = []
    units = [("a", (4.0,)), ("b", (-1.0,)), ("c", (9.0,))]
    results = run_units(math.sqrt, units, workers=workers, on_result=lambda r: seen.append(r.name))
    assert [r.name for r in results] == ["a", "b", "c"]  # input order, whatever the completion order
    assert [r.ok for r in results] == [True, False, True]
    assert results[0].value == 2.0 and results[2].value == 3.0
    assert results[1].detail == "ValueError: math domain error"
    assert sorted(seen) == ["a", "b", "c"]  # the hook saw every unit once


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        run_units(math.sqrt, [("a", (1.0,))], workers=0)


def test_the_kill_hook_stops_the_process_right_after_unit_n(tmp_path):
    code = (
        "import pathlib, sys\n"
        "from dogmflow.pipeline.executor import run_units\n"
        "d = pathlib.Path(sys.argv[1])\n"
        "run_units(pathlib.Path.touch, [(n, (d / n,)) for n in 'abc'])\n"
    )
    env = {**os.environ, KILL_AFTER_ENV: "2"}
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, capture_output=True)
    assert done.returncode == -9  # SIGKILL, as a kill -9 from outside
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


@pytest.fixture()
def dataroot(realdata_dir: Path, tmp_path: Path) -> Path:
    """A copy of the real one-keyframe nuScenes slice, to be broken by the tests."""
    root = tmp_path / "nuscenes"
    shutil.copytree(realdata_dir / "nuscenes-scene0061-kf0", root)
    return root


def _frames(root: Path, out: Path, *extra: str) -> int:
    argv = [
        "frames",
        "--dataroot",
        str(root),
        "--version",
        "v1.0-derived",
        "--out",
        str(out),
        "--workers",
        "1",
    ]
    return main(argv + TINY_DOGM + list(extra))


@pytest.mark.slow
def test_frames_resume_skips_complete_scenes_and_a_broken_scene_is_reported(dataroot, tmp_path, capsys):
    out = tmp_path / "frames"
    assert _frames(dataroot, out) == 0
    assert "1 scenes done, 0 already complete, 0 failed" in capsys.readouterr().out
    kf = out / SCENE / "kf_000.npz"
    before = kf.read_bytes()
    assert _frames(dataroot, out) == 0
    assert "0 scenes done, 1 already complete" in capsys.readouterr().out
    assert json.loads((out / "frames_config.json").read_text())["dogm_config"]["rows"] == 100  # resolved
    # The scene's sweep goes missing: --rebuild fails that scene, names the file, keeps the old output.
    for sweep in (dataroot / "samples" / "LIDAR_TOP").iterdir():
        sweep.unlink()
    assert _frames(dataroot, out, "--rebuild") == 1
    printed = capsys.readouterr().out
    assert f"FAILED {SCENE}" in printed and "LIDAR_TOP" in printed
    assert SCENE in json.loads((out / "failures.json").read_text())
    assert kf.read_bytes() == before and (out / SCENE / "COMPLETE").is_file()


@pytest.mark.slow
def test_a_full_disk_keeps_what_was_written_and_exits_non_zero(dataroot, tmp_path, monkeypatch, capsys):
    from dogmflow.pipeline.stages import frames as frames_module

    out = tmp_path / "frames"
    assert _frames(dataroot, out) == 0
    before = (out / SCENE / "kf_000.npz").read_bytes()
    capsys.readouterr()

    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(frames_module, "write_keyframe", full)  # the scene's keyframe files
    real_write_json = frames_module.write_json
    monkeypatch.setattr(
        frames_module,
        "write_json",
        lambda p, d: full(p) if p.endswith("failures.json") else real_write_json(p, d),
    )
    assert _frames(dataroot, out, "--rebuild") == 1
    printed = capsys.readouterr().out
    assert f"FAILED {SCENE}: OSError" in printed and "No space left on device" in printed
    assert f"PROBLEM cannot write {out / 'failures.json'}" in printed
    assert (out / SCENE / "kf_000.npz").read_bytes() == before  # the complete scene is untouched
    assert not [p for p in os.listdir(out) if ".partial-" in p]  # no half-written scene left behind

    # A full disk on the first write of the stage: one error line naming the file.
    monkeypatch.setattr(frames_module, "write_json", full)
    assert _frames(dataroot, tmp_path / "other") == 2
    err = capsys.readouterr().err
    assert err.strip() == f"error: {tmp_path / 'other' / 'frames_config.json'}: No space left on device"


def _alive_with(marker: str) -> list[int]:
    """Pids of the live (not zombie) processes whose environment holds ``marker``."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/environ", "rb") as f:
                if marker.encode() not in f.read():
                    continue
            with open(f"/proc/{entry}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                    pids.append(int(entry))
        except OSError:  # gone meanwhile, or not ours to read
            continue
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the kernel's parent-death signal")
def test_the_workers_die_with_a_killed_stage(tmp_path):
    """A ``kill -9`` of the stage's process takes its worker processes with it: none goes on
    writing beside the next run."""
    import time
    import uuid

    marker = f"DOGMFLOW_TEST_RUN={uuid.uuid4().hex}"
    code = (
        "import time\n"
        "from dogmflow.pipeline.executor import run_units\n"
        "run_units(time.sleep, [('a', (0.5,)), ('b', (120.0,)), ('c', (120.0,))], workers=2)\n"
    )
    key, value = marker.split("=")
    env = {**os.environ, KILL_AFTER_ENV: "1", key: value}
    # no pipes: an orphaned worker would hold them open, and run() would wait for it
    done = subprocess.run([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL, timeout=120)
    assert done.returncode == -9
    deadline = time.monotonic() + 10
    while _alive_with(marker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _alive_with(marker) == []
