"""Sensor ``tum-rgbd``: TUM RGB-D benchmark sequences (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``).

Colour and depth images are associated by nearest timestamp (within
``max_difference``, as the benchmark's ``associate.py`` does); each depth image
(16-bit PNG, ``depth_factor`` = 5000 units per metre, registered to the colour
image) becomes the frame's point cloud. **The camera is the "LiDAR"**: points are
the depth points rotated into the LiDAR axis convention (x forward = optical z,
y left = -x, z up = -y), and ``CameraView.T_camera_lidar`` is that rotation.

``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, the colour camera's optical
frame in the motion-capture frame) is interpolated at each frame's time and given as
``GroundTruth.pose`` = ``T_map_lidar`` with the map = the frame-0 "LiDAR";
:meth:`TumRgbdSensor.ground_truth_trajectory` returns the whole trajectory for evaluation.
Intrinsics: ``intrinsics`` if set, else the benchmark's calibrated values for
freiburg1/2/3 when the folder name says which, else the ROS default (525, 525, 319.5, 239.5).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from dynfilter.api import (
    T_LIDAR_CAMERA_AXES,
    CameraIntrinsics,
    CameraView,
    Frame,
    GroundTruth,
    InputError,
    Provider,
    RecordedFrames,
    UserError,
    depth_to_points,
    frame_reader,
    hookimpl,
    invert,
    make_transform,
    option,
    present_file,
    read_text_lines,
    readable_file,
    transform_points,
)

__all__ = [
    "TumRgbdSensor",
    "read_file_list",
    "associate",
    "read_trajectory",
    "interpolate_pose",
    "open_tum_path",
    "TUM_INTRINSICS",
]

log = logging.getLogger("dynfilter.sensors")

#: fx fy cx cy of the benchmark's cameras (its "intrinsic camera calibration" page).
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}


def read_file_list(path: Path) -> list[tuple[float, list[str]]]:
    """A TUM list file: ``timestamp value...`` per line, ``#`` comments; sorted by time."""
    path = Path(path)
    entries = []
    for number, line in enumerate(read_text_lines(path, "list file", "timestamp value... per line"), start=1):
        line = line.replace(",", " ").strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        try:
            entries.append((float(fields[0]), fields[1:]))
        except ValueError:
            raise InputError(f"{path}:{number}: expected 'timestamp ...', got {line!r}") from None
    return sorted(entries, key=lambda entry: entry[0])


