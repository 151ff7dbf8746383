"""Sensor ``folder``: one PLY or PCD file per frame, optional images, a small calibration file.

Layout under ``path`` (the point files may also sit in ``path`` itself)::

    scans/000000.pcd ...          one point cloud per frame (PLY or PCD, read with Open3D;
                                  an ``intensity`` attribute is kept), LiDAR frame
    images/000000.png ...         optional colour images with the same names
    depth/000000.png ...          optional 16-bit depth registered to the images
    calibration.toml | .json      needed with images: the camera's intrinsics and T_camera_lidar
    times.txt                     optional, one timestamp (s) per frame

The calibration file::

    [camera]
    name = "front"                       # optional
    intrinsics = [fx, fy, cx, cy]
    T_camera_lidar = [16 numbers, row-major]
    depth_scale = 0.001                  # optional, metres per depth unit

Open3D does not fail on a truncated file (it warns and returns garbage), so each
file's header is checked against its size first; ``read(i)`` of a bad file raises
:class:`~dynfilter.errors.CorruptFrame` (the core skips it or stops, ``[pipeline] on_corrupt_frame``).
"""

from __future__ import annotations

import json
import logging
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dynfilter.api import (
    PLY_TYPE_BYTES,
    CameraIntrinsics,
    CameraView,
    Frame,
    InputError,
    Provider,
    RecordedFrames,
    as_transform,
    frame_reader,
    hookimpl,
    option,
    present_file,
    present_folder,
    read_text,
    readable_file,
)

__all__ = [
    "FolderSensor",
    "FolderParams",
    "read_point_file",
    "check_point_file",
    "read_folder_calibration",
    "open_folder_path",
]

log = logging.getLogger("dynfilter.sensors")

POINT_SUFFIXES = (".ply", ".pcd")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: What the calibration and times.txt files hold (their error messages).
CALIBRATION_EXPECTED = "a [camera] table (TOML or JSON)"
TIMES_EXPECTED = "one number (seconds) per line"


def _header(path: Path, end: bytes, limit: int = 65536) -> tuple[list[str], int]:
    with path.open("rb") as handle:
        head = handle.read(limit)
    position = head.find(end)
    if position < 0:
        raise InputError(f"{path}: no {end.decode().strip()!r} line: not a valid point cloud file")
    header_end = head.index(b"\n", position) + 1 if b"\n" in head[position:] else len(head)
    return head[:header_end].decode("ascii", errors="replace").splitlines(), header_end


def check_point_file(path: Path) -> None:
    """Raise InputError when a PLY/PCD file is truncated (its header promises more data than it has)."""
    path = Path(path)
    size = path.stat().st_size
    if path.suffix.lower() == ".ply":
        lines, header_end = _header(path, b"end_header")
        if not lines or lines[0].strip() != "ply":
            raise InputError(f"{path}: not a PLY file (no 'ply' magic)")
        fmt = next((line.split()[1] for line in lines if line.startswith("format ")), "ascii")
        # Bytes of the binary elements, in order; stop at list properties (faces), whose size varies.
        expected, element_count, element_bytes = 0, 0, 0
        for line in lines:
            words = line.split()
            if words[:1] == ["element"]:
                expected += element_count * element_bytes
                element_count, element_bytes = int(words[2]), 0
            elif words[:1] == ["property"]:
                if words[1] == "list":
                    element_bytes = 0
                    element_count = 0
                    break
                element_bytes += PLY_TYPE_BYTES.get(words[1], 0)
        expected += element_count * element_bytes
        if fmt.startswith("binary") and size < header_end + expected:
            raise InputError(f"{path}: truncated PLY: {size} bytes, the header needs {header_end + expected}")
    elif path.suffix.lower() == ".pcd":
        lines, header_end = _header(path, b"DATA")
        fields = {line.split()[0]: line.split()[1:] for line in lines if line.split()}
        try:
            points = int(fields.get("POINTS", fields.get("WIDTH", ["0"]))[0])
            sizes = [int(v) for v in fields["SIZE"]]
            counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
        except (KeyError, ValueError):
            raise InputError(f"{path}: PCD header without POINTS/SIZE") from None
        if fields["DATA"][0] == "binary" and size < header_end + points * sum(s * c for s, c in zip(sizes, counts)):
            raise InputError(f"{path}: truncated PCD: {size} bytes for {points} points")


