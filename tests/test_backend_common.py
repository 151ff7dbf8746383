"""What the built-in backends share (plugins/backends/_common.py): bounded map, deskewing, height band."""

import numpy as np
import pytest

from backend_scenes import make_backend
from dynfilter.errors import UserError
from dynfilter.geometry import transform_points, yaw_transform
from dynfilter.pointcloud import voxel_downsample_indices
from dynfilter_backends._common import (AccumulatedMap, check_height_band, deskew, in_height_band,
                                        sweep_motion)


def test_map_is_bounded_by_the_volume_however_many_scans():
    rng = np.random.default_rng(0)
    scan = rng.uniform(-5, 5, (5000, 3)).astype(np.float32)
    once = AccumulatedMap(0.05)
    once.add(scan, np.eye(4))
    still = AccumulatedMap(0.05, flush_points=20_000)
    for _ in range(300):  # a robot standing still: the map does not grow
        still.add(scan, np.eye(4))
    assert len(still) == len(once)
    noisy = AccumulatedMap(0.05, flush_points=20_000)
    sizes = []
    for k in range(300):  # with range noise, only voxels the noise reaches are added
        noisy.add(scan + rng.normal(0, 0.002, scan.shape).astype(np.float32), np.eye(4))
        if k in (149, 299):
            sizes.append(len(noisy))
    assert sizes[1] < 1.05 * sizes[0]
    points = noisy.points()
    assert len(voxel_downsample_indices(points, 0.05)) == len(points)


def test_map_max_points_keeps_the_nearest():
    built = AccumulatedMap(0.05, max_points=1000)
    rng = np.random.default_rng(1)
    for x in range(20):
        pose = yaw_transform(float(x), 0.0, 0.0)
        built.add(rng.uniform(-1, 1, (2000, 3)).astype(np.float32), pose)
    points = built.points()
    assert len(points) == 1000
    assert points[:, 0].min() > 10.0  # the robot ended at x = 19


def test_deskew_undoes_a_uniform_motion():
    rng = np.random.default_rng(2)
    world = rng.uniform(-10, 10, (1000, 3))
    times = np.linspace(-0.05, 0.05, len(world))
    motion = yaw_transform(0.3, 0.05, 0.2)  # during the 0.1 s sweep
    # Each point seen from the pose at its time: T_0_t = motion ** (t / 0.1).
    from scipy.spatial.transform import Rotation
    skewed = []
    for point, t in zip(world, times):
        f = t / 0.1
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec([0, 0, 0.2 * f]).as_matrix()
        pose[:3, 3] = motion[:3, 3] * f
        skewed.append(transform_points(np.linalg.inv(pose), point[None])[0])
    restored = deskew(np.array(skewed, np.float32), times, motion)
    np.testing.assert_allclose(restored, world, atol=1e-4)


def test_sweep_motion_refuses_steps_no_sweep_can_hold():
    times = np.linspace(-0.05, 0.05, 100)
    walking = yaw_transform(0.05, 0.0, 0.01)
    assert sweep_motion(walking, times, 3.0, 180.0) is walking
    stop_and_go = yaw_transform(4.5, 0.0, 0.0)  # 45 m/s over one sweep
    assert sweep_motion(stop_and_go, times, 3.0, 180.0) is None
    assert sweep_motion(yaw_transform(0, 0, 0.5), times, 3.0, 180.0) is None  # 286 deg/s
    assert sweep_motion(walking, None, 3.0, 180.0) is None


@pytest.mark.parametrize("backend", ["kiss-icp", "simple-icp"])
@pytest.mark.parametrize("band", [[1.0, 0.5], [0.0], [-1.0, 0.0, 1.0], [float("nan"), 1.0]])
def test_a_malformed_height_band_names_the_option(backend, band):
    with pytest.raises(UserError, match=r"registration_z_range = .*expected \[low, high\]"):
        make_backend(backend, registration_z_range=band)


def test_height_band_keeps_only_the_band():
    points = np.array([[0, 0, -1.0], [0, 0, 0.0], [0, 0, 1.4], [0, 0, 2.0]], dtype=np.float32)
    assert np.array_equal(in_height_band(points, check_height_band([-0.8, 1.5], "test")), points[1:3])
    assert in_height_band(points, check_height_band([], "test")) is points
