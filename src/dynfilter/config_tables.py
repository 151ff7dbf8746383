"""The core's own config tables: ``[output]``, ``[rerun]``, ``[pipeline]``, ``[relay]`` and the
removal sub-tables, each option declared once; the plugin tables and the profiles.

What a table means is in docs/configuration.md; ``docs/options.md`` is generated from these.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .providers import Option
from .relay import RELAY_OPTIONS

#: Plugin tables: table name -> (provider kind, default provider name or None if required).
PLUGIN_TABLES: dict[str, tuple[str, str | None]] = {
    "sensor": ("sensor", None),
    "detector": ("detector", "none"),
    "removal": ("removal", "none"),
    "backend": ("backend", "simple-icp"),
}

OUTPUT_OPTIONS = (
    Option("dir", Path, None, "output folder (default: runs/<timestamp>/ in the working directory)"),
    Option(
        "flush_every", int, 10, "rewrite map, trajectory and removed indices every N frames (0: only at the end)", min=0
    ),
    Option("map_format", str, "ply", "file format of the map", choices=("ply", "pcd")),
    Option("evaluate", bool, True, "write metrics.json when the sensor has ground truth"),
    Option(
        "overview",
        bool,
        True,
        "draw overview.png (the map from above with the trajectories and the removed points) in the output folder",
    ),
)
RERUN_OPTIONS = (
    Option("enabled", bool, True, "log the run to recording.rrd in the output folder"),
    Option("spawn", bool, False, "also open the rerun viewer and stream to it live"),
    Option("viewer_bind", str, "127.0.0.1", "address the spawned viewer listens on (0.0.0.0: every interface)"),
    Option("viewer_port", int, 9876, "gRPC port of the spawned viewer", min=1, max=65535),
    Option("map_every", int, 10, "log the growing map every N frames (it is the costliest entity)", min=1),
    Option(
        "map_mode",
        str,
        "delta",
        "log the map's new voxels only (delta: the recording holds the mapped area "
        "once) or the whole map each time (full: shows points the backend dropped as gone)",
        choices=("delta", "full"),
    ),
    Option(
        "map_voxel_size",
        float,
        0.1,
        "thin the logged map (and true static map) to one point per voxel of this size, m (0: every point)",
        min=0.0,
    ),
    Option(
        "scan_voxel_size",
        float,
        0.05,
        "thin the logged kept points to one per voxel of this size, m "
        "(0: every point; removed points are always all logged)",
        min=0.0,
    ),
    Option("images", bool, True, "log camera and depth images"),
    Option("image_format", str, "jpeg", "how colour images are logged", choices=("jpeg", "raw")),
    Option("jpeg_quality", int, 75, "JPEG quality of the logged colour images", min=1, max=100),
    Option(
        "depth",
        str,
        "png",
        "how depth images are logged: 16-bit PNG, raw float32, or not at all",
        choices=("png", "raw", "off"),
    ),
    Option("depth_stride", int, 2, "log every N-th depth pixel in each direction (1: full resolution)", min=1, max=16),
    Option("depth_step_mm", int, 10, "depth resolution of the PNG depth images, mm", min=1, max=1000),
)
#: ``[pipeline] profile``: the defaults where one value cannot suit an indoor robot and a street
#: car (table -> key -> value; only given to a provider that declares the key, never over a key
#: the config sets; a removal sub-table's keys likewise). Street: YOLO on 2x1 tiles, which found
#: 0.88 of KITTI tracking 0016's pedestrians against 0.50 untiled (bench_results/detector.json);
#: indoors, people are near and large in a 640 x 480 camera, and tiling would cost 2.2x the
#: detector's time. With ``lidar-guided`` (the street detector where there is a LiDAR: Argoverse
#: recall 0.55 against 0.49 for 2x1 tiles, within the 3x detector-time budget, docs/detectors.md)
#: the tiles are for camera-only frames, where no crop can be proposed: 0016 21 of 24 as with yolo
#: on 2x1. Street: the verification's thickness test (a parked car's corner in the box of a person
#: behind it; docs/detectors.md); indoors it rejected people standing by a wall or cabinet in the
#: simulated corridor (experiment-1 in-view recall 0.99 -> 0.84).
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "indoor-robot": {"detector": {"tiles": "none"}},
    "street": {
        "detector": {"tiles": "2x1", "tiles_without_scan": "2x1"},
        "removal": {"verify": {"thickness_tolerance": 0.3}},
    },
}

PIPELINE_OPTIONS = (
    Option(
        "overlap",
        bool,
        True,
        "read and detect frame k+1 while the backend registers frame k when the machine "
        "has 2 or more cores (same results, less wall time; the detector then gets the cores the backend "
        "leaves, unless its intra_op_threads is set); false: one stage after another",
    ),
    # 0.5: a recording that loses more frames than it keeps is not a usable run, while a few
    # corrupt scans (a dropped USB frame, a truncated last file) are normal and only reported.
    Option(
        "max_skipped_share",
        float,
        0.5,
        "a run that skipped more than this share of its frames ends with exit code 3 (its outputs are written)",
        min=0.0,
        max=1.0,
    ),
    Option(
        "on_corrupt_frame",
        str,
        "skip",
        "a recorded frame that exists but cannot be read (a truncated scan, an undecodable image): "
        "skip it (logged, counted in summary.json) or stop the run with its error",
        choices=("skip", "error"),
    ),
    Option(
        "profile",
        str,
        "indoor-robot",
        "a group of defaults for the platform: indoor-robot or street "
        "(street: yolo runs on 2x1 tiles; lidar-guided runs its LiDAR-proposed crops, and 2x1 tiles on frames "
        "without a scan; the verification tests thickness); keys the config sets win",
        choices=tuple(PROFILES),
    ),
)

#: String options that name a file or a known name: a relative file path in them resolves from
#: the config's folder like every Path option (the detector's model: "yolox-nano" or "models/x.onnx").
_FILE_OR_NAME_OPTIONS = {("detector", "model")}

#: What naming a detector without a ``[removal]`` table gives: the first registered of these
#: strategies, with these sub-stages. Tracking and moving clusters on: on held-out tuning
#: world 0 (odometry backend, ground-truth detections) they took the map error from 0.207 to
#: 0.158 m and the in-view recall from 0.944 to 0.966 (docs/benchmarks-heldout.md).
RECOMMENDED_REMOVALS = ("rgbd-cluster-nn", "frustum")
RECOMMENDED_REMOVAL_STAGES: dict[str, dict[str, Any]] = {"tracking": {"enabled": True}, "moving": {"enabled": True}}


def removal_stage_tables() -> dict[str, tuple[Option, ...]]:
    """The removal stage's own sub-tables ([removal.verify], [removal.tracking], [removal.moving]),
    as the removal package declares them."""
    from .removal import substage_options

    return substage_options()


CORE_TABLES: dict[str, tuple[Option, ...]] = {
    "output": OUTPUT_OPTIONS,
    "rerun": RERUN_OPTIONS,
    "pipeline": PIPELINE_OPTIONS,
    "relay": RELAY_OPTIONS,  # the live relay's (dynfilter.relay)
}


MOVED_SENSOR_KEY = "on_corrupt_frame"
MOVED_SENSOR_MESSAGE = (
    "on_corrupt_frame moved to the [pipeline] table (one policy for every sensor): "
    'write [pipeline] on_corrupt_frame = "skip" or "error"'
)
