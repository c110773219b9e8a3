"""The references (model/references.py): known answers on hand-made inputs."""

from __future__ import annotations

import pytest
import torch

from dogmflow.datasets.grid import GridSpec
from dogmflow.model.references import (
    ConstantVelocity,
    constant_velocity_forecast,
    persistence_forecast,
    splat,
)

GRID = GridSpec(rows=80, cols=40, resolution=0.25)  # 20 m ahead to back, 10 m across


def present(vx: float = 0.0, vy: float = 0.0) -> torch.Tensor:
    """<1, 3, 6, 80, 40> inputs: a moving car (S = 1, O_dyn = 0.9) of 4 x 2 cells at rows 60-63,
    cols 10-11 with velocity (vx, vy) m/s, a static wall (O_stat = 0.8) on row 5, 14 m ahead, unknown
    0.1 elsewhere."""
    x = torch.zeros(1, 3, 6, 80, 40)
    x[:, :, 0] = 0.1
    x[:, :, 1, 5, :] = 0.8
    x[:, :, 2, 60:64, 10:12] = 0.9
    x[:, :, 3, 60:64, 10:12] = vx
    x[:, :, 4, 60:64, 10:12] = vy
    x[:, :, 5, 60:64, 10:12] = 1.0
    return x


def test_a_block_at_two_cells_a_step_lands_where_constant_velocity_puts_it():
    """1 m/s along +x is 0.5 m = 2 cells of 0.25 m per 0.5 s step, up the grid (row 0 is ahead)."""
    out = constant_velocity_forecast({"inputs": present(vx=1.0)}, 3, GRID)
    for k in range(3):
        veh, dyn = out["veh"][0, k], out["ogm"][0, k, 2]
        want = torch.zeros(80, 40)
        want[60 - 2 * (k + 1) : 64 - 2 * (k + 1), 10:12] = 1.0
        torch.testing.assert_close(veh, want)
        torch.testing.assert_close(dyn, 0.9 * want)
        flow = out["flow"][0, k]
        torch.testing.assert_close(flow[0][want > 0], torch.full((8,), -0.5))  # it came from 0.5 m behind
        assert flow[1].abs().max() < 1e-6
        # one velocity in the scene: the spread flow is that motion or nothing, never a blend
        values = set(torch.unique(flow[0].round(decimals=5)).tolist())
        assert values <= {-0.5, 0.0}
        torch.testing.assert_close(out["ogm"][0, k, 1], present()[0, -1, 1])  # the wall stays
        torch.testing.assert_close(out["ogm"][0, k, 0], present()[0, -1, 0])  # unknown stays


def test_a_sideways_half_cell_splits_the_mass_and_keeps_it():
    """-y (to the right, increasing columns) at 0.25 m/s: 0.125 m = half a cell per step."""
    out = constant_velocity_forecast({"inputs": present(vy=-0.25)}, 1, GRID)
    veh = out["veh"][0, 0]
    assert veh.sum().item() == pytest.approx(8.0)  # mass kept
    torch.testing.assert_close(veh[60:64, 10], torch.full((4,), 0.5))
    torch.testing.assert_close(veh[60:64, 11], torch.full((4,), 1.0))  # half in, half out
    torch.testing.assert_close(veh[60:64, 12], torch.full((4,), 0.5))
    torch.testing.assert_close(out["flow"][0, 0, 1][60:64, 10:13], torch.full((4, 3), 0.125))


def test_the_whole_car_moves_with_its_seen_faces():
    """The LiDAR marks only the car's rear face dynamic: S moves as a whole with that face's
    velocity, and its unseen cells get the flow of the seen ones."""
    x = present(vx=1.0)
    x[:, :, 2, 60:63, 10:12] = 0.0  # only the rear row (row 63) is dynamic, with velocity
    x[:, :, 3, 60:63, 10:12] = 0.0
    x[:, :, 0, 60:63, 10:12] = 1.0  # the rest is hidden behind it (unknown): S is still the whole car
    out = constant_velocity_forecast({"inputs": x}, 1, GRID)
    want = torch.zeros(80, 40)
    want[58:62, 10:12] = 1.0
    torch.testing.assert_close(out["veh"][0, 0], want)
    torch.testing.assert_close(out["flow"][0, 0, 0][want > 0], torch.full((8,), -0.5))
    plain = constant_velocity_forecast(
        {"inputs": x}, 1, GRID, ConstantVelocity(motion_spread_m=0, flow_spread_m=0)
    )
    assert plain["veh"][0, 0][60:62, 10:12].min() == 1.0  # per cell, the static-reading cells stay


def test_static_vehicles_stay_and_mass_leaving_the_grid_is_dropped():
    x = present(vx=1.0)
    x[:, :, 2] = 0.0  # not dynamic: O_dyn 0, static instead
    x[:, :, 1, 60:64, 10:12] = 0.9
    out = constant_velocity_forecast({"inputs": x}, 2, GRID)
    torch.testing.assert_close(out["veh"][0, 1], x[0, -1, 5])  # a parked car does not move
    assert out["flow"].abs().max() == 0
    fast = constant_velocity_forecast({"inputs": present(vx=40.0)}, 1, GRID)  # 80 cells up: gone
    assert fast["veh"].sum() == 0


def test_splat_of_integer_shifts_is_a_roll():
    values = torch.rand(2, 3, 8, 8)
    rows = torch.arange(8.0)[:, None].expand(8, 8).expand(2, 8, 8)
    cols = torch.arange(8.0)[None, :].expand(8, 8).expand(2, 8, 8)
    moved = splat(values, rows + 1, cols)
    torch.testing.assert_close(moved[:, :, 1:], values[:, :, :-1])
    assert moved[:, :, 0].abs().max() == 0


def test_thresholded_persistence_binarises_s_and_repeats_the_present():
    x = present()
    x[:, -1, 5, 0, 0] = 0.4
    x[:, -1, 5, 0, 1] = 0.6
    soft = persistence_forecast({"inputs": x}, 2)
    hard = persistence_forecast({"inputs": x}, 2, threshold=0.5)
    assert soft["veh"][0, 1, 0, 0] == pytest.approx(0.4) and hard["veh"][0, 1, 0, 0] == 0
    assert hard["veh"][0, 1, 0, 1] == 1 and hard["veh"][0, 0, 60, 10] == 1
    torch.testing.assert_close(hard["ogm"], soft["ogm"])
    assert hard["flow"].abs().max() == 0
