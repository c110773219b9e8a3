"""What one ring or one azimuth sample leaves out, on ray-cast HDL-32E sweeps.

The street world showed three ways for free space to reach into an agent, each now a case here:
a cyclist seen by one ring past the last road ring passing as a rise of the road; a car face
sampled on either side of a beam leaving the beam between free up to the farther sample; and
(kept apart from those) road seen through a gap, which is narrow too but must stay road.
"""

from __future__ import annotations

import numpy as np
from helpers import SENSOR, cast_hdl32, footprint_mask, lidar_sweep, ray_entry

from dogmflow.dogm_filter.config import DogmConfig
from dogmflow.dogm_filter.ground import classify_returns
from dogmflow.dogm_filter.measurement import measurement_grid, polar_scan

CFG = DogmConfig(rows=1100, cols=1100)


def flat(x, y):
    return 0.0 * x


def test_a_cyclist_seen_by_one_ring_past_the_last_road_ring_is_no_rise_of_the_road():
    """A cyclist, 0.6 m wide end-on, 50 m ahead on flat road: the last ring on the road lands at
    39.5 m, and the next one up meets the cyclist 0.7 m above the road, 10 m farther. That passes
    the growth's line test (a 7 % rise across a 10 m gap), and the ring beside it goes on to the
    road 80 m away: no nearer thing cut it short, so it crossed something 0.6 m wide, which no
    road is. Its returns are obstacles and its cells are never free (they were, up to 51 m)."""
    cyclist = (50.5, 52.3, -0.3, 0.3, 1.75, 0.55)  # wheels too thin to count: the body from 0.55 m
    pts, label = cast_hdl32(flat, [cyclist], max_range=90.0)
    body = label == 0
    assert body.sum() >= 3 and np.ptp(pts[2, body]) < 0.1  # one ring only: the case is there
    obstacle, ground, _ = classify_returns(lidar_sweep(pts), CFG)
    assert obstacle[body].all() and not ground[body].any()
    road = (label == -1) & (np.hypot(pts[0] - SENSOR[0], pts[1] - SENSOR[1]) < 45.0)
    assert ground[road].mean() > 0.99
    m_occ, m_free, *_ = measurement_grid(lidar_sweep(pts), CFG)
    cells = footprint_mask(CFG.grid, (51.4, 0.0), (0.4, 1.6), 0.0)
    assert m_free[cells].max() < 0.5, int((m_free[cells] > 0.5).sum())
    assert m_occ[footprint_mask(CFG.grid, (51.4, 0.0), (0.6, 1.8), 0.0, grow_m=0.2)].max() > 0.5


def test_a_rising_road_seen_through_a_gap_between_walls_stays_road():
    """The same narrow band, made by the road rising 7 % from 38 m on, seen only through a
    0.8 m gap between two walls 20-25 m ahead: one ring lands at 38 m, the next 0.65 m higher at
    47.5 m. The ring beside that band met a wall, nearer, so the road may go on behind the
    walls: it is road, not a row of obstacles on a blocked view."""

    def rising(x, y):
        return np.where(x > 38.0, 0.07 * (x - 38.0), 0.0)

    walls = [(20.0, 25.0, 0.4, 30.0, 2.6), (20.0, 25.0, -30.0, -0.4, 2.6)]
    pts, label = cast_hdl32(rising, walls, max_range=69.0)
    far = (label == -1) & (pts[0] > 40.0) & (np.abs(pts[1]) < 3.0)
    assert far.sum() >= 5 and pts[2, far].min() > 0.6  # the rise, seen through the gap
    obstacle, ground, _ = classify_returns(lidar_sweep(pts), CFG)
    assert ground[far].all() and not obstacle[far].any()


def test_a_slanted_car_face_with_a_missed_return_stays_unfree():
    """A car whose face is seen at 15 deg incidence (its range grows 2 m per degree of azimuth),
    31-33 m away, with one of the sensor's firings across it missed (a dropout, or a ring that
    slipped over the bonnet). A beam between the two samples beside the gap was free up to the
    farther sample's range, 0.3-0.5 m past the face: now every beam's free mass ends before the
    face's range across the beam, interpolated between the samples."""
    car = (9.0, 13.5, 30.0, 34.0, 1.5)  # its face x = 9 faces the sensor at 75-76 deg azimuth
    pts, label = cast_hdl32(flat, [car], noise=0.0)
    az = np.degrees(np.arctan2(pts[1] - SENSOR[1], pts[0] - SENSOR[0]))
    face = np.unique(np.round(az[label == 0], 3))
    face = face[(face > 75.0) & (face < 75.9)]
    assert len(face) >= 3  # the face is sampled several times: the case is there
    keep = ~((label == 0) & (np.round(az, 3) == face[1]))  # the second firing across it missed
    scan, *_ = polar_scan(lidar_sweep(pts[:, keep]), CFG)
    o, step = SENSOR[:2], CFG.beam_angle_deg
    checked = 0
    for j in range(int(face[0] / step), int(face[-1] / step) + 1):
        edges = np.deg2rad([j * step, (j + 1) * step])
        entry = min(
            ray_entry(o, np.array([np.cos(e), np.sin(e)]), (11.25, 32.0), (4.0, 4.5), 0.0) for e in edges
        )
        free = scan[j + 1, 1:, 1]
        k = int(np.ceil(entry / CFG.range_bin_m))  # the first bin wholly past the face
        assert free[k:].max() < 0.5, (j, entry, CFG.range_bin_m * np.nonzero(free > 0.5)[0].max())
        checked += 1
    assert checked >= 3
