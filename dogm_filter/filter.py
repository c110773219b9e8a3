"""The DOGM filter: one update per LiDAR sweep, in time order, with the full SE(2) ego motion.

State lives in the ego frame of the latest sweep. Between sweeps, particles are predicted with
constant velocity and then moved by ``ego_new_from_ego_old`` (rotation *and* translation, at
sub-cell precision), their velocities rotated; the free-mass grid is resampled through the same
transform. Nothing is shifted by whole cells, so a turning ego keeps walls in place.

Backends: ``'numba'`` (:mod:`dogm_filter.particles`) and ``'numpy'`` (:mod:`dogm_filter.reference`),
the same steps and the same random draws.
"""

from __future__ import annotations

import ctypes
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from dogmflow.datasets import geometry
from dogmflow.datasets.records import Frame, LidarSweep

from . import particles, reference, rng, states
from .config import DogmConfig
from .kernel_params import BirthModel, GridGeometry, MassUpdate, MotionModel, VelocityMoments

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Dogm:
    """One DOGM, in the ego frame of its sweep (grid of ``DogmConfig.grid``).

    :param P: <np.float32: 4, H, W> probabilities [free, stat, dyn, unk], summing to 1 per cell.
    :param V: <np.float32: 2, H, W> velocity (vx, vy) of the cell's dynamic mass in m/s, ego frame;
        0 where the cell holds no dynamic mass.
    :param V_cov: <np.float32: 3, H, W> velocity covariance (var_x, cov_xy, var_y), (m/s)^2.
    :param m_occ: <np.float32: H, W> occupied mass (the filter's, and the untracked top-surface
        mass it shows), ``m_free`` the free mass (before the split).
    :param reset: True if the filter restarted at this sweep (first sweep, time or pose jump).
    """

    timestamp_us: int
    global_from_ego: np.ndarray
    P: np.ndarray
    V: np.ndarray
    V_cov: np.ndarray
    m_occ: np.ndarray
    m_free: np.ndarray
    reset: bool = False


