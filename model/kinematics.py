"""Kinematic feasibility of a predicted backward-flow field (beyond the paper; its §VI "future work").

The paper notes that its flow "lacks explicit kinematic constraints ... vectors may occasionally
represent physically unfeasible transitions". This module counts them. For a cell p at future
step tau with backward flow ``f_tau(p)`` (metres, (x, y), docs/design.md: the occupancy at p was at
``p + f_tau(p)`` one step earlier), the implied motion is:

* velocity ``v_tau(p) = -f_tau(p) / dt`` (the occupancy moved *from* the origin *to* p);
* speed ``|f_tau(p)| / dt``;
* acceleration ``|v_tau(p) - v_{tau-1}(q)| / dt`` with ``q = p + f_tau(p)`` the origin cell: the
  same piece of occupancy, followed back along the backward flow (nearest cell, because predicted
  flow is dense and bilinear mixing with a neighbouring background cell would invent braking);
* curvature ``|angle(v_{tau-1}(q), v_tau(p))| / |f_tau(p)|``: heading change per metre travelled.

Acceleration and curvature need the previous step's flow, so they are defined for tau >= 2 only
(tau = 1 would need the vehicle's flow at t, which no architecture predicts); they are undefined
where the origin falls outside the grid and, given a ``mask`` of the moving cells, where the origin
is not a moving cell at tau - 1: the same occupancy must be followed on both steps. Without that
rule a cell at a footprint's rim whose origin rounds onto the background (flow 0) reads as a stop
from full speed: on ``runs/demo/store.zarr`` (val) the ground-truth flow itself then showed 4.3 %
"infeasible" accelerations, 82 % of them such rim cells. With it the ground truth scores 0.9 % (val)
and 1.7 % (train) in acceleration, 0 % / 0.5 % in curvature: whole synthetic vehicles turning about
40 degrees in 0.5 s at 7 m/s (about 10 m/s^2 lateral), so evaluate the ground truth's own flow as
the reference row. Curvature is only judged where both speeds exceed
``curvature_min_speed`` because heading is noise at a crawl (a parking manoeuvre may turn on the spot).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.shards import STEP_S


@dataclass(frozen=True)
class KinematicLimits:
    """What a road vehicle can do; a cell beyond any limit is infeasible.

    Defaults: 40 m/s (144 km/h) is beyond any urban vehicle; 8 m/s^2 is about the friction
    circle of a car on dry asphalt (0.8 g), braking, accelerating and cornering combined;
    0.3 1/m is a 3.3 m turning radius, tighter than any car's (about 5 m) at the rear axle.
    """

    max_speed_mps: float = 40.0
    max_accel_mps2: float = 8.0
    max_curvature_per_m: float = 0.3
    curvature_min_speed_mps: float = 2.0  # curvature is judged only above this speed (both steps)
    dt_s: float = STEP_S  # one future step
    resolution_m: float = 0.25  # cell edge of the grid the flow lives on

    def to_dict(self) -> dict:
        return asdict(self)


def planar_norm(v: torch.Tensor, dim: int) -> torch.Tensor:
    """Euclidean norm over a size-2 axis (``Tensor.norm`` over a middle axis is 10x slower on CPU)."""
    a, b = v.unbind(dim)
    return torch.hypot(a, b)


def follow_back(
    field: torch.Tensor, flow: torch.Tensor, resolution_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``field`` read at each cell's origin ``p + flow(p)`` (nearest cell), and where that is inside.

    :param field: <torch.float: N, C, H, W> e.g. the previous step's flow.
    :param flow: <torch.float: N, 2, H, W> backward flow, metres (x, y).
    :return: (<torch.float: N, C, H, W> field at the origin (0 outside), <torch.bool: N, H, W> inside).
    """
    N, _, H, W = flow.shape
    r = torch.arange(H, device=flow.device, dtype=flow.dtype).view(1, H, 1)
    c = torch.arange(W, device=flow.device, dtype=flow.dtype).view(1, 1, W)
    # metres -> (columns u, rows v) through the grid spec's own map, never restated by hand
    (du_dx, du_dy), (dv_dx, dv_dy) = GridSpec(H, W, resolution_m).pixel_from_ego()[:2, :2].tolist()
    r_src = torch.round(r + dv_dx * flow[:, 0] + dv_dy * flow[:, 1])
    c_src = torch.round(c + du_dx * flow[:, 0] + du_dy * flow[:, 1])
    inside = (r_src >= 0) & (r_src <= H - 1) & (c_src >= 0) & (c_src <= W - 1)
    idx = (r_src.clamp(0, H - 1) * W + c_src.clamp(0, W - 1)).long().view(N, 1, H * W)
    picked = torch.gather(field.reshape(N, field.shape[1], H * W), 2, idx.expand(-1, field.shape[1], -1))
    return picked.view_as(field) * inside.unsqueeze(1), inside