def associate(first: list[float], second: list[float], max_difference: float) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of nearest timestamps, each used once, closest pairs first (TUM's associate.py)."""
    first_t, second_t = np.asarray(first), np.asarray(second)
    if not len(first_t) or not len(second_t):
        return []
    # Candidate pairs within the limit, taken greedily by time difference.
    order = np.argsort(second_t)
    candidates = []
    for i, t in enumerate(first_t):
        position = np.searchsorted(second_t[order], t)
        for k in range(max(0, position - 2), min(len(order), position + 2)):
            j = order[k]
            difference = abs(t - second_t[j])
            if difference <= max_difference:
                candidates.append((difference, i, j))
    used_first, used_second, pairs = set(), set(), []
    for _, i, j in sorted(candidates):
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``groundtruth.txt`` -> (K timestamps, K x 4 x 4 poses)."""
    path = Path(path)
    entries = read_file_list(path)
    times, poses = [], []
    for stamp, values in entries:
        if len(values) != 7:
            raise InputError(f"{path}: expected 'timestamp tx ty tz qx qy qz qw', got {len(values) + 1} values")
        try:
            numbers = np.array([float(v) for v in values])
        except ValueError:
            raise InputError(
                f"{path}: at {stamp}: expected numbers 'tx ty tz qx qy qz qw', got {' '.join(values)!r}"
            ) from None
        if not np.isfinite(numbers).all() or not np.isfinite(stamp) or np.linalg.norm(numbers[3:7]) < 1e-9:
            raise InputError(
                f"{path}: at {stamp}: expected finite numbers and a non-zero quaternion, got {' '.join(values)!r}"
            )
        times.append(stamp)
        poses.append(make_transform(Rotation.from_quat(numbers[3:7]).as_matrix(), numbers[:3]))
    return np.array(times), np.array(poses).reshape(-1, 4, 4)


def interpolate_pose(times: np.ndarray, poses: np.ndarray, t: float, max_gap: float) -> np.ndarray | None:
    """The pose at ``t``: interpolated between the two samples around it (at most ``max_gap`` apart
    from ``t``), or None when the trajectory does not cover ``t``."""
    if not len(times):
        return None
    after = int(np.searchsorted(times, t))
    if after < len(times) and abs(times[after] - t) < 1e-9:
        return poses[after]
    if after == 0 or after == len(times):
        nearest = 0 if after == 0 else len(times) - 1
        return poses[nearest] if abs(times[nearest] - t) <= max_gap else None
    t0, t1 = times[after - 1], times[after]
    if t - t0 > max_gap or t1 - t > max_gap:
        return None
    share = (t - t0) / (t1 - t0)
    rotation = Slerp([0.0, 1.0], Rotation.from_matrix(poses[after - 1 : after + 1, :3, :3]))([share]).as_matrix()[0]
    translation = (1 - share) * poses[after - 1][:3, 3] + share * poses[after][:3, 3]
    return make_transform(rotation, translation)


@dataclass(frozen=True)
class TumRgbdParams:
    path: Path = option(None, "the sequence folder (with rgb.txt and depth.txt)", required=True, must_exist=True)
    depth_factor: float = option(5000.0, "depth PNG units per metre", min=0.0)
    max_difference: float = option(0.02, "max time between associated colour, depth and ground truth, s", min=0.0)
    intrinsics: list[float] = option([], "fx fy cx cy (default: by freiburg1/2/3 in the folder name)")
    camera_name: str = option("front", "name of the camera in frames and detections")
    point_stride: int = option(2, "point cloud from every n-th row and column of the depth", min=1)
    max_depth: float = option(0.0, "depth beyond this is dropped, m (0 = keep all)", min=0.0)
    ground_truth: bool = option(True, "read groundtruth.txt when present")


class TumRgbdSensor(RecordedFrames):
    """Frames of a TUM RGB-D sequence (a recorded sensor)."""

    def __init__(self, params: TumRgbdParams):
        path, max_difference, ground_truth = params.path, params.max_difference, params.ground_truth
        self.root = Path(path)
        for name in ("rgb.txt", "depth.txt"):
            if not readable_file(self.root / name, f"{name} list").is_file():  # (a FIFO: named, not "missing")
                raise InputError(
                    f"{self.root}: not a TUM RGB-D sequence: {name} is missing "
                    f"(expected rgb.txt, depth.txt and optionally groundtruth.txt)"
                )
        rgb, depth = read_file_list(self.root / "rgb.txt"), read_file_list(self.root / "depth.txt")
        pairs = associate([t for t, _ in rgb], [t for t, _ in depth], float(max_difference))
        if not pairs:
            raise InputError(
                f"{self.root}: no colour and depth images within {max_difference:g} s of each other "
                f"({len(rgb)} in rgb.txt, {len(depth)} in depth.txt)"
            )
        self.entries = [
            (depth[j][0], self.root / depth[j][1][0], rgb[i][0], self.root / rgb[i][1][0]) for i, j in pairs
        ]
        self.depth_factor = float(params.depth_factor)
        self.camera_name = params.camera_name
        self.point_stride = max(1, int(params.point_stride))
        self.max_depth = float(params.max_depth)
        self.max_difference = float(max_difference)
        self.T_camera_lidar = invert(T_LIDAR_CAMERA_AXES)
        self.fx_fy_cx_cy = self._intrinsics(list(params.intrinsics))
        self.trajectory_times = np.empty(0)
        self.trajectory = np.empty((0, 4, 4))
        self._map_from_world: np.ndarray | None = None
        truth_path = self.root / "groundtruth.txt"
        if ground_truth and present_file(
            truth_path, "the motion-capture trajectory (timestamp tx ty tz qx qy qz qw per line)"
        ):
            self.trajectory_times, camera_poses = read_trajectory(self.root / "groundtruth.txt")
            # Poses of the "LiDAR" (the camera, in LiDAR axes) in the motion-capture frame.
            self.trajectory = camera_poses @ self.T_camera_lidar
            first = interpolate_pose(self.trajectory_times, self.trajectory, self.entries[0][0], self.max_difference)
            first = self.trajectory[0] if first is None else first
            self._map_from_world = invert(first)

    def _intrinsics(self, configured: list[float]) -> tuple[float, float, float, float]:
        if configured:
            if len(configured) != 4:
                raise UserError(f"[sensor] intrinsics: expected fx fy cx cy, got {len(configured)} numbers")
            return tuple(float(v) for v in configured)
        name = str(self.root.resolve()).lower()
        for camera in ("freiburg1", "freiburg2", "freiburg3"):
            if camera in name:
                return TUM_INTRINSICS[camera]
        return TUM_INTRINSICS["default"]

    def __len__(self) -> int:
        return len(self.entries)

    def ground_truth_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(timestamps, ``T_map_lidar`` poses) of the whole ground truth, map = frame-0 "LiDAR"."""
        if self._map_from_world is None:
            return np.empty(0), np.empty((0, 4, 4))
        return self.trajectory_times.copy(), self._map_from_world @ self.trajectory

    @frame_reader
    def read(self, index: int) -> Frame:
        """Frame ``index``; CorruptFrame when its colour or depth image cannot be used."""
        depth_time, depth_path, rgb_time, rgb_path = self.entries[index]
        bgr = cv2.imread(str(readable_file(rgb_path, "colour image")), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{rgb_path}: cannot read the colour image")
        raw = cv2.imread(str(readable_file(depth_path, "depth image")), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            raise InputError(f"{depth_path}: expected a 16-bit single-channel depth PNG")
        if raw.shape != bgr.shape[:2]:
            raise InputError(
                f"{depth_path}: depth is {raw.shape[1]}x{raw.shape[0]}, its colour image {bgr.shape[1]}x{bgr.shape[0]}"
            )
        depth = raw.astype(np.float32) / np.float32(self.depth_factor)
        if self.max_depth > 0:
            depth[depth > self.max_depth] = 0.0
        height, width = depth.shape
        intrinsics = CameraIntrinsics(width, height, *self.fx_fy_cx_cy)
        mask = None
        if self.point_stride > 1:
            mask = np.zeros(depth.shape, dtype=bool)
            mask[:: self.point_stride, :: self.point_stride] = True
        points_camera, _ = depth_to_points(depth, intrinsics, mask)
        view = CameraView(
            name=self.camera_name,
            image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            intrinsics=intrinsics,
            T_camera_lidar=self.T_camera_lidar.copy(),
            timestamp=rgb_time,
            depth=depth,
        )
        frame = Frame(
            index=index,
            timestamp=depth_time,
            points=transform_points(T_LIDAR_CAMERA_AXES, points_camera),
            cameras=[view],
        )
        if self._map_from_world is not None:
            pose = interpolate_pose(self.trajectory_times, self.trajectory, depth_time, self.max_difference)
            if pose is None:
                frame.warnings.append(f"no ground truth within {self.max_difference:g} s of the frame")
            else:
                frame.ground_truth = GroundTruth(pose=self._map_from_world @ pose)
        return frame


def open_tum_path(path: Path) -> dict | None:
    """``{"path": ...}`` for a folder with ``rgb.txt`` and ``depth.txt``, otherwise None."""
    path = Path(path)
    # (lexists: a list that is a FIFO or a broken link is still this sensor's, to be named by it)
    if path.is_dir() and os.path.lexists(path / "rgb.txt") and os.path.lexists(path / "depth.txt"):
        return {"path": str(path)}
    return None


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "TUM RGB-D sequences: depth images as the point cloud, ground-truth trajectory for evaluation"


@hookimpl
def dynfilter_providers():
    """The sensor ``tum-rgbd``: its factory, description and options."""
    return [Provider("sensor", "tum-rgbd", TumRgbdSensor, DESCRIPTION, TumRgbdParams, open_path=open_tum_path)]
