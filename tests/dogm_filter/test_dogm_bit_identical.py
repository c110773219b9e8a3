"""The DOGM filter gives the same bits on the synthetic street world as the recorded run.

A refactor of the Numba kernels (their arguments, their helpers, the modules they live in) must
not change one bit of what the filter computes. This test runs the filter's public API
(``DogmFilter(DogmConfig()).process``, default grid and particle counts) over the first 2 s
(21 sweeps, 5 keyframes) of the synthetic world's street-case scene ("crossing", LiDAR only,
full LIDAR_TOP resolution) and compares a SHA-256 of every array at every sweep with
``tests/data/dogm_street_world_sha256.json``:

- the input: the sweep's points (so that a changed world generator reads as such, not as a
  changed filter);
- the ground model: ``classify_returns``' obstacle and ground masks and heights;
- the measurement: ``polar_scan``'s scan, last columns and lone returns, ``measurement_grid``'s
  occ, free, top_surface and top_occ;
- the filter's output (``Dogm``: P, V, V_cov, m_occ, m_free, global_from_ego, reset), which the
  frames stage stores, and its state after the sweep (the particles and the free-mass grid).

Each hash covers the dtype and shape as well as the bytes. The kernels are deterministic
whatever the thread count (parallel loops write disjoint outputs, reductions run in a fixed
order), so the hashes are the same with one Numba thread (``make test``'s workers) or two; the
recorded file was checked both ways. They are bound to the machine code, though: another CPU
(``fastmath`` kernels, vector widths), Numba, llvmlite, NumPy or Python may round differently.
The JSON records that environment and the test skips, saying so, where it differs; rewrite the
file there from a commit known to be good::

    python tests/dogm_filter/test_dogm_bit_identical.py --write
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

GOLDEN = Path(__file__).resolve().parent.parent / "data" / "dogm_street_world_sha256.json"
WORLD_SEED = 11  # the street-world tests' seed (tests/dogm_filter/test_world_dogm.py)
SCENE = "scene-0001"
DURATION_S = 2.0


def array_sha256(a: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and C-order bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def environment() -> dict[str, str]:
    """What the bits depend on besides the source: the compiler, the libraries and the CPU."""
    import llvmlite
    import llvmlite.binding as llvm
    import numba

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "llvmlite": llvmlite.__version__,
        "cpu": llvm.get_host_cpu_name(),
        "cpu_features": hashlib.sha256(llvm.get_host_cpu_features().flatten().encode()).hexdigest()[:16],
    }


def street_world_hashes(root: str) -> list[dict]:
    """Per sweep, the SHA-256 of every array the filter's stages compute (module doc)."""
    from dogmflow.datasets.nuscenes_adapter import NuScenesAdapter
    from dogmflow.datasets.synthetic import SynthConfig, generate_world
    from dogmflow.dogm_filter.config import DogmConfig
    from dogmflow.dogm_filter.filter import DogmFilter
    from dogmflow.dogm_filter.ground import classify_returns
    from dogmflow.dogm_filter.measurement import measurement_grid, polar_scan

    world_cfg = SynthConfig(scene_duration_s=DURATION_S, cameras=False)
    generate_world(root, n_scenes=1, seed=WORLD_SEED, cfg=world_cfg, workers=1)
    scene = NuScenesAdapter(root, world_cfg.version).load_scene(SCENE)
    cfg = DogmConfig()
    flt = DogmFilter(cfg)
    out = []
    for frame in scene.frames:
        sweep = frame.load_lidar()
        obstacle, ground, height = classify_returns(sweep, cfg)
        scan, last, lone = polar_scan(sweep, cfg)
        z = measurement_grid(sweep, cfg)
        dogm = flt.process(frame, sweep)
        arrays = {
            "points": sweep.points,
            "obstacle": obstacle,
            "ground": ground,
            "height": height,
            "scan": scan,
            "last": last,
            "lone": lone,
            "z_occ": z.occ,
            "z_free": z.free,
            "top_surface": z.top_surface,
            "top_occ": z.top_occ,
            "P": dogm.P,
            "V": dogm.V,
            "V_cov": dogm.V_cov,
            "m_occ": dogm.m_occ,
            "m_free": dogm.m_free,
            "global_from_ego": dogm.global_from_ego,
            "reset": np.array(dogm.reset),
            "px": flt.px,
            "py": flt.py,
            "vx": flt.vx,
            "vy": flt.vy,
            "w": flt.w,
            "age": flt.age,
            "filter_m_free": flt.m_free,
        }
        out.append(
            {
                "timestamp_us": int(frame.timestamp_us),
                "keyframe": bool(frame.is_keyframe),
                "sha256": {name: array_sha256(a) for name, a in arrays.items()},
            }
        )
    return out


def _first_difference(want: list[dict], got: list[dict]) -> str | None:
    """The first sweep and arrays whose hashes differ, the input named first; None if all agree."""
    if len(want) != len(got):
        return f"{len(got)} sweeps, recorded {len(want)}"
    for i, (a, b) in enumerate(zip(want, got)):
        if (a["timestamp_us"], a["keyframe"]) != (b["timestamp_us"], b["keyframe"]):
            return f"sweep {i}: timestamp or keyframe flag differ"
        if a["sha256"]["points"] != b["sha256"]["points"]:
            return f"sweep {i}: the world's points differ (the generator changed, not the filter)"
        names = sorted(set(a["sha256"]) | set(b["sha256"]))
        bad = [n for n in names if a["sha256"].get(n) != b["sha256"].get(n)]
        if bad:
            return f"sweep {i} ({b['timestamp_us']} us): {', '.join(bad)} differ"
    return None


def test_the_filter_is_bit_identical_on_the_street_world(tmp_path):
    recorded = json.loads(GOLDEN.read_text())
    here = environment()
    if recorded["environment"] != here:
        pytest.skip(
            f"hashes recorded on {recorded['environment']}, this is {here}: rewrite them from a "
            "known-good commit (python tests/dogm_filter/test_dogm_bit_identical.py --write)"
        )
    got = street_world_hashes(str(tmp_path / "world"))
    assert _first_difference(recorded["sweeps"], got) is None, _first_difference(recorded["sweeps"], got)


def main() -> int:
    parser = argparse.ArgumentParser(description="Record or check the DOGM street-world hashes.")
    parser.add_argument("--write", action="store_true", help=f"(re)write {GOLDEN.name}")
    parser.add_argument("--out", help="also write this run's hashes to this JSON file")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        sweeps = street_world_hashes(str(Path(root) / "world"))
    record = {"environment": environment(), "scene": SCENE, "world_seed": WORLD_SEED, "sweeps": sweeps}
    if args.out:
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    if args.write:
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {GOLDEN}")
        return 0
    if GOLDEN.exists():
        diff = _first_difference(json.loads(GOLDEN.read_text())["sweeps"], sweeps)
        print("bit-identical" if diff is None else f"DIFFERENT: {diff}")
        return 0 if diff is None else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