def violations(
    flow: torch.Tensor, limits: KinematicLimits = KinematicLimits(), mask: torch.Tensor | None = None
) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per-cell infeasibility flags and where each test is defined.

    :param flow: <torch.float: B, T, 2, H, W> predicted backward flow, metres.
    :param mask: <torch.bool: B, T, H, W> the moving cells (optional): acceleration and curvature
        are then judged only where the origin at tau - 1 is in the mask too.
    :return: name -> (<torch.bool: B, T, H, W> violates, <torch.bool: B, T, H, W> defined), for
        ``speed``, ``accel``, ``curvature`` and ``any`` (any defined test violated; defined wherever
        speed is, i.e. everywhere).
    """
    if flow.dim() != 5 or flow.shape[2] != 2:
        raise ValueError(f"flow must be <B, T, 2, H, W>, got {tuple(flow.shape)}")
    B, T, _, H, W = flow.shape
    dt = limits.dt_s
    step = planar_norm(flow, 2)  # metres travelled in one step
    speed = step / dt
    everywhere = torch.ones_like(speed, dtype=torch.bool)
    speed_bad = speed > limits.max_speed_mps

    accel_bad = torch.zeros_like(speed_bad)
    accel_def = torch.zeros_like(speed_bad)
    curv_bad = torch.zeros_like(speed_bad)
    curv_def = torch.zeros_like(speed_bad)
    if T >= 2:
        now = flow[:, 1:].reshape(B * (T - 1), 2, H, W)
        prev, inside = follow_back(flow[:, :-1].reshape(B * (T - 1), 2, H, W), now, limits.resolution_m)
        if mask is not None:
            if mask.shape != (B, T, H, W):
                raise ValueError(f"mask must be {(B, T, H, W)}, got {tuple(mask.shape)}")
            origin_moving, _ = follow_back(
                mask[:, :-1].reshape(B * (T - 1), 1, H, W).to(flow.dtype), now, limits.resolution_m
            )
            inside = inside & (origin_moving[:, 0] > 0.5)
        v_now, v_prev = -now / dt, -prev / dt
        accel = planar_norm(v_now - v_prev, 1) / dt
        accel_def[:, 1:] = inside.view(B, T - 1, H, W)
        accel_bad[:, 1:] = (accel > limits.max_accel_mps2).view(B, T - 1, H, W) & accel_def[:, 1:]
        cross = v_prev[:, 0] * v_now[:, 1] - v_prev[:, 1] * v_now[:, 0]
        dot = (v_prev * v_now).sum(dim=1)
        turn = torch.atan2(cross, dot).abs()  # heading change over the step, radians
        s_now = planar_norm(now, 1)
        fast = (s_now / dt > limits.curvature_min_speed_mps) & (
            planar_norm(prev, 1) / dt > limits.curvature_min_speed_mps
        )
        curvature = turn / s_now.clamp_min(1e-9)
        curv_def[:, 1:] = (inside & fast).view(B, T - 1, H, W)
        curv_bad[:, 1:] = (curvature > limits.max_curvature_per_m).view(B, T - 1, H, W) & curv_def[:, 1:]
    any_bad = speed_bad | accel_bad | curv_bad
    return {
        "speed": (speed_bad, everywhere),
        "accel": (accel_bad, accel_def),
        "curvature": (curv_bad, curv_def),
        "any": (any_bad, everywhere),
    }