def _keep_freed_memory() -> None:
    """Let glibc keep freed blocks in the heap instead of returning them to the OS.

    Every cycle allocates tens of MB of fresh arrays. Above glibc's mmap threshold (128 kB) each
    is a new mapping whose pages fault in on first write, which costs several times the work
    itself. Raising the threshold and the trim threshold makes later cycles reuse warm memory. The
    price: the process keeps its peak heap (which the filter reaches every cycle anyway). No-op off
    glibc.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, (1 << 31) - 1)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):  # not glibc
        pass


class _StepTimer:
    """Adds the wall time of each named block to a dict."""

    def __init__(self, totals: dict[str, float]) -> None:
        self.totals = totals

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        yield
        self.totals[name] = self.totals.get(name, 0.0) + time.perf_counter() - start


def _checked_inputs(
    z_occ: np.ndarray,
    z_free: np.ndarray,
    top_surface: np.ndarray | None,
    top_occ: np.ndarray | None,
    shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """The top-surface cells and masses of :meth:`DogmFilter.update` as arrays (empty if None),
    once the measurement grids are ``shape`` and the top surface lies on them, finite.

    :return: (top_surface <int: k>, top_occ <np.float32: k>).
    """
    H, W = shape
    if z_occ.shape != (H, W) or z_free.shape != (H, W):
        raise ValueError(f"measurement grids must be {(H, W)}, got {z_occ.shape} and {z_free.shape}")
    top = np.zeros(0, np.int64) if top_surface is None else np.asarray(top_surface)
    top_occ = np.zeros(0, np.float32) if top_occ is None else np.asarray(top_occ, np.float32)
    if top.ndim != 1 or top.dtype.kind not in "iu" or top_occ.shape != top.shape:
        raise ValueError(
            f"top_surface must be <int: k> flat cells and top_occ <float: k> their masses, got "
            f"{top.dtype} {top.shape} and {top_occ.shape}"
        )
    if not np.isfinite(top_occ).all():
        raise ValueError("top_occ must be finite")
    if top.size and not (top.min() >= 0 and top.max() < H * W):
        raise ValueError(f"top_surface cells must lie in [0, {H * W}), got {top.min()}..{top.max()}")
    return top, top_occ


class DogmFilter:
    """Particle DOGM filter (Nuss et al., IJRR 2018) on a fixed ego-centric grid."""

    def __init__(self, cfg: DogmConfig | None = None, backend: str = "numba") -> None:
        self.cfg = cfg or DogmConfig()
        if backend not in ("numba", "numpy"):
            raise ValueError(f"backend must be 'numba' or 'numpy', got {backend!r}")
        self.backend = backend
        H, W = self.cfg.grid.shape
        if H * W >= 2**31 or self.cfg.n_particles + self.cfg.n_births >= 2**31:
            raise ValueError(
                f"the kernels index cells and particles in int32: got {H} x {W} cells and "
                f"{self.cfg.n_particles} + {self.cfg.n_births} particles (each must stay below 2^31)"
            )
        _keep_freed_memory()
        self._k = particles if backend == "numba" else reference
        self._grid = GridGeometry.of(self.cfg.grid)
        self._birth = BirthModel.of(self.cfg)
        self._moments = VelocityMoments.of(self.cfg)
        #: seconds spent in each step, summed over updates (for bench/dogm_filter.py)
        self.timings: dict[str, float] = {}
        self.reset()

    def reset(self) -> None:
        """Forget everything: no particles, no free mass (every cell unknown); draws restart."""
        self._step = 0
        n = self.cfg.n_particles
        self.px, self.py = np.zeros(n, np.float32), np.zeros(n, np.float32)
        self.vx, self.vy = np.zeros(n, np.float32), np.zeros(n, np.float32)
        self.w = np.zeros(n)
        self.age = np.zeros(n, np.uint8)
        self.m_free = np.zeros(self.cfg.grid.shape, np.float32)
        self.global_from_ego: np.ndarray | None = None
        self.timestamp_us: int | None = None
        self._now_from_past: list[np.ndarray] = []  # <3, 3> planar, newest first (states.four_states)

    def _motion(
        self, global_from_ego: np.ndarray, timestamp_us: int, where: str = ""
    ) -> tuple[float, np.ndarray, bool]:
        """(dt s, ego_new_from_ego_old <3, 3>, reset?) against the previous sweep.

        :param where: the sweep's scene and record, for the warning of a reset.
        """
        at = f"{where}, " if where else ""
        if self.global_from_ego is None:
            return 0.0, np.eye(3), True
        dt = (timestamp_us - self.timestamp_us) * 1e-6
        new_from_old = geometry.se2_from_transform(geometry.invert(global_from_ego) @ self.global_from_ego)
        jump = float(np.hypot(new_from_old[0, 2], new_from_old[1, 2]))
        if dt <= 0:
            log.warning("DOGM filter reset: %stime step %.3f s <= 0 at %d us", at, dt, timestamp_us)
            return 0.0, np.eye(3), True
        limit = self.cfg.max_speed_mps * dt + self.cfg.max_pose_jump_m
        if jump > limit:
            log.warning(
                "DOGM filter reset: %sthe ego pose jumps %.1f m in %.3f s at %d us (limit %.1f m): "
                "check that sweep's ego_pose record",
                at,
                jump,
                dt,
                timestamp_us,
                limit,
            )
            return 0.0, np.eye(3), True
        return dt, new_from_old, False

    def update(
        self,
        z_occ: np.ndarray,
        z_free: np.ndarray,
        global_from_ego: np.ndarray,
        timestamp_us: int,
        top_surface: np.ndarray | None = None,
        top_occ: np.ndarray | None = None,
        where: str = "",
    ) -> Dogm:
        """One filter cycle on a measurement grid.

        :param z_occ: <np.float32: H, W> occupied measurement mass, ``z_free`` the free mass;
            both in [eps, 1 - eps] with z_occ + z_free <= 1 (see :mod:`dogm_filter.measurement`).
        :param global_from_ego: <np.float64: 4, 4> ego pose at the sweep.
        :param timestamp_us: sweep time, microseconds.
        :param top_surface: <np.int64: k> flat cells (r * W + c) and ``top_occ`` <np.float32: k>
            their occupied mass from lone top-surface returns (``Measurement``), kept out of
            ``z_occ``: a ring crossing a car's roof lands at a range fixed by the sensor's
            height, so it slides along with the ego, and the particles would take that for
            motion. The DOGM shows that mass, sweep by sweep, where it exceeds the filter's own:
            split as the filter's own mass in or beside the cell is (states.add_untracked_mass);
            the particles never see it.
        :param where: the sweep's scene and record, named by the warning of a filter reset.
        """
        cfg, k = self.cfg, self._k
        H, W = cfg.grid.shape
        top, top_occ = _checked_inputs(z_occ, z_free, top_surface, top_occ, (H, W))
        dt, new_from_old, reset = self._motion(global_from_ego, int(timestamp_us), where)
        if reset:
            self.reset()
        grid, step = self._grid, self._step

        def keys(*streams):
            return np.array([rng.stream_key(cfg.seed, step, s) for s in streams], dtype=np.uint64)

        timer = _StepTimer(self.timings)
        state = (self.px, self.py, self.vx, self.vy, self.w, self.age)  # predict updates them in place
        with timer("predict"):
            noise = keys(rng.POS, rng.POS + 1, rng.VEL, rng.VEL + 1)
            cell = k.predict(*state, new_from_old, noise, MotionModel.of(cfg, dt), grid)
        with timer("sort"):
            starts, order = k.counting_sort(cell, H * W)
        with timer("warp_free"):
            free_prev = k.warp_grid(self.m_free, np.linalg.inv(new_from_old), grid).reshape(-1)
        with timer("update"):
            P, V, cov, rho_b, rho_p, fast, aged = k.update_cells(
                starts,
                order,
                self.w,
                self.vx,
                self.vy,
                self.age,
                free_prev,
                np.ascontiguousarray(z_occ, np.float32).reshape(-1),
                np.ascontiguousarray(z_free, np.float32).reshape(-1),
                MassUpdate.of(cfg, dt),
                self._moments,
            )
        offsets = [
            float(rng.uniform_np(rng.stream_key(cfg.seed, step, s), np.zeros(1, np.int64))[0])
            for s in (rng.BIRTH_OFFSET, rng.RESAMPLE_OFFSET)
        ]
        with timer("births"):
            # On a fresh start every occupied cell is newborn: seed the whole population from
            # births, so that the velocity space is sampled 10x more densely than by V_b alone.
            born = k.births(
                rho_b,
                cfg.n_particles if reset else cfg.n_births,
                keys(rng.BIRTH_X, rng.BIRTH_Y, rng.BIRTH_VEL, rng.BIRTH_VEL + 1),
                offsets[0],
                self._birth,
                grid,
            )
        with timer("states"):
            past_from_now = self._past_from_now(new_from_old, reset)
            m_occ = P[1].copy()  # before the dynamic mass is split off
            P, V, cov = states.four_states(P, V, cov, rho_p, fast, aged, cfg, past_from_now)
        with timer("resample"):
            self.px, self.py, self.vx, self.vy, self.w, self.age = k.resample(
                *state, order, *born, cfg.n_particles, offsets[1]
            )

        self.m_free = P[0].copy()  # the next warp_free reads it; Dogm.P goes to the caller
        if top.size:  # the top surfaces, out of the unknown mass
            m_occ[top] += states.add_untracked_mass(P.reshape(4, -1), V.reshape(2, -1), top, top_occ, cfg)
        self.global_from_ego = np.asarray(global_from_ego, dtype=np.float64)
        self.timestamp_us = int(timestamp_us)
        self._step += 1
        return Dogm(
            int(timestamp_us), self.global_from_ego, P, V, cov, m_occ.reshape(H, W), self.m_free, reset
        )

    def _past_from_now(self, new_from_old: np.ndarray, reset: bool) -> list[np.ndarray]:
        """<np.float64: 3, 3> planar transforms from this sweep's ego frame to those of the last
        ``velocity_min_age + 1`` sweeps (none after a reset), remembered for the next sweep: a
        cell that came into the grid since then holds no particle from inside it."""
        if not reset:
            now_from_past = [new_from_old] + [new_from_old @ m for m in self._now_from_past]
            self._now_from_past = now_from_past[: self.cfg.velocity_min_age + 1]
        return [np.linalg.inv(m) for m in self._now_from_past]

    def process(self, frame: Frame, sweep: LidarSweep | None = None) -> Dogm:
        """Load (unless given) the frame's sweep, build its measurement grid, and update."""
        from .measurement import measurement_grid

        sweep = frame.load_lidar() if sweep is None else sweep
        z = measurement_grid(sweep, self.cfg)
        where = f"scene {frame.scene!r}, sample_data {frame.token}"
        return self.update(
            z.occ, z.free, frame.global_from_ego, frame.timestamp_us, z.top_surface, z.top_occ, where=where
        )
