"""The dogmflow command line: help, synth, inspect and the demo, run in-process."""
import os
import subprocess
import sys

import cv2
import pytest

from pipeline.cli import main


def test_help_lists_the_subcommands():
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("synth", "inspect", "demo"):
        assert command in out


def test_demo_generates_loads_summarises_and_draws(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--scenes", "2", "--small", "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "nuscenes-devkit" in printed and "scene-0001" in printed and "scene-0002" in printed
    for name in ("scene-0001", "scene-0002"):
        picture = cv2.imread(str(out / "pictures" / f"overview_{name}.png"))
        assert picture is not None and picture.shape[0] == 800 and picture.shape[1] > 800
        assert picture.std() > 20  # not a blank canvas
    # A second run reuses the world instead of regenerating it.
    mtime = os.path.getmtime(out / "world" / "v1.0-synthetic" / "scene.json")
    assert main(["demo", "--out", str(out), "--scenes", "2", "--small", "--workers", "1"]) == 0
    assert "reusing" in capsys.readouterr().out
    assert os.path.getmtime(out / "world" / "v1.0-synthetic" / "scene.json") == mtime


def test_inspect_reports_a_missing_dataroot_cleanly(tmp_path, capsys):
    assert main(["inspect", "--dataroot", str(tmp_path / "nope"), "--version", "v1.0-mini"]) == 2
    assert "dataroot does not exist" in capsys.readouterr().err


def test_inspect_reads_the_real_nuscenes_keyframe(shared_dir, tmp_path, capsys):
    root = shared_dir / "realdata" / "nuscenes-scene0061-kf0"
    assert main(["inspect", "--dataroot", str(root), "--version", "v1.0-derived", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "scene-0061" in printed and "34688" in printed
    assert cv2.imread(str(tmp_path / "overview_scene-0061.png")) is not None
