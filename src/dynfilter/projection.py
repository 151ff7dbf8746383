"""Camera models: LiDAR points into images, depth images into points.

Pinhole model of :class:`~dynfilter.types.CameraIntrinsics` on rectified images;
frame conventions as in :mod:`dynfilter.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import transform_points
from .types import CameraIntrinsics, CameraView

__all__ = ["Projection", "project_points", "depth_to_points", "in_view_mask"]


@dataclass
class Projection:
    """LiDAR points projected into one camera.

    ``uv`` N x 2 float32 pixel-edge coordinates (x right, y down; pixel c spans
    [c, c+1), as boxes do), ``depth`` N float32 metres along the optical axis,
    ``in_image`` N bool: in front of the camera and inside the image bounds.
    ``pixels`` N x 2 int32 (column, row), valid where ``in_image``.
    """

    uv: np.ndarray
    depth: np.ndarray
    in_image: np.ndarray

    @property
    def pixels(self) -> np.ndarray:
        return np.floor(self.uv).astype(np.int32)


def project_points(
    points_lidar: np.ndarray, T_camera_lidar: np.ndarray, intrinsics: CameraIntrinsics, min_depth: float = 0.05
) -> Projection:
    """Project N x 3 LiDAR points into the image of a camera."""
    points_camera = transform_points(T_camera_lidar, points_lidar)
    depth = points_camera[:, 2]
    in_front = depth > min_depth
    safe_depth = np.where(in_front, depth, 1.0)
    with np.errstate(over="ignore", invalid="ignore"):  # a point at 1e38 m is simply not in the image
        u = intrinsics.fx * points_camera[:, 0] / safe_depth + intrinsics.cx
        v = intrinsics.fy * points_camera[:, 1] / safe_depth + intrinsics.cy
    # OpenCV puts the centre of pixel c at u = c; boxes (x1, y1, x2, y2) use pixel edges,
    # where pixel c spans [c, c + 1). Shift by half a pixel into edge coordinates.
    u = u + 0.5
    v = v + 0.5
    in_image = in_front & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    uv = np.empty((len(u), 2), dtype=np.float32)  # (column by column: cheaper than stacking, then casting)
    uv[:, 0], uv[:, 1] = u, v
    return Projection(uv, depth.astype(np.float32), in_image)


def in_view_mask(points_lidar: np.ndarray, cameras: list[CameraView]) -> np.ndarray:
    """N bool: the LiDAR point projects into the image of at least one camera."""
    mask = np.zeros(len(points_lidar), dtype=bool)
    for view in cameras:
        mask |= project_points(points_lidar, view.T_camera_lidar, view.intrinsics).in_image
    return mask


def depth_to_points(
    depth: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image (metres along the optical axis) into camera-frame points.

    Returns ``(points, pixels)``: M x 3 float32 points of the valid (depth > 0,
    finite, inside ``mask`` when given) pixels, and their M x 2 int32 (column, row).
    """
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols].astype(np.float32)
    # The centre of pixel (c, r) is at (c, r) in OpenCV's pinhole coordinates.
    x = (cols - intrinsics.cx) * z / intrinsics.fx
    y = (rows - intrinsics.cy) * z / intrinsics.fy
    points = np.stack([x, y, z], axis=1).astype(np.float32)
    return points, np.stack([cols, rows], axis=1).astype(np.int32)
