"""What every built-in backend shares: input checks, the accumulated map, the planar constraint,
the target-update gate and their options.

Every backend builds the same kind of map: each registered scan, placed at its
estimated pose, inserted into a :class:`dynfilter.pointcloud.VoxelMap` (one point
per voxel), so maps are comparable across backends and memory stays bounded by
the mapped volume however long the run is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dynfilter.api import (
    InputError,
    UserError,
    VoxelMap,
    as_points,
    invert,
    option,
    rigid_transform,
    rotation_angle_deg,
    transform_points,
    voxel_downsample_indices,
)

from ._gate import GateParams

__all__ = [
    "MapParams",
    "DeskewParams",
    "ScanMatcherParams",
    "height_band_option",
    "PLANAR_AUTO",
    "planar_enabled",
    "AccumulatedMap",
    "TargetUpdateGate",
    "target_update_distance_option",
    "target_update_angle_option",
    "check_scan",
    "check_prior",
    "check_times",
    "native_pose",
    "native_times",
    "check_height_band",
    "in_height_band",
    "planar_pose",
    "deskew",
    "sweep_motion",
    "deskewed_in_range",
]


@dataclass(frozen=True)
class MapParams:
    """The accumulated map's options, shared by every backend."""

    map_voxel_size: float = option(0.05, "voxel size of the accumulated map (one point per voxel), m", min=0.001)
    map_max_points: int = option(
        0, "cap on the map's points, dropping those farthest from the robot (0: bounded by the volume only)", min=0
    )


@dataclass(frozen=True)
class DeskewParams:
    """The plausibility check of deskewing, shared by the backends that deskew (:func:`sweep_motion`)."""

    deskew_max_speed: float = option(
        3.0,
        "no deskewing when the motion since the previous scan, spread over one sweep, is faster "
        "than this (m/s): the scans are then not consecutive sweeps (stop-and-go, skipped frames)",
        min=0.0,
    )
    deskew_max_turn_rate_deg: float = option(180.0, "... or turns faster than this (deg/s)", min=0.0)


def height_band_problem(z_range) -> str | None:
    """What is wrong with a ``registration_z_range`` value (None: nothing)."""
    values = list(z_range or [])
    if not values or (len(values) == 2 and all(np.isfinite(values)) and values[0] < values[1]):
        return None
    return "expected [low, high] with low < high (LiDAR-frame z, m), or [] for every point"


def height_band_option(default: list[float], note: str = ""):
    """The ``registration_z_range`` field, with a backend's default band (and what else its help
    should say for that backend): the points a backend registers (the map still gets all)."""
    return option(
        default,
        "[low, high]: only points with LiDAR-frame z in this band are registered (the map still gets every "
        "point); leaving out the floor's and ceiling's rings stops ICP being pulled towards "
        "zero motion along a corridor. [] = every point" + note,
        check=height_band_problem,
    )


def check_height_band(z_range, backend: str) -> tuple[float, float] | None:
    """``registration_z_range`` as (low, high), or None for "every point"; UserError when malformed."""
    problem = height_band_problem(z_range)
    if problem:
        raise UserError(f"backend {backend!r}: registration_z_range = {list(z_range)}: {problem}")
    values = list(z_range or [])
    return (float(values[0]), float(values[1])) if values else None


def check_ranges(min_range: float, max_range: float, backend: str) -> None:
    """UserError unless ``min_range`` < ``max_range``: otherwise no point is registered, and the run
    gives an empty map without a word."""
    if not min_range < max_range:
        raise UserError(
            f"backend {backend!r}: min_range = {min_range:g} m is not below max_range = {max_range:g} m: "
            "every point would be dropped"
        )


def in_height_band(points: np.ndarray, band: tuple[float, float] | None) -> np.ndarray:
    """The points inside the height band (all of them when ``band`` is None)."""
    if band is None:
        return points
    z = points[:, 2]
    return points[(z >= band[0]) & (z <= band[1])]


