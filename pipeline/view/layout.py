"""The recording's layout: entity paths, timelines, class colours and the default viewer layout.

One owner for the names a reader of a ``.rrd`` (a person in the viewer, a test, a script over
``rerun.dataframe``) relies on; the README's table lists the same paths.

The 3-D space is rooted at ``world`` (the dataset's global frame, z up). ``world/ego`` carries the
ego pose, so everything logged under it is drawn in the ego frame and placed in the global frame
by the viewer: a 3-D view whose origin is ``world/ego`` shows the ego frame, one at ``world`` the
global frame. Cameras hang from ``world`` with their own poses (a camera fires tens of ms away
from the LiDAR), so points and boxes project into their images exactly.
"""

from __future__ import annotations

from dogmflow.datasets.categories import AgentClass

#: Timelines. Every logged row carries SENSOR_TIME (the sweep's timestamp) and FRAME (the sweep's
#: index in the filtered sequence); a forecast also carries FORECAST_TIME, the moment it predicts.
SENSOR_TIME = "sensor_time"
FRAME = "frame"
FORECAST_TIME = "predicted_time"

WORLD = "world"
EGO = "world/ego"
LIDAR = "world/ego/lidar"  # Points3D, ego frame, class ids = RETURN_CLASSES
DOGM_GROUND = "world/ego/dogm"  # Mesh3D: the DOGM's RGB laid on the ground plane
DOGM_VELOCITY = "world/ego/dogm/velocity"  # Arrows3D: 1 s of the cell velocity on dynamic cells
BOXES = "world/boxes"  # Boxes3D, global frame, labels "category #track"
CAMERAS = "world/cameras"  # world/cameras/<CHANNEL>: Transform3D + Pinhole + EncodedImage

BEV = "bev"  # 2-D images in grid pixels: u = column, v = row (row 0 ahead of the ego)
BEV_DOGM = "bev/dogm"  # EncodedImage (PNG), R = unknown, G = dynamic, B = static
BEV_VELOCITY = "bev/dogm/velocity"  # Arrows2D: 0.5 s of the cell velocity
BEV_AGENTS = "bev/truth/agents"  # SegmentationImage of AGENT_CLASSES, DOGM grid (keyframes)
BEV_FLOW = "bev/truth/agents/flow"  # Arrows2D: backward flow to the previous keyframe, metres
LSS_S = "bev_lss/S"  # Image: the LSS vehicle probability S on the LSS grid (keyframes)
FORECAST = "forecast"  # forecast/tau_<k>/{predicted, truth}[/flow]: one horizon, sample grid


def forecast_path(tau: int, what: str) -> str:
    """``forecast/tau_<tau>/<what>``: ``predicted`` or ``truth`` (an Image of the vehicle grid),
    or ``predicted/flow`` or ``truth/flow`` (Arrows2D of the backward flow), horizon ``tau`` >= 1."""
    return f"{FORECAST}/tau_{tau}/{what}"


#: LiDAR return classes: (class id, label, RGB). The filter's own split of a sweep.
RETURN_CLASSES = (
    (0, "other (ego body, between the bands, canopy)", (150, 150, 150)),
    (1, "ground", (120, 90, 60)),
    (2, "obstacle", (255, 140, 0)),
    (3, "beyond range", (60, 90, 200)),
)
RETURN_OTHER, RETURN_GROUND, RETURN_OBSTACLE, RETURN_BEYOND = (c[0] for c in RETURN_CLASSES)

#: Agent classes of boxes and of the ground-truth rasters: (class id, label, RGB). 0 is empty.
AGENT_CLASSES = (
    (0, "none", (0, 0, 0)),
    (1, "vehicle", (0, 160, 255)),
    (2, "vehicle, dynamic", (0, 255, 255)),
    (3, "pedestrian", (200, 0, 200)),
    (4, "pedestrian, dynamic", (255, 80, 255)),
    (5, "cyclist", (200, 200, 0)),
    (6, "cyclist, dynamic", (255, 255, 80)),
    (7, "other", (140, 140, 140)),
)
#: The static class id of each agent class (its dynamic twin is one more).
AGENT_CLASS_ID = {AgentClass.VEHICLE: 1, AgentClass.PEDESTRIAN: 3, AgentClass.CYCLIST: 5, AgentClass.OTHER: 7}


def blueprint(cameras: tuple[str, ...], with_lss: bool, horizons: int):
    """The viewer's opening layout: the 3-D scene, the cameras with points projected, the grids."""
    import rerun.blueprint as rrb

    projected = ["$origin/**", f"/{LIDAR}", f"/{BOXES}"]
    camera_views = [rrb.Spatial2DView(origin=f"{CAMERAS}/{c}", contents=projected, name=c) for c in cameras]
    grids = [rrb.Spatial2DView(origin=BEV, name="DOGM and truth (DOGM grid)")]
    if with_lss:
        grids.append(rrb.Spatial2DView(origin="bev_lss", name="LSS S"))
    if horizons:
        grids.append(
            rrb.Grid(
                *(
                    rrb.Spatial2DView(origin=forecast_path(k, what), name=f"tau {k} {what}")
                    for what in ("predicted", "truth")
                    for k in range(1, horizons + 1)
                ),
                grid_columns=horizons,
                name="forecast vs truth",
            )
        )
    top = rrb.Horizontal(
        rrb.Spatial3DView(origin=WORLD, name="global frame"),
        rrb.Spatial3DView(origin=EGO, contents=["/world/**"], name="ego frame"),
    )
    rows = [top, rrb.Horizontal(*grids, column_shares=[1.0] * (len(grids) - 1) + [2.0 if horizons else 1.0])]
    if camera_views:
        rows.insert(1, rrb.Grid(*camera_views))
    return rrb.Blueprint(rrb.Vertical(*rows), collapse_panels=True)
