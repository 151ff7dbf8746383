"""The ``[output.scans]`` table: every frame's scan written out, people removed or flagged.

Declared once here, validated by :mod:`dynfilter.config` like ``[output]`` and ``[rerun]``.
"""

from __future__ import annotations

from pathlib import Path

from ..providers import Option
from .choices import FORMATS, MODES, STORAGES

__all__ = ["SCANS_OPTIONS", "SCANS_TABLE"]

SCANS_TABLE = "output.scans"

SCANS_OPTIONS = (
    Option("format", str, "auto", "what to write: a ROS bag, a KITTI-style folder, or PLY/PCD files", choices=FORMATS),
    Option(
        "path",
        Path,
        None,
        "where: a bag (ROS 1: a .bag file; ROS 2: a bag folder) or a folder (default: scans, scans.bag for "
        "ROS 1, in the run folder)",
    ),
    Option(
        "mode",
        str,
        "drop",
        "drop the removed points, or keep every point and flag the removed ones (a 'dynamic' field; "
        "SemanticKITTI labels/NNNNNN.label beside KITTI scans)",
        choices=MODES,
    ),
    Option("storage", str, "auto", "the bag's storage (format = rosbag)", choices=STORAGES),
    Option("lidar_topic", str, "/points", "PointCloud2 topic of the bag written from a non-bag input"),
    Option("frame_id", str, "lidar", "frame id of the scans in a bag written from a non-bag input"),
    Option(
        "images",
        bool,
        False,
        "a bag written from a non-bag input also gets each camera's Image and CameraInfo",
    ),
    Option("poses", bool, True, "KITTI folder: write dynfilter's estimated poses as poses.txt (KITTI convention)"),
)
