"""Helper functions and constants that test files in several folders share (the fixtures are in
conftest.py). A test file imports these from here, never from another test file.

Imported as ``from helpers import ...``: pytest's default ``prepend`` import mode puts ``tests/``
on ``sys.path`` when it loads ``tests/conftest.py`` (the test folders are not packages). This module
imports numpy and torch, so ``tests/conftest.py`` imports it inside its fixtures only, after it has
set the thread counts those libraries read when they load.
"""

from __future__ import annotations

import os
import socket
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

from dogmflow.datasets import geometry
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import LidarSweep
from dogmflow.datasets.shards import array_specs
from dogmflow.model.config import ForecastConfig, NetworkConfig, TrainConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
#: The real-data slices (nuScenes keyframe, Lyft tables), with their README and licence.
REALDATA = REPO_ROOT / "tests" / "data" / "realdata"
#: Pictures the tests draw for a person to look at (never read back by a test).
ARTIFACTS = (
    Path(os.environ.get("DOGMFLOW_TEST_ARTIFACTS") or tempfile.gettempdir()) / "dogmflow-test-artifacts"
)


# -- the moving-car store ---------------------------------------------------------------------------


def moving_car_samples(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Schema-valid samples with a known answer: a 4 x 2 m car driving +x at 2 m/s (1 m per 0.5 s
    step = 4 cells up the grid), a static wall, and a DOGM that agrees with both: ``n`` samples of
    every array of :func:`datasets.shards.array_specs` (the 240 x 240 sample grid of 0.25 m)."""
    rng = np.random.default_rng(seed)
    out = {name: np.zeros((n,) + shape, dtype) for name, (shape, dtype) in array_specs().items()}
    for i in range(n):
        r0, c0 = 130 + int(rng.integers(-20, 20)), 100 + int(rng.integers(-40, 40))
        unk = np.full((240, 240), 0.2, np.float32)
        for slot in range(8):  # 3 past frames, 5 futures; the car is 16 x 8 cells
            r = r0 - 4 * (slot - 2)
            stat = np.zeros((240, 240), np.float32)
            stat[20:24, :] = 0.9  # the wall across the road ahead
            dyn = np.zeros((240, 240), np.float32)
            dyn[r : r + 16, c0 : c0 + 8] = 0.9
            unk_now = np.minimum(unk, 1.0 - stat - dyn)  # probabilities: the store verifies them
            if slot < 3:
                out["inputs"][i, slot, 0], out["inputs"][i, slot, 1], out["inputs"][i, slot, 2] = (
                    unk_now,
                    stat,
                    dyn,
                )
                out["inputs"][i, slot, 3, r : r + 16, c0 : c0 + 8] = 2.0  # vx, m/s
                out["inputs"][i, slot, 5, r : r + 16, c0 : c0 + 8] = 1.0  # S
                if slot == 2:
                    out["det"][i, :, r : r + 16, c0 : c0 + 8] = 1
                    out["det_dyn_class"][i, 0, r : r + 16, c0 : c0 + 8] = 1  # a moving vehicle
                continue
            f = slot - 3
            out["fut_veh"][i, f, r : r + 16, c0 : c0 + 8] = 1
            out["fut_veh_dyn"][i, f, r : r + 16, c0 : c0 + 8] = 1  # 2 m/s: dynamic
            out["fut_flow_valid"][i, f, r : r + 16, c0 : c0 + 8] = 1  # seen at every step
            out["fut_flow"][i, f, 0, r : r + 16, c0 : c0 + 8] = -1.0  # origin 1 m behind (-x)
            out["fut_ogm"][i, f] = np.stack([unk_now, stat, dyn])
        out["meta"][i] = (i, 1_000_000 * i, i)
    return out


# -- the tiny forecaster ------------------------------------------------------------------------------

#: A 32 x 32 grid of 0.25 m: the forecaster's code paths in milliseconds.
SMALL_GRID = GridSpec(32, 32, 0.25)


def tiny_config(**train) -> ForecastConfig:
    """The forecaster at a size a CPU trains in seconds; ``train`` overrides :class:`TrainConfig`."""
    net = NetworkConfig(
        encoder_channels=(8, 8, 8, 16),
        lstm_layers=2,
        hidden=16,
        latent_dim=4,
        gru_layers=2,
        head_channels=(8, 8, 8),
        future_encoder_channels=(4, 4, 8, 8),
    )
    return ForecastConfig(
        network=net, train=TrainConfig(**{"workers": 0, "log_every": 1, "image_every": 0, **train})
    )


def random_batch(grid: GridSpec, B: int = 2, seed: int = 0) -> dict:
    """A well-formed random batch on ``grid`` (H, W): inputs <B, 3, 6, H, W> (probabilities that sum
    to 1, velocities, S), det <B, 2, H, W>, fut_veh <B, 5, H, W>, fut_flow <B, 5, 2, H, W> (m, on
    vehicle cells only), fut_ogm <B, 5, 3, H, W>."""
    g = torch.Generator().manual_seed(seed)
    H, W = grid.shape
    P = torch.rand(B, 3, 4, H, W, generator=g)
    P = P / P.sum(dim=2, keepdim=True)
    inputs = torch.cat(
        [P[:, :, [3, 1, 2]], torch.randn(B, 3, 2, H, W, generator=g), torch.rand(B, 3, 1, H, W, generator=g)],
        2,
    )
    fut_veh = (torch.rand(B, 5, H, W, generator=g) > 0.9).float()
    ogm = torch.rand(B, 5, 4, H, W, generator=g)
    ogm = (ogm / ogm.sum(2, keepdim=True))[:, :, :3]
    return {
        "inputs": inputs,
        "det": (torch.rand(B, 2, H, W, generator=g) > 0.9).float(),
        "fut_veh": fut_veh,
        "fut_flow": torch.randn(B, 5, 2, H, W, generator=g) * fut_veh[:, :, None],
        "fut_ogm": ogm,
        "meta": torch.zeros(B, 3, dtype=torch.int64),
        "scene": ["s"] * B,
    }


# -- processes -----------------------------------------------------------------------------------------


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a torch.distributed rendezvous)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- ray-cast HDL-32E sweeps (the DOGM tests) -----------------------------------------------------------

SENSOR = np.array([0.943713, 0.0, 1.84023])  # nuScenes LIDAR_TOP in the ego frame


def footprint_mask(grid: GridSpec, center_xy, size_wl, yaw: float, grow_m: float = 0.0) -> np.ndarray:
    """<bool: H, W> cells of a yawed box footprint (ego frame), optionally grown on every side."""
    w, l = size_wl
    corners = geometry.box_corners(center_xy, (w + 2 * grow_m, l + 2 * grow_m, 0.0), yaw)
    mask = np.zeros(grid.shape, dtype=np.uint8)
    cv2.fillConvexPoly(mask, np.round(grid.pixel_from_metres(corners)).astype(np.int32), 1)
    return mask.astype(bool)


def hdl32_rays(n_azimuth: int = 1084) -> np.ndarray:
    """<3, 32 * n_azimuth> unit directions of an HDL-32E sweep."""
    el = np.deg2rad(np.linspace(-30.67, 10.67, 32))
    az = np.linspace(0, 2 * np.pi, n_azimuth, endpoint=False)
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]).reshape(3, -1)


def cast_hdl32(surface, boxes, max_range: float = 70.0, noise: float = 0.02, seed: int = 0):
    """Ray-cast an HDL-32E at SENSOR against a height field z = surface(x, y) and upright boxes.

    :param boxes: [(xmin, xmax, ymin, ymax, height)] or [(..., height, clearance)], each standing
        on the surface at its centre; with a clearance its body starts that high (a car's), else
        it reaches 1 m below the surface.
    :return: (points <float32: 3, n>, label <int: n>: -1 ground, i box i).
    """
    d = hdl32_rays()
    o = SENSOR[:, None]
    # height field: march along the rays, then refine the first crossing by bisection
    t = np.arange(0.1, max_range, 0.1, dtype=np.float32)
    best = np.full(d.shape[1], np.inf)
    label = np.full(d.shape[1], -2)
    for chunk in np.array_split(np.arange(d.shape[1]), 8):
        p = o[:, :, None].astype(np.float32) + d[:, chunk, None].astype(np.float32) * t
        below = p[2] < surface(p[0], p[1])
        k = below.argmax(axis=1)
        hit = below.any(axis=1)
        idx, k = chunk[hit], k[hit]
        lo, hi = t[k - 1].astype(np.float64), t[k].astype(np.float64)
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            q = o + d[:, idx] * mid
            above = q[2] > surface(q[0], q[1])
            lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
        best[idx], label[idx] = hi, -1
    for b, (x0, x1, y0, y1, hgt, *clearance) in enumerate(boxes):
        base = float(surface(np.array((x0 + x1) / 2), np.array((y0 + y1) / 2)))
        bottom = base + clearance[0] if clearance else base - 1.0
        lo3, hi3 = np.array([x0, y0, bottom]), np.array([x1, y1, base + hgt])
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (lo3[:, None] - o) / d
            tb = (hi3[:, None] - o) / d
        tn = np.nanmax(np.minimum(ta, tb), axis=0)
        tf = np.nanmin(np.maximum(ta, tb), axis=0)
        hit = (tn <= tf) & (tn > 0) & (tn < best)
        best[hit], label[hit] = tn[hit], b
    keep = np.isfinite(best)
    rng = np.random.default_rng(seed)
    r = best[keep] + rng.normal(0, noise, keep.sum())
    pts = (o + d[:, keep] * r).astype(np.float32)
    return pts, label[keep]


def lidar_sweep(pts: np.ndarray) -> LidarSweep:
    """A sweep of ``pts`` <float32: 3, n> (ego frame, m) seen from :data:`SENSOR`, intensity 0."""
    return LidarSweep(points=pts, intensity=np.zeros(pts.shape[1], np.float32), origin=SENSOR)


def ray_entry(o, d, centre, size_wl, yaw) -> float:
    """Distance along the unit ray o + t d where it enters a yawed rectangle (inf if it misses)."""
    c, s = np.cos(-yaw), np.sin(-yaw)
    rot = np.array([[c, -s], [s, c]])
    lo_, ld = rot @ (o - centre), rot @ d
    half = np.array([size_wl[1] / 2, size_wl[0] / 2])  # length along the box x, width along y
    t0, t1 = -np.inf, np.inf
    for k in range(2):
        if abs(ld[k]) < 1e-12:
            if abs(lo_[k]) > half[k]:
                return np.inf
            continue
        a, b = (-half[k] - lo_[k]) / ld[k], (half[k] - lo_[k]) / ld[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t0 if t0 <= t1 and t0 > 0 else np.inf
