import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dynfilter.geometry import (
    as_transform,
    invert,
    pose_to_tum,
    rotation_angle_deg,
    transform_points,
    tum_to_pose,
    yaw_transform,
)

angles = st.floats(-np.pi, np.pi, allow_nan=False)
coords = st.floats(-100, 100, allow_nan=False)


@given(angles, angles, angles, coords, coords, coords)
def test_invert_and_tum_round_trip(a, b, c, x, y, z):
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [a, b, c]).as_matrix()
    pose[:3, 3] = [x, y, z]
    assert np.allclose(invert(pose) @ pose, np.eye(4), atol=1e-9)
    assert np.allclose(tum_to_pose(pose_to_tum(pose)), pose, atol=1e-9)


def test_transform_convention_maps_b_into_a():
    T_a_b = yaw_transform(1.0, 2.0, np.pi / 2)
    point_b = np.array([[1.0, 0.0, 0.0]], dtype=np.float32)
    assert np.allclose(transform_points(T_a_b, point_b), [[1.0, 3.0, 0.0]], atol=1e-6)
    assert transform_points(T_a_b, point_b).dtype == np.float32


def test_rotation_angle_and_shapes():
    assert abs(rotation_angle_deg(yaw_transform(0, 0, np.radians(30))) - 30.0) < 1e-9
    assert as_transform(np.eye(4)[:3]).shape == (4, 4)
