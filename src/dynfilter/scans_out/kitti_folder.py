"""A KITTI-style odometry folder of the filtered scans.

``velodyne/NNNNNN.bin`` (float32 x y z intensity per point, NNNNNN the frame's index),
``times.txt`` (the frame's timestamp, s, one line per scan), ``calib.txt`` (``P0``-``P3``
the first camera's intrinsics, ``Tr`` its ``T_camera_lidar``; identity ``Tr`` and unit
focal lengths without a camera), ``poses.txt`` (dynfilter's estimated poses, the KITTI
odometry convention: camera 0 of frame i in camera 0 of frame 0, 12 numbers a line; KITTI
readers take them for ground truth), and in flag mode ``labels/NNNNNN.label``
(SemanticKITTI, :mod:`.labels`). Readable by dynfilter's ``kitti`` sensor and by KISS-ICP
(``kiss_icp_pipeline FOLDER/velodyne``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import invert
from ..outputs import atomic_path, frame_key
from ..types import FrameResult
from .columns import FLAG, scan_columns
from .folders import AppendedLines, claim_folder
from .labels import point_labels

__all__ = ["KittiFolderWriter", "KITTI_NAMES"]

SCANS, LABELS = "velodyne", "labels"
#: Everything the writer writes in its folder (the rest of the folder is never touched).
KITTI_NAMES = [SCANS, LABELS, "times.txt", "poses.txt", "calib.txt"]


class KittiFolderWriter:
    def __init__(self, path: Path, *, mode: str, poses: bool, resuming: bool, overwrite: bool):
        self.path, self.mode = Path(path), mode
        claim_folder(self.path, KITTI_NAMES, resuming=resuming, overwrite=overwrite)
        (self.path / SCANS).mkdir(exist_ok=True)
        if mode == FLAG:
            (self.path / LABELS).mkdir(exist_ok=True)
        self.times = AppendedLines(self.path / "times.txt")
        self.poses = AppendedLines(self.path / "poses.txt") if poses else None
        self.T_cam0_lidar: np.ndarray | None = None

    def write(self, result: FrameResult) -> None:
        frame = result.frame
        if self.T_cam0_lidar is None:
            self._write_calibration(result)
        scan = scan_columns(result, self.mode)
        columns = scan.columns
        intensity = columns.get("intensity", np.zeros(len(scan.rows), dtype=np.float32))
        records = np.stack([columns["x"], columns["y"], columns["z"], intensity], axis=1).astype("<f4")
        key = frame_key(frame.index)
        with atomic_path(self.path / SCANS / f"{key}.bin") as temporary:
            records.tofile(temporary)
        if self.mode == FLAG:
            with atomic_path(self.path / LABELS / f"{key}.label") as temporary:
                point_labels(len(frame.points), result.removal).astype("<u4").tofile(temporary)
        # The lists last: every scan they name is on disk, whole.
        self.times.add(f"{float(frame.timestamp):.9f}")
        if self.poses is not None:
            pose = self.T_cam0_lidar @ np.asarray(result.pose, dtype=np.float64) @ invert(self.T_cam0_lidar)
            self.poses.add(" ".join(f"{value:.9e}" for value in pose[:3].ravel()))

    def _write_calibration(self, result: FrameResult) -> None:
        cameras = result.frame.cameras
        projection = np.hstack([np.eye(3), np.zeros((3, 1))])
        self.T_cam0_lidar = np.eye(4)
        if cameras:
            projection = np.hstack([cameras[0].intrinsics.matrix, np.zeros((3, 1))])
            self.T_cam0_lidar = np.asarray(cameras[0].T_camera_lidar, dtype=np.float64)
        rows = [f"P{k}: " + " ".join(f"{v:.12e}" for v in projection.ravel()) for k in range(4)]
        rows.append("Tr: " + " ".join(f"{v:.12e}" for v in self.T_cam0_lidar[:3].ravel()))
        with atomic_path(self.path / "calib.txt") as temporary:
            temporary.write_text("\n".join(rows) + "\n", encoding="ascii")

    def flush(self) -> None:
        """Nothing to do: each frame's files are on disk, whole, once it is written."""

    def close(self) -> None:
        self.times.close()
        if self.poses is not None:
            self.poses.close()
