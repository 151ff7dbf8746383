"""KITTI file formats: Velodyne scans, calibration, poses, object labels and 3D boxes.

Pure readers and geometry, no sensor logic: :mod:`dynfilter_sensors.kitti` builds
frames from them. Every reader raises :class:`dynfilter.errors.InputError` naming
the file and what was expected.

Coordinate frames (KITTI's own names, mapped onto dynfilter's conventions):

* ``velo`` -- the Velodyne, x-fwd/y-left/z-up: dynfilter's LiDAR frame.
* ``cam0`` rectified -- the reference camera after ``R0_rect``; object labels and
  odometry poses are in it (x-right/y-down/z-fwd).
* ``cam2`` rectified -- the left colour camera: ``P2 = K [I | t2]`` where ``t2`` is
  the baseline of camera 2 from camera 0 in the rectified frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dynfilter.api import InputError, invert, read_text, read_text_lines, readable_file

__all__ = [
    "read_velodyne_bin",
    "read_key_value_file",
    "KittiCalibration",
    "read_calibration",
    "read_poses",
    "read_times",
    "read_raw_timestamps",
    "ObjectLabel",
    "read_object_labels",
    "read_tracking_labels",
    "parse_label_line",
    "points_in_box_mask",
    "label_points_in_boxes",
    "box_corners_rect",
    "lidar_poses_from_camera_poses",
    "PERSON_CLASSES",
]

#: KITTI object classes that are people (compared case-insensitively).
PERSON_CLASSES = ("Pedestrian", "Person_sitting", "Cyclist")


# -- scans --------------------------------------------------------------------------------------


def read_velodyne_bin(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI ``.bin`` scan: float32 records ``x y z intensity``; returns ``(points, intensity)``.

    Records with NaN or infinite coordinates are returned as they are (see above).
    """
    path = readable_file(path, "scan")
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as error:
        raise InputError(f"{path}: cannot read the scan ({error})") from error
    if raw.size % 4:
        raise InputError(
            f"{path}: truncated scan: {path.stat().st_size} bytes is not a whole number "
            f"of 16-byte records (float32 x y z intensity)"
        )
    records = raw.reshape(-1, 4)
    # Non-finite points are kept: removed indices must stay indices into the file's records,
    # and the pipeline ignores such points (with a warning), or skips a scan that has no finite one.
    return np.ascontiguousarray(records[:, :3]), np.ascontiguousarray(records[:, 3])


# -- calibration --------------------------------------------------------------------------------


def read_key_value_file(path: Path) -> dict[str, np.ndarray]:
    """A KITTI calibration file: lines ``KEY: v1 v2 ...`` (or ``KEY v1 v2 ...``) -> float arrays.

    Lines whose values are not numbers (e.g. ``calib_time: 09-Jan-2012``) are ignored.
    """
    path = readable_file(path, "calibration file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: cannot read the calibration ({error})") from error
    values: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        if not line.strip():
            continue
        key, rest = _key_and_text(line)
        try:
            values[key] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            continue
    return values


def _key_and_text(line: str) -> tuple[str, str]:
    """``KEY: v1 v2 ...`` (or ``KEY v1 v2 ...``: the KITTI tracking devkit writes "R_rect 1 0 0 ..."
    without the colon) -> the key and the values' text."""
    line = line.strip()
    key, _, rest = line.partition(":") if ":" in line.split()[0] else line.partition(" ")
    return key.strip(), rest.strip()


# Names different KITTI releases use for the same matrix.
_R0_KEYS = ("R0_rect", "R_rect", "R0")
_TR_KEYS = ("Tr_velo_to_cam", "Tr_velo_cam", "Tr")


