import numpy as np

from dynfilter.projection import depth_to_points, project_points
from dynfilter.types import CameraIntrinsics

# LiDAR (x fwd, y left, z up) -> camera optical (x right, y down, z fwd)
T_CAMERA_LIDAR = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=float)


def test_point_ahead_projects_to_the_principal_point():
    intrinsics = CameraIntrinsics.from_fov(640, 480, 70.0)
    projection = project_points(np.array([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]], np.float32), T_CAMERA_LIDAR, intrinsics)
    assert projection.in_image.tolist() == [True, False]
    assert np.allclose(projection.uv[0], [intrinsics.cx + 0.5, intrinsics.cy + 0.5])
    assert projection.depth[0] == 5.0


def test_left_and_up_map_to_image_left_and_top():
    intrinsics = CameraIntrinsics.from_fov(640, 480, 70.0)
    projection = project_points(np.array([[5.0, 1.0, 1.0]], np.float32), T_CAMERA_LIDAR, intrinsics)
    u, v = projection.uv[0]
    assert u < intrinsics.cx and v < intrinsics.cy


def test_depth_back_projection_inverts_projection():
    intrinsics = CameraIntrinsics.from_fov(64, 48, 70.0)
    depth = np.full((48, 64), 3.0, np.float32)
    depth[0, 0] = 0.0  # no return
    points, pixels = depth_to_points(depth, intrinsics)
    assert len(points) == 64 * 48 - 1
    projection = project_points(points @ T_CAMERA_LIDAR[:3, :3], T_CAMERA_LIDAR, intrinsics)
    assert np.array_equal(projection.pixels, pixels)
