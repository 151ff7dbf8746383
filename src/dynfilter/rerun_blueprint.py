"""The rerun layout sent with every recording, and the entity paths it shows.

One place names every entity the logger writes, so the blueprint, the logger, the
docs (``docs/viewing.md``) and the tests agree. The 3D view is the map frame, z up.

    world                                   view coordinates (static)
    world/map                               the backend's map, every ``map_every`` frames: its new
                                            voxels (``map_mode = "delta"``, shown from the start up
                                            to the cursor) or all of it (``"full"``)
    world/trajectory                        the estimated trajectory: one segment per frame,
                                            shown from the start up to the time cursor
    world/ground_truth/trajectory           the true trajectory, the same way (when known)
    world/ground_truth/static_map           the sensor's true static map (static)
    world/gate                              frames where a registration gate fired (a marker at
                                            the LiDAR position, labelled with the gate's name)
    world/lidar                             the LiDAR pose (Transform3D)
    world/lidar/scan/kept                   the scan's kept points
    world/lidar/scan/removed                its removed points (red)
    world/lidar/tracks                      LiDAR tracks: boxes labelled "class #id v m/s",
    world/lidar/tracks/velocity               velocity arrows
    world/lidar/moving_clusters             moving clusters no camera saw (same form)
    world/lidar/<camera>                    the camera's extrinsics (static, logged once)
    world/lidar/<camera>/image              its pinhole (static) and colour image (JPEG)
    world/lidar/<camera>/image/detections   detection boxes that removal used (not the rejected)
    world/lidar/<camera>/image/rejected     RemovalResult.rejected (grey), with the reason
    world/lidar/<camera>/image/removed_points   removed LiDAR points projected into the image
    world/lidar/<camera>/depth              the depth image's pinhole (static, scaled to
                                            ``depth_stride``) and the depth image (16-bit PNG)
    timing/<stage>                          milliseconds per stage (read, detect, remove,
                                            register, map, observe)
    counts/removed_points                   points removed per frame
    counts/kept_points                      points kept per frame
    registration/<name>                     the backend's per-frame numbers (gate firings as 0/1)
"""

from __future__ import annotations

import rerun.blueprint as rrb

__all__ = [
    "WORLD",
    "MAP",
    "TRAJECTORY",
    "GT_TRAJECTORY",
    "GT_STATIC_MAP",
    "GATE",
    "LIDAR",
    "KEPT",
    "REMOVED",
    "TRACKS",
    "MOVING",
    "TIMING",
    "COUNTS",
    "REGISTRATION",
    "camera_path",
    "debug_blueprint",
    "ALWAYS_SHOWN",
]

WORLD = "world"
MAP = "world/map"
TRAJECTORY = "world/trajectory"
GT_TRAJECTORY = "world/ground_truth/trajectory"
GT_STATIC_MAP = "world/ground_truth/static_map"
GATE = "world/gate"
LIDAR = "world/lidar"
KEPT = "world/lidar/scan/kept"
REMOVED = "world/lidar/scan/removed"
TRACKS = "world/lidar/tracks"
MOVING = "world/lidar/moving_clusters"
TIMING = "timing"
COUNTS = "counts"
REGISTRATION = "registration"

#: Entities logged one segment (or marker) per frame and shown from the run's start to the cursor.
ALWAYS_SHOWN = (TRAJECTORY, GT_TRAJECTORY, GATE)


def camera_path(camera: str) -> str:
    return f"{LIDAR}/{camera}"


def _from_start_to_cursor() -> rrb.VisibleTimeRanges:
    return rrb.VisibleTimeRanges(
        rrb.VisibleTimeRange(
            "frame", start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
        )
    )


def debug_blueprint(
    cameras: list[str], depth_cameras: list[str], *, registration: bool = False, map_delta: bool = True
) -> rrb.Blueprint:
    """The layout for debugging removal: a large 3D view on the left; on the right each
    camera's image (boxes, rejected boxes, projected removed points) and depth, over the
    per-stage timings and the points removed per frame."""
    excluded = [f"- {camera_path(name)}/depth" for name in depth_cameras]
    world = rrb.Spatial3DView(
        name="3D: map, scan (kept / removed), tracks, trajectory",
        origin=WORLD,
        contents=[f"+ {WORLD}/**", *excluded],
        overrides={
            **{path: _from_start_to_cursor() for path in ALWAYS_SHOWN + ((MAP,) if map_delta else ())},
            # the true static map is there to compare with, not to look through: one click shows it
            GT_STATIC_MAP: rrb.EntityBehavior(visible=False),
        },
    )
    images = []
    for name in cameras:
        images.append(
            rrb.Spatial2DView(name=f"{name}: detections, rejected, removed points", origin=f"{camera_path(name)}/image")
        )
        if name in depth_cameras:
            images.append(rrb.Spatial2DView(name=f"{name}: depth", origin=f"{camera_path(name)}/depth"))
    plots = [
        rrb.TimeSeriesView(name="ms per stage", origin=TIMING),
        rrb.TimeSeriesView(name="points removed per frame", origin=COUNTS, contents=[f"+ {COUNTS}/removed_points"]),
    ]
    if registration:
        plots.append(rrb.TimeSeriesView(name="registration", origin=REGISTRATION))
    right = []
    if images:
        right.append(rrb.Grid(*images) if len(images) > 2 else rrb.Vertical(*images))
    right.append(rrb.Horizontal(*plots))
    layout = rrb.Horizontal(world, rrb.Vertical(*right, row_shares=[3, 2] if images else None), column_shares=[3, 2])
    return rrb.Blueprint(
        layout, rrb.SelectionPanel(state="collapsed"), rrb.TimePanel(timeline="frame"), auto_views=False
    )
