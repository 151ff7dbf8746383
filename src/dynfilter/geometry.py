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
    "RIGID_TOLERANCE",
    "rigidity_error",
    "rigid_transform",
    "native_points",
    "invert",
    "make_transform",
    "transform_points",
    "pose_to_tum",
    "tum_to_pose",
    "rotation_angle_deg",
    "yaw_transform",
    "T_LIDAR_CAMERA_AXES",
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


#: How far from a rotation the 3 x 3 part of a transform may be (max |R^T R - I|, and
#: |det R - 1|) to count as one with rounding error: KITTI pose text at 6 significant
#: digits is off by about 1e-6 (composed through ``Tr``), quaternions normalised to
#: 1e-6 by about 2e-6; a 0.1 % scale error is 2e-3 and is not a rotation any more.
RIGID_TOLERANCE = 1e-3


def rigidity_error(matrix: np.ndarray) -> float:
    """How far the 3 x 3 part of ``matrix`` is from a rotation: max of |R^T R - I| and |det R - 1|."""
    rotation = np.asarray(matrix, dtype=np.float64)[:3, :3]
    orthogonality = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    return max(orthogonality, abs(float(np.linalg.det(rotation)) - 1.0))


def rigid_transform(matrix, tolerance: float = RIGID_TOLERANCE) -> np.ndarray:
    """``matrix`` as an exactly rigid, contiguous 4 x 4 float64 transform, or ValueError.

    Native libraries check rotations far more strictly than any file or message
    carries them (Sophus, in KISS-ICP and GenZ-ICP, aborts the process when
    ``R R^T`` is off the identity by more than 1e-10). A rotation within
    ``tolerance`` (:data:`RIGID_TOLERANCE`) is re-orthonormalised to the nearest
    rotation (SVD, det +1) and the bottom row set to 0 0 0 1; one farther off (a
    scale, a shear, a reflection) is refused, since fixing it would hide an input
    error. Non-finite entries are refused too.
    """
    array = as_transform(matrix)
    bottom = np.abs(array[3] - [0.0, 0.0, 0.0, 1.0]).max()
    error = rigidity_error(array)
    if error > tolerance or bottom > tolerance:
        what = (
            f"its bottom row is {array[3].tolist()}, expected [0, 0, 0, 1]"
            if bottom > tolerance
            else f"its rotation part is {error:.3g} from a rotation (max |R^T R - I|, |det R - 1|; "
            f"at most {tolerance:g} is rounding)"
        )
        raise ValueError(f"not a rigid transform: {what}")
    u, _, vt = np.linalg.svd(array[:3, :3])
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:  # unreachable within tolerance, kept for safety
        rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    rigid = np.eye(4)
    rigid[:3, :3] = rotation
    rigid[:3, 3] = array[:3, 3]
    return rigid


def native_points(points, dtype=np.float64) -> np.ndarray:
    """N x 3 points as a C-contiguous array of ``dtype`` (what native libraries take), finite only."""
    array = np.ascontiguousarray(np.asarray(points, dtype=dtype).reshape(-1, 3))
    finite = np.isfinite(array).all(axis=1)
    return array if finite.all() else np.ascontiguousarray(array[finite])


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
    rotated = points.astype(np.float64) @ transform[:3, :3].T
    for axis in range(3):  # (the translation column by column: adding a row to N x 3 rows costs twice as much)
        rotated[:, axis] += transform[axis, 3]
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


#: A camera's optical axes (x right, y down, z forward) to the LiDAR axis convention (x forward,
#: y left, z up): what a depth camera used as the "LiDAR" (L515, TUM RGB-D) rotates its points by.
T_LIDAR_CAMERA_AXES = make_transform(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
