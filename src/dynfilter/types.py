"""The data that flows through a pipeline: frames in, detections, removal, poses out.

Conventions (frames, transforms, dtypes) are in :mod:`dynfilter.geometry`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

__all__ = [
    "CameraIntrinsics",
    "CameraView",
    "GroundTruth",
    "Frame",
    "ScanSource",
    "Detection",
    "RemovalResult",
    "Rejection",
    "TrackRecord",
    "CameraTrackRecord",
    "FrameResult",
    "RegistrationReport",
    "RunContext",
    "STATIC_ID",
]

#: Instance id of static (non-dynamic) points and pixels in ground truth.
STATIC_ID = 0


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an (undistorted, or rectified) image."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_matrix(cls, matrix, width: int, height: int) -> CameraIntrinsics:
        matrix = np.asarray(matrix, dtype=np.float64)
        return cls(
            int(width), int(height), float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2])
        )

    @classmethod
    def from_fov(cls, width: int, height: int, horizontal_fov_deg: float) -> CameraIntrinsics:
        """Square pixels, principal point at the image centre."""
        focal = (width / 2.0) / np.tan(np.radians(horizontal_fov_deg) / 2.0)
        return cls(int(width), int(height), float(focal), float(focal), (width - 1) / 2.0, (height - 1) / 2.0)


@dataclass
class CameraView:
    """One camera's data in a frame.

    ``image`` is H x W x 3 uint8 RGB; ``depth`` (optional) H x W float32 metres
    along the optical axis, registered to ``image`` (0 where there is no return).
    ``T_camera_lidar`` maps LiDAR points into this camera's optical frame.
    ``timestamp`` is when the image was taken (seconds, same clock as the frame).
    ``gt_instance_ids`` (optional, ground truth) is H x W int32, ``STATIC_ID``
    for background, otherwise the dynamic object's id in ``GroundTruth.instance_classes``.
    """

    name: str
    image: np.ndarray
    intrinsics: CameraIntrinsics
    T_camera_lidar: np.ndarray
    timestamp: float
    depth: np.ndarray | None = None
    gt_instance_ids: np.ndarray | None = None


@dataclass
class GroundTruth:
    """What a sensor knows to be true, for evaluation and the ``ground-truth`` detector.

    ``pose`` is ``T_map_lidar``; ``point_instance_ids`` is one int32 per LiDAR point
    (``STATIC_ID`` for static points); ``instance_classes`` names each instance's
    class (``{3: "person"}``); ``detections`` are labelled 2D boxes where a dataset
    has them (otherwise the ``ground-truth`` detector derives boxes from
    ``CameraView.gt_instance_ids``).
    """

    pose: np.ndarray | None = None
    point_instance_ids: np.ndarray | None = None
    instance_classes: dict[int, str] = field(default_factory=dict)
    detections: list[Detection] | None = None


@dataclass(frozen=True)
class ScanSource:
    """Where a frame's scan came from, for writers that copy a recording through with people removed.

    Set by sensors that can say it (``None`` otherwise); the core never needs it to process a frame.

    Bag recordings: ``path`` is the bag, ``topic`` the scan's topic and ``message_time_ns`` the record
    time (ns) of the scan's message, so a bag writer can find and rewrite exactly that message.

    Packet sensors (VLP-16): ``packets`` are the raw UDP payloads of the scan in arrival order,
    ``packet_times`` (P float64, seconds, the frame's clock) when each arrived, and
    ``point_offsets`` (N int64, one per point of ``Frame.points``) the byte offset of that
    point's 2-byte distance field within ``b"".join(packets)``, so a relay can zero a removed
    return in place (a zero distance is "no return" to every Velodyne driver).
    """

    path: Path | None = None
    topic: str | None = None
    message_time_ns: int | None = None
    packets: tuple[bytes, ...] | None = None
    packet_times: np.ndarray | None = None
    point_offsets: np.ndarray | None = None


@dataclass
class Frame:
    """One LiDAR scan with what was captured around it.

    ``points`` N x 3 float32 in the LiDAR frame; ``intensity`` (N float32),
    ``ring`` (N uint16, laser index) and ``point_times`` (N float64 seconds
    relative to ``timestamp``, for deskewing) are optional. ``odometry`` is the
    wheel-odometry pose of the LiDAR, ``T_odom_lidar``, where the robot has one.
    ``warnings`` carries what a sensor noticed but could survive (e.g. packet
    loss); the pipeline reports them.
    """

    index: int
    timestamp: float
    points: np.ndarray
    cameras: list[CameraView] = field(default_factory=list)
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    point_times: np.ndarray | None = None
    odometry: np.ndarray | None = None
    ground_truth: GroundTruth | None = None
    warnings: list[str] = field(default_factory=list)
    source: ScanSource | None = None

    def camera(self, name: str) -> CameraView:
        for view in self.cameras:
            if view.name == name:
                return view
        raise KeyError(f"frame {self.index} has no camera {name!r} (it has {[view.name for view in self.cameras]})")


@dataclass(frozen=True)
class Detection:
    """An object found in one camera's image.

    ``box`` is ``(x1, y1, x2, y2)`` in that image's pixels; ``mask`` (optional)
    an H x W bool instance mask; ``instance_id`` links a ground-truth detection
    to the instance it came from (None for a real detector).
    """

    camera: str
    class_name: str
    score: float
    box: tuple[float, float, float, float]
    mask: np.ndarray | None = None
    instance_id: int | None = None


@dataclass(frozen=True)
class Rejection:
    """A detection whose points were *not* removed, and why (e.g. its LiDAR cluster is not person-shaped).

    ``index`` is the detection's index in the frame's detections list; ``points``
    how many points the strategy had matched to it.
    """

    index: int
    detection: Detection
    reason: str
    points: int = 0


@dataclass(frozen=True)
class TrackRecord:
    """One LiDAR track of a frame, as the removal stage reports it to observers.

    Filled by the LiDAR tracker (``[removal.tracking]``, :attr:`RemovalResult.tracks`) and the
    moving-cluster filter (``[removal.moving]``, :attr:`RemovalResult.moving_clusters`).
    ``centroid`` (3, float64, m) and ``velocity`` (3, float64, m/s, horizontal) are in the
    frame's LiDAR frame; ``extent`` (3, float64, m) is the smoothed box size of its cluster
    along the LiDAR axes; ``points`` (int64) are its removed points, indices into the frame's
    full input scan (empty when it holds none this frame); ``age`` counts the scans since it
    started, ``missed`` the scans since its last measurement. ``free_fraction`` (moving
    clusters only, else None) is the share of its points in the previous scan's free space.
    """

    id: int
    class_name: str
    centroid: np.ndarray
    extent: np.ndarray
    velocity: np.ndarray
    points: np.ndarray
    age: int
    missed: int
    seeded_by_camera: bool
    free_fraction: float | None = None


@dataclass(frozen=True)
class CameraTrackRecord:
    """One track of the camera strategy's motion compensation (``compensate_motion``).

    ``position`` (2, float64, m) is the object's last x/y and ``velocity`` (2, float64, m/s)
    its smoothed horizontal velocity, both in the odometry frame (``frame.odometry``'s; the
    LiDAR frame of that frame when the frame has no odometry).
    """

    id: int
    class_name: str
    position: np.ndarray
    velocity: np.ndarray


@dataclass
class RemovalResult:
    """What removal decided for one frame.

    ``removed`` holds sorted, unique int64 indices into the frame's *full input*
    scan, whatever downsampling a strategy did inside. ``per_detection`` (optional)
    maps the index of a detection in the detections list to the int64 indices it removed;
    ``rejected`` the detections whose points were left in the scan, with the reason
    (:class:`Rejection`; filled by the LiDAR verification, ``[removal.verify]``).
    ``tracks``: the LiDAR tracks (:class:`TrackRecord`, ``[removal.tracking]``);
    ``moving_clusters``: the moving clusters removed (:class:`TrackRecord` with
    ``free_fraction``, ``[removal.moving]``); ``camera_tracks``: the camera strategy's
    motion-compensation tracks (:class:`CameraTrackRecord`). ``replayed`` is True when the
    removal was not computed but read back from an earlier run (``dynfilter run --resume``).
    """

    removed: np.ndarray
    per_detection: dict[int, np.ndarray] = field(default_factory=dict)
    rejected: list[Rejection] = field(default_factory=list)
    tracks: list[TrackRecord] = field(default_factory=list)
    moving_clusters: list[TrackRecord] = field(default_factory=list)
    camera_tracks: list[CameraTrackRecord] = field(default_factory=list)
    replayed: bool = False

    @classmethod
    def from_mask(cls, mask: np.ndarray, **kwargs) -> RemovalResult:
        return cls(np.flatnonzero(mask).astype(np.int64), **kwargs)

    @classmethod
    def nothing(cls) -> RemovalResult:
        return cls(np.empty(0, dtype=np.int64))

    def onto(self, original: np.ndarray) -> RemovalResult:
        """This result, computed on a subset of a scan, with every index mapped onto the full scan.

        ``original[i]`` is the full-scan index of the subset's point ``i`` (the engine runs
        removal on a scan's finite points only).
        """
        return replace(
            self,
            removed=original[self.removed],
            per_detection={k: original[np.asarray(v, dtype=np.int64)] for k, v in self.per_detection.items()},
            tracks=[replace(track, points=original[track.points]) for track in self.tracks],
            moving_clusters=[replace(track, points=original[track.points]) for track in self.moving_clusters],
        )


@dataclass(frozen=True)
class RegistrationReport:
    """What a backend's scan matching did with one frame (for observers and ``summary.json``).

    ``status``: ``"registered"`` (the registration's pose was taken), ``"gate-rejected"``
    (it disagreed with the odometry prior by more than the odometry's plausible error
    over the step: the frame kept the prior-propagated pose), ``"predicted"`` (nothing
    to register against yet, or too few points: the prediction was kept), ``"fallback"``
    (the backend raised; the pipeline kept the previous pose times the prior).
    ``correction_m`` / ``correction_deg``: the registration's correction of the
    prediction (its disagreement with the prior), before the gate;
    ``bound_m`` / ``bound_deg``: the gate's bounds for this step (NaN without a prior);
    ``degenerate_directions``: how many of the six pose directions the scene left
    unconstrained (kept at the prediction); ``message``: why, for a fallback.
    """

    status: str
    correction_m: float = float("nan")
    correction_deg: float = float("nan")
    bound_m: float = float("nan")
    bound_deg: float = float("nan")
    degenerate_directions: int = 0
    message: str = ""


@dataclass
class FrameResult:
    """Everything the pipeline computed for one frame, as observers see it.

    Arrays in it are read-only views: observers may read, never modify.
    ``kept`` is a bool mask over the frame's input points (``~kept`` = removed);
    ``pose`` is ``T_map_lidar``; ``timings_ms`` is per stage (read, detect,
    remove, register, ...). ``registration`` is what the backend's scan matching did
    (None when the backend does not report it, e.g. ``odometry``).
    """

    frame: Frame
    detections: list[Detection]
    removal: RemovalResult
    kept: np.ndarray
    pose: np.ndarray
    timings_ms: dict[str, float]
    registration: RegistrationReport | None = None


@dataclass
class RunContext:
    """What observers know about the run they watch.

    ``current_map`` returns the backend's map so far (M x 3 float32, map frame, read
    only; fetched from the backend at most once per frame, however many observers ask);
    ``static_map`` is the sensor's ground-truth static map when it has one.
    ``timings_ms`` maps each of the pipeline's stages to its milliseconds per frame so
    far (read only: the pipeline appends a frame's "map" and "observe" once every
    observer has seen it).
    ``config`` is the resolved pipeline config (plain TOML-able dict);
    ``plugins`` maps each stage to ``{"name", "distribution", "version"}``.
    """

    output_dir: Path
    config: dict
    plugins: dict[str, dict]
    current_map: Callable[[], np.ndarray]
    static_map: np.ndarray | None = None
    timings_ms: Mapping[str, Sequence[float]] = field(default_factory=dict)
