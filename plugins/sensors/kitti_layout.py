"""Where a KITTI-style folder keeps its parts: the odometry, object, tracking and raw layouts.

:func:`find_layout` finds the scans, images, depth, calibration, labels, poses and
timestamps of one of them; :func:`read_raw_calibration` reads the raw layout's
``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` pair.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynfilter.api import InputError, present_file, present_folder

from .kitti_formats import KittiCalibration, read_key_value_file

__all__ = ["KittiLayout", "find_layout", "read_raw_calibration"]


@dataclass(frozen=True)
class KittiLayout:
    """Where the parts of one KITTI folder are (None where a part is absent)."""

    root: Path
    scans: Path
    images: Path | None
    depth: Path | None
    labels: Path | None
    calib_file: Path | None
    calib_folder: Path | None
    times: Path | None
    raw_timestamps: Path | None
    poses: Path | None
    odometry: Path | None
    style: str  # "object", "raw" or "tracking"
    tracking_labels: Path | None = None


#: What an optional KITTI folder holds (its error message when something else is at its name).
PER_SCAN_FOLDER = "a folder of one file per scan"


def find_layout(root: Path, sequence: str = "") -> KittiLayout | None:
    """The layout of a KITTI folder, or None when ``root`` is not one (no scans folder).

    With ``sequence`` (e.g. ``"0016"``), the tracking layout: ``velodyne/SSSS/``,
    ``image_02/SSSS/``, ``calib/SSSS.txt``, ``label_02/SSSS.txt``.
    """
    root = Path(root)
    if sequence:
        if not (root / "velodyne" / sequence).is_dir():
            return None
        return KittiLayout(
            root=root,
            scans=root / "velodyne" / sequence,
            images=present_folder(root / "image_02" / sequence, PER_SCAN_FOLDER),
            depth=present_folder(root / "depth_02" / sequence, PER_SCAN_FOLDER),
            labels=None,
            calib_file=present_file(root / "calib" / f"{sequence}.txt"),
            calib_folder=None,
            times=present_file(root / "times" / f"{sequence}.txt"),
            raw_timestamps=None,
            poses=present_file(root / "poses" / f"{sequence}.txt"),
            odometry=present_file(root / "odometry" / f"{sequence}.txt"),
            style="tracking",
            tracking_labels=present_file(root / "label_02" / f"{sequence}.txt"),
        )
    if (root / "velodyne").is_dir():
        return KittiLayout(
            root=root,
            scans=root / "velodyne",
            images=present_folder(root / "image_2", PER_SCAN_FOLDER),
            depth=present_folder(root / "depth_2", PER_SCAN_FOLDER),
            labels=present_folder(root / "label_2", PER_SCAN_FOLDER),
            calib_file=present_file(root / "calib.txt"),
            calib_folder=present_folder(root / "calib", PER_SCAN_FOLDER),
            times=present_file(root / "times.txt"),
            raw_timestamps=None,
            poses=present_file(root / "poses.txt"),
            odometry=present_file(root / "odometry.txt"),
            style="object",
        )
    if (root / "velodyne_points" / "data").is_dir():
        return KittiLayout(
            root=root,
            scans=root / "velodyne_points" / "data",
            images=present_folder(root / "image_02" / "data", PER_SCAN_FOLDER),
            depth=present_folder(root / "depth_02" / "data", PER_SCAN_FOLDER),
            labels=None,
            calib_file=present_file(root / "calib.txt"),
            calib_folder=None,
            times=present_file(root / "times.txt"),
            raw_timestamps=present_file(root / "velodyne_points" / "timestamps.txt"),
            poses=present_file(root / "poses.txt"),
            odometry=present_file(root / "odometry.txt"),
            style="raw",
        )
    return None


def read_raw_calibration(root: Path) -> KittiCalibration | None:
    """The KITTI raw pair ``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` (here or one up)."""
    for folder in (root, root.parent):
        cam, velo = folder / "calib_cam_to_cam.txt", folder / "calib_velo_to_cam.txt"
        if cam.is_file() and velo.is_file():
            cam_values, velo_values = read_key_value_file(cam), read_key_value_file(velo)
            for key, values, size, source in (
                ("P_rect_02", cam_values, 12, cam),
                ("R_rect_00", cam_values, 9, cam),
                ("R", velo_values, 9, velo),
                ("T", velo_values, 3, velo),
            ):
                if key not in values or values[key].size != size:
                    raise InputError(f"{source}: calibration {key!r} missing or without {size} values")
            Tr = np.eye(4)
            Tr[:3, :3] = velo_values["R"].reshape(3, 3)
            Tr[:3, 3] = velo_values["T"]
            return KittiCalibration(
                cam_values["P_rect_02"].reshape(3, 4),
                cam_values["R_rect_00"].reshape(3, 3),
                Tr,
                source=f"{cam} + {velo}",
            )
    return None