#: ``planar``'s default: resolved from the sensor's platform when the pipeline is built
#: (:func:`dynfilter.config.resolve_planar`): on for a ground robot, off otherwise.
PLANAR_AUTO = "auto"


@dataclass(frozen=True)
class ScanMatcherParams(MapParams, GateParams):
    """What every scan-matching backend's params share: the map, the consistency gate and the
    ground-robot constraint."""

    # Declared bool, defaulting to "auto" (resolved by the pipeline from the sensor's platform).
    planar: bool | str = option(
        PLANAR_AUTO,
        "ground robot on one floor, LiDAR mounted level: scan matching corrects only x, y and yaw of the "
        "prediction; z, roll and pitch stay the prediction's (wheel odometry measures none of them, and on "
        'one floor they do not change). Unset: "auto", on when the sensor\'s platform is a ground robot '
        "(rig, l515, vlp16, the simulator, KITTI-style folders with odometry.txt), off otherwise; "
        "summary.json records the value used",
        type=bool,
    )


def planar_enabled(planar) -> bool:
    """``planar`` as a flag: True or False as set; "auto" left unresolved (a backend built outside a
    pipeline, which knows no sensor) is off."""
    return planar is True


def planar_pose(predicted: np.ndarray, estimated: np.ndarray) -> np.ndarray:
    """``estimated`` with only the in-plane part of its correction of ``predicted`` kept.

    The correction ``predicted^-1 @ estimated`` (in the LiDAR frame of the
    prediction) is reduced to its x, y translation and its rotation about z, and
    applied to the prediction. Scan matching cannot then tilt or lift a robot that
    drives on one floor: with a 16-beam LiDAR the floor and the ceiling are all that
    constrain pitch and height, and errors of a few tenths of a degree there
    integrate into decimetres of height drift over a corridor.
    """
    correction = invert(predicted) @ estimated
    yaw = np.arctan2(correction[1, 0], correction[0, 0])
    flat = np.eye(4)
    flat[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    flat[:2, 3] = correction[:2, 3]
    return predicted @ flat


def target_update_distance_option(default: float):
    """The ``target_update_distance`` field of :class:`TargetUpdateGate`, with a backend's default
    (0.5 m for the backends whose targets pile up points)."""
    return option(
        default,
        "the registration target (previous scan or local map) takes a scan only when it was taken at "
        "least this far from the last scan it took, m (0: every scan)",
        min=0.0,
    )


def target_update_angle_option(default: float):
    """The ``target_update_angle_deg`` field of :class:`TargetUpdateGate`, with a backend's default."""
    return option(default, "... or turned at least this much since, deg (0: every scan)", min=0.0)


class TargetUpdateGate:
    """Whether a scan at a pose goes into the registration target: keyframes by distance and angle.

    A multi-beam LiDAR's rings on floors and walls move with the sensor. Every
    scan of a robot that stands or creeps adds another copy of nearly the same
    ring pattern to the target, and point-to-point matching against that pile
    prefers the pose the copies were taken from: it is pulled towards zero motion.
    Taking a scan only every ``distance`` metres or ``angle_deg`` degrees keeps the
    target a sampling of the surfaces rather than of one viewpoint.

    Distances are measured between estimated poses. (Measuring them by the chained
    wheel odometry instead renews the target sooner when registration underestimates
    the motion; on 600 frames of ``long`` that raised point-to-plane ``simple-icp``'s
    ATE from 0.15 to 0.65 m.)
    """

    def __init__(self, distance: float, angle_deg: float):
        self.distance, self.angle_deg = float(distance), float(angle_deg)
        self._last: np.ndarray | None = None

    def due(self, pose: np.ndarray) -> bool:
        """Whether the target should take the scan at ``pose`` (then call :meth:`take` if it did)."""
        if self._last is None:
            return True
        motion = invert(self._last) @ pose
        return bool(np.linalg.norm(motion[:3, 3]) >= self.distance or rotation_angle_deg(motion) >= self.angle_deg)

    def take(self, pose: np.ndarray) -> None:
        """The target took the scan at ``pose``: distances are measured from here on."""
        self._last = np.asarray(pose, dtype=np.float64).copy()

    @property
    def last(self) -> np.ndarray | None:
        """The pose of the last scan the target took (None before the first)."""
        return self._last


def sweep_motion(
    motion: np.ndarray | None, times: np.ndarray | None, max_speed: float, max_turn_rate_deg: float
) -> np.ndarray | None:
    """The motion to deskew a sweep with, or None when deskewing would do harm.

    Deskewing (KISS-ICP's model, used by every backend here) takes the motion since
    the previous scan to have happened *during* this sweep. That holds for
    consecutive sweeps of a spinning LiDAR, not for a robot that stopped to scan
    (stop-and-go) or for skipped frames: a 4.5 m step spread over a 0.1 s sweep
    smears the scan by metres. So the motion is refused when, spread over the
    sweep's duration (the times' range), it is faster than a robot moves.
    """
    if motion is None or times is None or len(times) == 0:
        return None
    span = float(times.max() - times.min())
    if span <= 0:
        return None
    speed = np.linalg.norm(motion[:3, 3]) / span
    turn_rate = rotation_angle_deg(motion) / span
    if speed > max_speed or turn_rate > max_turn_rate_deg:
        return None
    return motion


def check_scan(points, backend: str) -> np.ndarray:
    """The scan as N x 3 float32 with only finite points; InputError naming the backend otherwise."""
    try:
        points = as_points(points)
    except ValueError as error:
        raise InputError(f"backend {backend!r}: register(points): {error}") from None
    finite = np.isfinite(points).all(axis=1)
    return points if finite.all() else points[finite]


def check_prior(motion_prior, backend: str) -> np.ndarray | None:
    """The motion prior as an exactly rigid 4 x 4 float64 transform (or None).

    Rounding (pose text, quaternions) is re-orthonormalised away
    (:func:`dynfilter.geometry.rigid_transform`): native libraries abort on a rotation
    off by 1e-10. A matrix far from rigid, or non-finite, is an InputError.
    """
    if motion_prior is None:
        return None
    try:
        return rigid_transform(motion_prior)
    except ValueError as error:
        raise InputError(f"backend {backend!r}: register(motion_prior=...): {error}") from None


def native_times(times: np.ndarray) -> np.ndarray:
    """Per-point times as the contiguous float64 vector native deskewing takes."""
    return np.ascontiguousarray(times, dtype=np.float64).ravel()


def native_pose(pose: np.ndarray) -> np.ndarray:
    """A pose about to be handed to native code (an initial guess, a map insertion pose), exactly rigid.

    Our own poses are products of rigid transforms and of the libraries' results, so
    rounding is all that can be wrong with them; it is removed before Sophus sees it.
    """
    return rigid_transform(pose)


def check_times(point_times, n_points: int, backend: str) -> np.ndarray | None:
    """Per-point times as float64 of length N (or None)."""
    if point_times is None:
        return None
    times = np.asarray(point_times, dtype=np.float64).ravel()
    if len(times) != n_points:
        raise InputError(
            f"backend {backend!r}: register(point_times=...): {len(times)} times "
            f"for {n_points} points (expected one per point)"
        )
    return times


def deskew(points: np.ndarray, times: np.ndarray | None, motion: np.ndarray) -> np.ndarray:
    """Undo motion skew: every point moved into the LiDAR frame at the scan's timestamp (t = 0).

    ``motion`` (T_prev_curr) is taken to be spread uniformly over the sweep, which
    spans the times' range (KISS-ICP's model); a point taken at time t was seen
    from ``T_0_t = motion ** (t / (t_max - t_min))`` (rotation vector and translation
    scaled). Without times, or a sweep of zero length, points are returned as given.
    """
    if times is None or len(times) == 0:
        return points
    span = float(times.max() - times.min())
    if span <= 0:
        return points
    fraction = times / span
    rotvec = Rotation.from_matrix(motion[:3, :3]).as_rotvec()
    rotations = Rotation.from_rotvec(fraction[:, None] * rotvec[None, :])
    moved = rotations.apply(points.astype(np.float64)) + fraction[:, None] * motion[:3, 3][None, :]
    return moved.astype(np.float32)


class AccumulatedMap:
    """Scans placed at their poses, merged into a bounded voxel map.

    Insertion into the voxel map costs a sort of the whole map, so scans are
    buffered (already voxel-downsampled, in the map frame) and merged in batches
    of ``flush_points``; the buffer is part of the memory bound.
    """

    def __init__(self, voxel_size: float, max_points: int = 0, flush_points: int = 100_000):
        self.voxel_size = float(voxel_size)
        self._map = VoxelMap(self.voxel_size, max_points=max_points or None)
        self._flush_points = int(flush_points)
        self._pending: list[np.ndarray] = []
        self._pending_count = 0
        self._origin = np.zeros(3)

    def add(self, points_lidar: np.ndarray, T_map_lidar: np.ndarray) -> None:
        """Insert a scan (LiDAR frame) seen from pose ``T_map_lidar``."""
        if len(points_lidar) == 0:
            return
        keep = voxel_downsample_indices(points_lidar, self.voxel_size)
        self.add_map_points(transform_points(T_map_lidar, points_lidar[keep]), T_map_lidar[:3, 3])

    def add_map_points(self, points_map: np.ndarray, origin: np.ndarray) -> None:
        """Insert points already in the map frame, seen from ``origin``."""
        self._pending.append(np.asarray(points_map, dtype=np.float32))
        self._pending_count += len(points_map)
        self._origin = np.asarray(origin, dtype=np.float64)
        if self._pending_count >= self._flush_points:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            self._map.insert(np.concatenate(self._pending), origin=self._origin)
        self._pending, self._pending_count = [], 0

    def clear(self) -> None:
        self._map = VoxelMap(self.voxel_size, max_points=self._map.max_points)
        self._pending, self._pending_count = [], 0

    def __len__(self) -> int:
        self._flush()
        return len(self._map)

    def points(self) -> np.ndarray:
        """The map so far, M x 3 float32 (map frame)."""
        self._flush()
        return self._map.points()


def deskewed_in_range(
    points: np.ndarray,
    times: np.ndarray | None,
    motion: np.ndarray | None,
    *,
    max_speed: float,
    max_turn_rate_deg: float,
    min_range: float,
    max_range: float,
) -> np.ndarray:
    """The scan deskewed with ``motion`` where that is plausible (:func:`sweep_motion`; None:
    no deskewing), then cropped to ``min_range``..``max_range`` from the sensor."""
    sweep = sweep_motion(motion, times, max_speed, max_turn_rate_deg)
    if sweep is not None:
        points = deskew(points, times, sweep)
    distance = np.linalg.norm(points, axis=1)
    return points[(distance >= min_range) & (distance <= max_range)]


def checked_deskewed_scan(
    backend, name: str, points, point_times, motion_prior
) -> tuple[np.ndarray, np.ndarray | None]:
    """``(points, prior)`` for a scan-to-map backend: the scan and prior checked, the scan deskewed
    with the motion since the previous scan (the prior, else the backend's last motion; none for
    the first scan) and cut to the backend's range. ``backend`` has ``deskew``, ``_pose``,
    ``_last_motion``, ``deskew_max_speed``, ``deskew_max_turn_rate_deg``, ``min_range``, ``max_range``."""
    points = check_scan(points, name)
    prior = check_prior(motion_prior, name)
    times = check_times(point_times, len(points), name)
    first = backend._pose is None
    motion = None if not backend.deskew or first else (prior if prior is not None else backend._last_motion)
    in_range = deskewed_in_range(
        points,
        times,
        motion,
        max_speed=backend.deskew_max_speed,
        max_turn_rate_deg=backend.deskew_max_turn_rate_deg,
        min_range=backend.min_range,
        max_range=backend.max_range,
    )
    return in_range, prior