def read_point_file(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(points N x 3 float32, intensity N float32 or None)`` of a PLY or PCD file, via Open3D."""
    from dynfilter.api import load_open3d

    o3d = load_open3d()

    path = readable_file(path, "point file")
    check_point_file(path)
    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        raise InputError(f"{path}: Open3D read no points (a PLY/PCD with x y z expected)")
    points = np.ascontiguousarray(cloud.point.positions.numpy(), dtype=np.float32).reshape(-1, 3)
    intensity = None
    if "intensity" in cloud.point:
        intensity = np.ascontiguousarray(cloud.point.intensity.numpy(), dtype=np.float32).reshape(-1)
    valid = np.all(np.isfinite(points), axis=1)
    if not valid.all():
        points = points[valid]
        intensity = None if intensity is None else intensity[valid]
    return points, intensity


def read_folder_calibration(path: Path) -> dict:
    """The ``[camera]`` table of a calibration TOML or JSON file, checked."""
    path = Path(path)
    try:
        text = read_text(path, "calibration file", CALIBRATION_EXPECTED)
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: cannot parse the calibration ({error})") from error
    camera = data.get("camera", data)
    intrinsics = camera.get("intrinsics")
    if not isinstance(intrinsics, list) or len(intrinsics) != 4:
        raise InputError(f"{path}: [camera] intrinsics must be [fx, fy, cx, cy], got {intrinsics!r}")
    values = camera.get("T_camera_lidar")
    if not isinstance(values, list) or len(values) != 16:
        raise InputError(
            f"{path}: [camera] T_camera_lidar must be 16 numbers (row-major 4 x 4), got "
            f"{len(values) if isinstance(values, list) else values!r}"
        )
    try:
        transform = as_transform(np.asarray(values, dtype=np.float64).reshape(4, 4))
    except ValueError as error:
        raise InputError(f"{path}: [camera] T_camera_lidar: {error}") from None
    return {
        "name": str(camera.get("name", "front")),
        "intrinsics": [float(v) for v in intrinsics],
        "T_camera_lidar": transform,
        "depth_scale": float(camera.get("depth_scale", 0.001)),
    }


def _scan_folder(root: Path) -> Path | None:
    for folder in (root / "scans", root):
        if folder.is_dir() and any(p.suffix.lower() in POINT_SUFFIXES for p in folder.iterdir()):
            return folder
    return None


def _natural_key(path: Path):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.stem)]


@dataclass(frozen=True)
class FolderParams:
    path: Path = option(None, "the folder (point files in it or in scans/)", required=True, must_exist=True)
    calibration: Path | None = option(
        None, "calibration TOML/JSON (default: calibration.toml/.json in the folder)", must_exist=True
    )
    frame_period: float = option(0.1, "seconds between frames when there is no times.txt", min=0.0)


class FolderSensor(RecordedFrames):
    """Frames from a folder of PLY/PCD files (a :class:`~dynfilter.providers.RecordedSensor`)."""

    def __init__(self, params: FolderParams):
        path, calibration, frame_period = params.path, params.calibration, params.frame_period
        self.root = Path(path)
        folder = _scan_folder(self.root)
        if folder is None:
            raise InputError(f"{self.root}: no .ply or .pcd files (here or in scans/)")
        self.scan_paths = sorted((p for p in folder.iterdir() if p.suffix.lower() in POINT_SUFFIXES), key=_natural_key)
        stems = [p.stem for p in self.scan_paths]
        self.image_paths = self._matching(self.root / "images", stems, "image")
        self.depth_paths = self._matching(self.root / "depth", stems, "depth image")
        if self.depth_paths is not None and self.image_paths is None:
            raise InputError(f"{self.root / 'depth'}: depth images need their colour images in images/")
        self.camera = None
        if self.image_paths is not None:
            calibration = (
                Path(calibration)
                if calibration not in (None, "")
                else next(
                    (
                        p
                        for p in (self.root / "calibration.toml", self.root / "calibration.json")
                        if present_file(p, CALIBRATION_EXPECTED)
                    ),
                    None,
                )
            )
            if calibration is None:
                raise InputError(
                    f"{self.root}: images/ needs a calibration.toml or calibration.json "
                    f"([camera] intrinsics and T_camera_lidar)"
                )
            self.camera = read_folder_calibration(calibration)
        times_path = self.root / "times.txt"
        if present_file(times_path, TIMES_EXPECTED):
            try:
                self.times = np.array([float(v) for v in read_text(times_path, "times file", TIMES_EXPECTED).split()])
            except ValueError:
                raise InputError(f"{times_path}: expected {TIMES_EXPECTED}") from None
            if len(self.times) != len(self.scan_paths):
                raise InputError(f"{times_path}: {len(self.times)} timestamps for {len(self.scan_paths)} scans")
        else:
            self.times = np.arange(len(self.scan_paths)) * float(frame_period)

    def _matching(self, folder: Path, stems: list[str], what: str) -> list[Path] | None:
        if present_folder(folder, f"one {what} per scan") is None:  # (present but unusable: an error)
            return None
        files = {p.stem: p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
        missing = [stem for stem in stems if stem not in files]
        if missing or len(files) != len(stems):
            raise InputError(
                f"{folder}: {len(files)} {what}s for {len(stems)} scans"
                f"{' (missing ' + ', '.join(missing[:5]) + ')' if missing else ''}; "
                f"expected one per scan with the same name"
            )
        return [files[stem] for stem in stems]

    def __len__(self) -> int:
        return len(self.scan_paths)

    @frame_reader
    def read(self, index: int) -> Frame:
        """Frame ``index``; CorruptFrame when its point file, image or depth image cannot be used."""
        points, intensity = read_point_file(self.scan_paths[index])
        frame = Frame(index=index, timestamp=float(self.times[index]), points=points, intensity=intensity)
        if self.image_paths is not None:
            bgr = cv2.imread(str(readable_file(self.image_paths[index], "image")), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InputError(f"{self.image_paths[index]}: cannot read the image")
            height, width = bgr.shape[:2]
            depth = None
            if self.depth_paths is not None:
                raw = cv2.imread(str(readable_file(self.depth_paths[index], "depth image")), cv2.IMREAD_UNCHANGED)
                if raw is None or raw.dtype != np.uint16 or raw.shape != (height, width):
                    raise InputError(f"{self.depth_paths[index]}: expected a 16-bit PNG of {width}x{height}")
                depth = raw.astype(np.float32) * np.float32(self.camera["depth_scale"])
            fx, fy, cx, cy = self.camera["intrinsics"]
            frame.cameras.append(
                CameraView(
                    name=self.camera["name"],
                    image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                    intrinsics=CameraIntrinsics(width, height, fx, fy, cx, cy),
                    T_camera_lidar=self.camera["T_camera_lidar"].copy(),
                    timestamp=frame.timestamp,
                    depth=depth,
                )
            )
        return frame


def open_folder_path(path: Path) -> dict | None:
    """``{"path": ...}`` for a folder of PLY/PCD files (here or in scans/), otherwise None."""
    path = Path(path)
    return {"path": str(path)} if path.is_dir() and _scan_folder(path) is not None else None


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "a folder of PLY/PCD scans (Open3D), optional images/ and depth/, calibration.toml or .json"


@hookimpl
def dynfilter_providers():
    """The sensor ``folder``: its factory, description and options."""
    return [Provider("sensor", "folder", FolderSensor, DESCRIPTION, FolderParams, open_path=open_folder_path)]
