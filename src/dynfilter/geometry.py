"""Geometry conventions, written once.

Frames
    LiDAR:  x forward, y left, z up (REP-103).
    Camera: x right, y down, z forward (the optical frame, OpenCV's pinhole model).
    Map:    the LiDAR frame of frame 0. Every pose and map point is in it.

Transforms
    ``T_a_b`` is a 4x4 float64 homogeneous matrix that maps points expressed in
    frame ``b`` into frame ``a``: ``p_a = T_a_b @ p_b``. Chains read right to left:
    ``T_a_c = T_a_b @ T_b_c``. A pose of the LiDAR in the map is ``T_map_lidar``.

Arrays
    Points are N x 3 float32; poses and transforms 4 x 4 float64; images H x W x 3
    uint8 RGB; depth images H x W float32 in metres along the optical axis (0 = no
    return).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "as_points",
    "as_transform",
    "invert",
    "make_transform",
    "transform_points",
    "pose_to_tum",
    "tum_to_pose",
    "rotation_angle_deg",
    "yaw_transform",
]


def as_points(points) -> np.ndarray:
    """Return ``points`` as a contiguous N x 3 float32 array, or raise ValueError."""
    array = np.ascontiguousarray(points, dtype=np.float32)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"expected points of shape N x 3, got {array.shape}")
    return array


def as_transform(matrix) -> np.ndarray:
    """Return ``matrix`` as a 4 x 4 float64 homogeneous transform, or raise ValueError."""
    array = np.asarray(matrix, dtype=np.float64)
    if array.shape == (3, 4):
        array = np.vstack([array, [0.0, 0.0, 0.0, 1.0]])
    if array.shape != (4, 4):
        raise ValueError(f"expected a 4 x 4 (or 3 x 4) transform, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError("transform has non-finite entries")
    return array


def make_transform(rotation=None, translation=None) -> np.ndarray:
    """Build a 4 x 4 transform from a 3 x 3 rotation matrix and a translation 3-vector."""
    transform = np.eye(4)
    if rotation is not None:
        transform[:3, :3] = rotation
    if translation is not None:
        transform[:3, 3] = translation
    return transform


def yaw_transform(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """A planar pose: translation (x, y, z) and a rotation of ``yaw`` radians about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return make_transform([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], [x, y, z])


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, without a general matrix inverse)."""
    rotation = transform[:3, :3]
    inverse = np.eye(4)
    inverse[:3, :3] = rotation.T
    inverse[:3, 3] = -rotation.T @ transform[:3, 3]
    return inverse


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T_a_b`` to N x 3 points in frame b; returns float32 points in frame a."""
    points = np.asarray(points)
    rotated = points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
    return rotated.astype(np.float32)


def rotation_angle_deg(transform: np.ndarray) -> float:
    """The angle of the rotation part of ``transform``, in degrees."""
    cos_angle = (np.trace(transform[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos_angle, -1.0, 1.0))))


def pose_to_tum(pose: np.ndarray) -> np.ndarray:
    """A pose as the TUM tuple ``tx ty tz qx qy qz qw``."""
    quaternion = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x y z w
    return np.concatenate([pose[:3, 3], quaternion])


def tum_to_pose(values) -> np.ndarray:
    """A TUM tuple ``tx ty tz qx qy qz qw`` as a 4 x 4 pose."""
    values = np.asarray(values, dtype=np.float64)
    return make_transform(Rotation.from_quat(values[3:7]).as_matrix(), values[:3])
