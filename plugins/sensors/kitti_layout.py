"""Where a KITTI-style folder keeps its parts: the odometry, object, tracking and raw layouts.

:func:`find_layout` finds the scans, images, depth, calibration, labels, poses and
timestamps of one of them; :func:`read_raw_calibration` reads the raw layout's
``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` pair.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynfilter.api import InputError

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


def _optional_dir(path: Path) -> Path | None:
    """``path`` if it is a folder, None if nothing is there; an InputError if it is there but unusable."""
    if path.is_dir():
        return path
    if os.path.lexists(path):  # a file of that name, a broken link: present, never silently ignored
        raise InputError(
            f"{path}: exists but is not a readable folder ({_what_is(path)}); expected a folder "
            f"of one file per scan, or nothing at that name"
        )
    return None


def _optional_file(path: Path) -> Path | None:
    """``path`` if it is a file, None if nothing is there; an InputError if it is there but unusable."""
    if path.is_file():
        return path
    if os.path.lexists(path):
        raise InputError(
            f"{path}: exists but is not a readable file ({_what_is(path)}); expected a text file, "
            f"or nothing at that name"
        )
    return None


def _what_is(path: Path) -> str:
    if path.is_symlink() and not path.exists():
        return f"a broken symbolic link to {os.readlink(path)}"
    return "a folder" if path.is_dir() else "a file" if path.is_file() else "not a file or folder"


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
            images=_optional_dir(root / "image_02" / sequence),
            depth=_optional_dir(root / "depth_02" / sequence),
            labels=None,
            calib_file=_optional_file(root / "calib" / f"{sequence}.txt"),
            calib_folder=None,
            times=_optional_file(root / "times" / f"{sequence}.txt"),
            raw_timestamps=None,
            poses=_optional_file(root / "poses" / f"{sequence}.txt"),
            odometry=_optional_file(root / "odometry" / f"{sequence}.txt"),
            style="tracking",
            tracking_labels=_optional_file(root / "label_02" / f"{sequence}.txt"),
        )
    if (root / "velodyne").is_dir():
        return KittiLayout(
            root=root,
            scans=root / "velodyne",
            images=_optional_dir(root / "image_2"),
            depth=_optional_dir(root / "depth_2"),
            labels=_optional_dir(root / "label_2"),
            calib_file=_optional_file(root / "calib.txt"),
            calib_folder=_optional_dir(root / "calib"),
            times=_optional_file(root / "times.txt"),
            raw_timestamps=None,
            poses=_optional_file(root / "poses.txt"),
            odometry=_optional_file(root / "odometry.txt"),
            style="object",
        )
    if (root / "velodyne_points" / "data").is_dir():
        return KittiLayout(
            root=root,
            scans=root / "velodyne_points" / "data",
            images=_optional_dir(root / "image_02" / "data"),
            depth=_optional_dir(root / "depth_02" / "data"),
            labels=None,
            calib_file=_optional_file(root / "calib.txt"),
            calib_folder=None,
            times=_optional_file(root / "times.txt"),
            raw_timestamps=_optional_file(root / "velodyne_points" / "timestamps.txt"),
            poses=_optional_file(root / "poses.txt"),
            odometry=_optional_file(root / "odometry.txt"),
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