@dataclass(frozen=True)
class KittiCalibration:
    """The calibration of the Velodyne and the rectified colour camera 2.

    ``P2`` 3 x 4, ``R0_rect`` 3 x 3 (identity for odometry-style files, whose ``Tr``
    already maps into the rectified camera 0), ``Tr_velo_to_cam`` 4 x 4 (velo -> cam0).
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    source: str = ""

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 intrinsics of the rectified camera 2."""
        return self.P2[:, :3]

    @property
    def T_cam0_velo(self) -> np.ndarray:
        """Velodyne -> rectified camera 0 (the frame of labels and odometry poses)."""
        rect = np.eye(4)
        rect[:3, :3] = self.R0_rect
        return rect @ self.Tr_velo_to_cam

    @property
    def T_cam2_cam0(self) -> np.ndarray:
        """Rectified camera 0 -> rectified camera 2: the translation ``K^-1 P2[:, 3]``.

        ``P2 = K [I | t]``, so ``t = K^-1 P2[:, 3]``; with it ``K (T_cam2_cam0 p)``
        equals ``P2 p`` exactly, which is what makes dynfilter's pinhole projection
        agree with KITTI's ``P2 R0_rect Tr_velo_to_cam``.
        """
        transform = np.eye(4)
        transform[:3, 3] = np.linalg.solve(self.K, self.P2[:, 3])
        return transform

    @property
    def T_camera_lidar(self) -> np.ndarray:
        """Velodyne -> rectified camera 2 (dynfilter's ``CameraView.T_camera_lidar``)."""
        return self.T_cam2_cam0 @ self.T_cam0_velo

    @property
    def fx(self) -> float:
        return float(self.P2[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P2[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P2[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P2[1, 2])


def _matrix(
    values: dict[str, np.ndarray],
    keys: tuple[str, ...],
    size: int,
    shape: tuple[int, int],
    path: Path,
    *,
    required: bool = True,
) -> np.ndarray | None:
    for key in keys:
        if key in values:
            found = values[key]
            if not np.isfinite(found).all():
                raise InputError(f"{path}: calibration {key!r} has non-finite values (expected {size} numbers)")
            if found.size != size:
                raise InputError(
                    f"{path}: calibration {key!r} has {found.size} values, expected {size} "
                    f"(a row-major {shape[0]} x {shape[1]} matrix)"
                )
            return found.reshape(shape)
    if required:
        for key, text in _unreadable_values(path, keys):
            raise InputError(f"{path}: calibration {key!r} is not {size} numbers: {text[:60]!r}")
        raise InputError(
            f"{path}: calibration is missing {' / '.join(repr(k) for k in keys)} "
            f"(found: {', '.join(sorted(values)) or 'nothing'})"
        )
    return None


def _unreadable_values(path: Path, keys: tuple[str, ...]) -> list[tuple[str, str]]:
    """The lines of ``keys`` that :func:`read_key_value_file` skipped as not numbers (for the error)."""
    lines = (_key_and_text(line) for line in path.read_text(errors="replace").splitlines() if line.strip())
    return [(key, text) for key, text in lines if key in keys]


def read_calibration(path: Path) -> KittiCalibration:
    """Read a KITTI calibration file of any of the three styles.

    Odometry (``P0``-``P3``, ``Tr``), tracking/raw (``P2``, ``R0_rect`` or ``R_rect``,
    ``Tr_velo_to_cam`` or ``Tr_velo_cam``) and object (per-frame, same keys as tracking).
    """
    path = Path(path)
    values = read_key_value_file(path)
    P2 = _matrix(values, ("P2",), 12, (3, 4), path)
    if abs(P2[0, 0]) < 1e-9 or abs(P2[1, 1]) < 1e-9:
        raise InputError(f"{path}: calibration 'P2' has a zero focal length ({P2[0, 0]}, {P2[1, 1]})")
    R0 = _matrix(values, _R0_KEYS, 9, (3, 3), path, required=False)
    Tr = _matrix(values, _TR_KEYS, 12, (3, 4), path)
    Tr4 = np.vstack([Tr, [0.0, 0.0, 0.0, 1.0]])
    if not np.allclose(Tr4[:3, :3] @ Tr4[:3, :3].T, np.eye(3), atol=1e-3):
        raise InputError(
            f"{path}: calibration Tr_velo_to_cam/Tr is not a rigid transform (its rotation part is not orthonormal)"
        )
    return KittiCalibration(P2, np.eye(3) if R0 is None else R0, Tr4, source=str(path))


# -- poses and times ----------------------------------------------------------------------------


def read_poses(path: Path) -> np.ndarray:
    """A KITTI pose file: one row-major 3 x 4 matrix (12 numbers) per line -> K x 4 x 4."""
    path = Path(path)
    poses = []
    for number, line in enumerate(read_text_lines(path, "pose file", "one 3 x 4 pose per line"), start=1):
        if not line.strip():
            continue
        try:
            values = np.array([float(v) for v in line.split()])
        except ValueError:
            raise InputError(f"{path}:{number}: expected 12 numbers (a 3 x 4 pose), got {line!r}") from None
        if values.size != 12:
            raise InputError(f"{path}:{number}: expected 12 numbers (a 3 x 4 pose), got {values.size}")
        poses.append(np.vstack([values.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]]))
    return np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def lidar_poses_from_camera_poses(camera_poses: np.ndarray, T_cam0_velo: np.ndarray) -> np.ndarray:
    """KITTI odometry poses (camera 0 in camera 0 of the first frame) -> ``T_map_lidar``.

    ``T_map_lidar_k = T_velo0_cam0 · P_0^-1 · P_k · T_cam0_velo``: the map is the
    LiDAR frame of frame 0, whatever the first camera pose is.
    """
    T_velo_cam0 = invert(T_cam0_velo)
    first_inverse = invert(camera_poses[0]) if len(camera_poses) else np.eye(4)
    return np.array([T_velo_cam0 @ first_inverse @ pose @ T_cam0_velo for pose in camera_poses])


def read_times(path: Path) -> np.ndarray:
    """``times.txt``: one timestamp in seconds per line."""
    path = Path(path)
    try:
        text = read_text(path, "times file", "one number (seconds) per line")
        return np.array([float(line) for line in text.split()], dtype=np.float64)
    except ValueError as error:
        raise InputError(f"{path}: expected one number (seconds) per line ({error})") from None


def read_raw_timestamps(path: Path) -> np.ndarray:
    """KITTI raw ``timestamps.txt`` (``2011-09-26 13:02:25.964389445``) -> seconds since the first."""
    import datetime

    path = Path(path)
    seconds = []
    lines = read_text_lines(path, "timestamps file", "one 'YYYY-MM-DD HH:MM:SS.fraction' per line")
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        try:
            date, _, clock = line.partition(" ")
            whole, _, fraction = clock.partition(".")
            stamp = datetime.datetime.strptime(f"{date} {whole}", "%Y-%m-%d %H:%M:%S")
            seconds.append(stamp.timestamp() + float(f"0.{fraction or 0}"))
        except ValueError:
            raise InputError(f"{path}:{number}: expected 'YYYY-MM-DD HH:MM:SS.fraction', got {line!r}") from None
    times = np.array(seconds, dtype=np.float64)
    return times - times[0] if len(times) else times


# -- labels and boxes ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectLabel:
    """One KITTI object label.

    ``box_2d`` is ``(x1, y1, x2, y2)`` pixels of image 2; ``dimensions`` ``(h, w, l)``
    metres; ``location`` the bottom centre ``(x, y, z)`` in rectified camera 0
    coordinates; ``rotation_y`` the yaw about the camera's y axis. ``track_id`` is
    set for tracking labels.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    box_2d: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None
    frame: int | None = None
    track_id: int | None = None

    def bottom_centred(self, origin: str) -> ObjectLabel:
        """The label with ``location`` at its box's bottom centre, read as ``origin`` ("bottom", KITTI's
        convention, or "centre": a converter that wrote the box's centre; camera y points down)."""
        if origin == "bottom":
            return self
        x, y, z = self.location
        return replace(self, location=(x, y + self.dimensions[0] / 2.0, z))

    def is_person(self, classes=PERSON_CLASSES) -> bool:
        return self.type.lower() in {c.lower() for c in classes}

    @property
    def has_valid_box_2d(self) -> bool:
        """False for the degenerate 2D boxes some converters write (e.g. ``0 y1 0 y2``)."""
        x1, y1, x2, y2 = self.box_2d
        return bool(np.all(np.isfinite(self.box_2d)) and x2 - x1 >= 1.0 and y2 - y1 >= 1.0)

    @property
    def has_valid_box_3d(self) -> bool:
        h, w, l = self.dimensions
        return h > 0 and w > 0 and l > 0 and self.location[2] > -999


def parse_label_line(fields: list[str], where: str, *, tracking: bool = False) -> ObjectLabel:
    """One label from its whitespace-split fields (object: 15 or 16, tracking: 17 or 18)."""
    frame = track_id = None
    if tracking:
        if len(fields) not in (17, 18):
            raise InputError(
                f"{where}: expected 17 or 18 columns (frame track_id type ... rot_y [score]), got {len(fields)}"
            )
        try:
            frame, track_id = int(fields[0]), int(fields[1])
        except ValueError:
            raise InputError(
                f"{where}: the frame and track id columns must be integers, got {fields[0]!r} {fields[1]!r}"
            ) from None
        fields = fields[2:]
    if len(fields) not in (15, 16):
        raise InputError(
            f"{where}: expected 15 or 16 columns (type truncated occluded alpha x1 y1 x2 y2 "
            f"h w l x y z rot_y [score]), got {len(fields)}"
        )
    try:
        numbers = [float(v) for v in fields[1:]]
    except ValueError:
        raise InputError(f"{where}: label columns after the type must be numbers: {' '.join(fields)!r}") from None
    if not numbers[1].is_integer():
        raise InputError(f"{where}: the 'occluded' column must be an integer (0-3), got {fields[2]!r}")
    return ObjectLabel(
        type=fields[0],
        truncated=numbers[0],
        occluded=int(numbers[1]),
        alpha=numbers[2],
        box_2d=tuple(numbers[3:7]),
        dimensions=tuple(numbers[7:10]),
        location=tuple(numbers[10:13]),
        rotation_y=numbers[13],
        score=numbers[14] if len(numbers) > 14 else None,
        frame=frame,
        track_id=track_id,
    )


def read_object_labels(path: Path) -> list[ObjectLabel]:
    """A KITTI object ``label_2/NNNNNN.txt``: one label per line."""
    path = Path(path)
    labels = []
    for number, line in enumerate(read_text_lines(path, "label file", "one KITTI object label per line"), start=1):
        fields = line.split()
        if fields:
            labels.append(parse_label_line(fields, f"{path}:{number}"))
    return labels


def read_tracking_labels(path: Path) -> dict[int, list[ObjectLabel]]:
    """A KITTI tracking ``label_02/SSSS.txt``: labels of every frame, by frame number."""
    path = Path(path)
    by_frame: dict[int, list[ObjectLabel]] = {}
    lines = read_text_lines(path, "label file", "one KITTI tracking label per line")
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if fields:
            label = parse_label_line(fields, f"{path}:{number}", tracking=True)
            by_frame.setdefault(label.frame, []).append(label)
    return by_frame


def _rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def points_in_box_mask(points_rect: np.ndarray, label: ObjectLabel, margin: float = 0.0) -> np.ndarray:
    """N bool: the points (rectified camera 0 coordinates) inside the label's 3D box.

    The box's origin is its bottom centre; it extends ``l`` along its own x (the
    heading), ``w`` along z and ``h`` upwards, i.e. towards camera -y.
    """
    h, w, l = label.dimensions
    local = (np.asarray(points_rect, dtype=np.float64) - np.asarray(label.location)) @ _rotation_y(label.rotation_y)
    return (
        (np.abs(local[:, 0]) <= l / 2 + margin)
        & (np.abs(local[:, 2]) <= w / 2 + margin)
        & (local[:, 1] <= margin)
        & (local[:, 1] >= -h - margin)
    )


#: Cell (m) of the horizontal grid that hands each box only the points near it (about a car's length).
BOX_GRID_CELL = 4.0


def label_points_in_boxes(points_rect: np.ndarray, boxes: list[tuple[int, ObjectLabel]], background: int) -> np.ndarray:
    """N int32 instance ids: each point inside a box gets that box's id, others ``background``.

    ``boxes`` are ``(instance id, label)`` pairs; a point in two overlapping boxes keeps
    the first box's id. The same test as :func:`points_in_box_mask`, but each box only
    looks at the points of the grid cells (x/z of the rectified camera, the ground
    plane) its footprint touches: one sort of the scan for all boxes instead of a pass
    over the whole scan per box (46 boxes on an 86k-point Argoverse scan: ~0.4 s -> ms).
    """
    points_rect = np.asarray(points_rect, dtype=np.float64)
    ids = np.full(len(points_rect), background, dtype=np.int32)
    if not boxes or len(points_rect) == 0:
        return ids
    # Footprint of each box: its centre and the radius of the circle round its l x w rectangle.
    centres = np.array([(label.location[0], label.location[2]) for _, label in boxes], dtype=np.float64)
    radii = np.array([np.hypot(label.dimensions[2], label.dimensions[1]) / 2 for _, label in boxes]) + 1e-6
    low, high = (centres - radii[:, None]).min(axis=0), (centres + radii[:, None]).max(axis=0)
    x, z = points_rect[:, 0], points_rect[:, 2]
    near = np.flatnonzero((x >= low[0]) & (x <= high[0]) & (z >= low[1]) & (z <= high[1]))
    shape = np.floor((high - low) / BOX_GRID_CELL).astype(np.int64) + 1
    cells = np.floor((points_rect[near][:, [0, 2]] - low) / BOX_GRID_CELL).astype(np.int64)
    keys = np.minimum(cells[:, 0], shape[0] - 1) * shape[1] + np.minimum(cells[:, 1], shape[1] - 1)
    order = np.argsort(keys, kind="stable")
    sorted_keys, sorted_points = keys[order], near[order]
    for (instance_id, label), centre, radius in zip(boxes, centres, radii):
        first = np.floor((centre - radius - low) / BOX_GRID_CELL).astype(np.int64).clip(0, shape - 1)
        last = np.floor((centre + radius - low) / BOX_GRID_CELL).astype(np.int64).clip(0, shape - 1)
        rows = np.arange(first[0], last[0] + 1) * shape[1]
        starts = np.searchsorted(sorted_keys, rows + first[1], side="left")
        ends = np.searchsorted(sorted_keys, rows + last[1], side="right")
        candidates = np.concatenate([sorted_points[a:b] for a, b in zip(starts, ends)])
        if len(candidates) == 0:
            continue
        candidates.sort()  # scan order, as a pass over the whole scan would see them
        inside = candidates[points_in_box_mask(points_rect[candidates], label)]
        inside = inside[ids[inside] == background]
        ids[inside] = instance_id
    return ids


def box_corners_rect(label: ObjectLabel) -> np.ndarray:
    """The 8 corners (8 x 3, rectified camera 0 coordinates) of the label's 3D box."""
    h, w, l = label.dimensions
    x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
    y = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    z = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    return np.stack([x, y, z], axis=1) @ _rotation_y(label.rotation_y).T + np.asarray(label.location)
