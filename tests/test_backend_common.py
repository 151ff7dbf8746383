"""What the built-in backends share (plugins/backends/_common.py): bounded map, deskewing, height band,
the planar constraint and the target-update gate."""

import numpy as np
import pytest
from backend_scenes import ate_rmse, make_backend, run_backend_on_sim, simulated_frames
from scipy.spatial.transform import Rotation

from dynfilter.errors import UserError
from dynfilter.geometry import invert, make_transform, transform_points, yaw_transform
from dynfilter.pointcloud import voxel_downsample_indices
from dynfilter_backends._common import (
    AccumulatedMap,
    TargetUpdateGate,
    check_height_band,
    deskew,
    in_height_band,
    planar_pose,
    sweep_motion,
)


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
    with pytest.raises(UserError, match=r"registration_z_range.*expected (\[low, high\]|a finite number)"):
        make_backend(backend, registration_z_range=band)


def test_height_band_keeps_only_the_band():
    points = np.array([[0, 0, -1.0], [0, 0, 0.0], [0, 0, 1.4], [0, 0, 2.0]], dtype=np.float32)
    assert np.array_equal(in_height_band(points, check_height_band([-0.8, 1.5], "test")), points[1:3])
    assert in_height_band(points, check_height_band([], "test")) is points


def test_planar_pose_keeps_only_the_in_plane_correction():
    predicted = yaw_transform(2.0, 0.5, 0.3)
    # Scan matching moved the pose 4 cm forward, 1 cm left, 0.5 deg of yaw -- and 3 cm up
    # with 0.4 deg of pitch and 0.2 deg of roll, which a robot on one floor cannot do.
    tilt = Rotation.from_euler("ZYX", [0.5, 0.4, 0.2], degrees=True).as_matrix()
    estimated = predicted @ make_transform(tilt, [0.04, 0.01, 0.03])
    flat = planar_pose(predicted, estimated)
    correction = invert(predicted) @ flat
    np.testing.assert_allclose(correction[:2, 3], [0.04, 0.01], atol=1e-12)
    assert correction[2, 3] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(correction[:3, 2], [0, 0, 1], atol=1e-12)  # still level
    yaw = np.degrees(np.arctan2(correction[1, 0], correction[0, 0]))
    assert yaw == pytest.approx(0.5, abs=0.01)
    # An in-plane estimate passes unchanged.
    np.testing.assert_allclose(
        planar_pose(predicted, yaw_transform(2.1, 0.4, 0.35)), yaw_transform(2.1, 0.4, 0.35), atol=1e-12
    )


def gate_decisions(gate: TargetUpdateGate, poses) -> list[bool]:
    decisions = []
    for pose in poses:
        decisions.append(gate.due(pose))
        if decisions[-1]:
            gate.take(pose)
    return decisions


def test_target_update_gate_takes_a_scan_per_distance_or_turn():
    forward = [yaw_transform(0.1 * k, 0.0, 0.0) for k in range(12)]
    assert gate_decisions(TargetUpdateGate(0.5, 10.0), forward) == [True] + ([False] * 4 + [True]) * 2 + [False]
    turning = [yaw_transform(0, 0, np.radians(4 * k)) for k in range(4)]
    assert gate_decisions(TargetUpdateGate(0.5, 10.0), turning) == [True, False, False, True]
    assert all(gate_decisions(TargetUpdateGate(0.0, 0.0), [np.eye(4)] * 5))


SCAN_MATCHERS = ["simple-icp", "kiss-icp", "open3d", "small-gicp", "genz-icp"]


@pytest.mark.parametrize("backend", SCAN_MATCHERS)
def test_planar_backends_stay_on_the_floor(backend):
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    free = run_backend_on_sim(make_backend(backend), frames)
    planar = run_backend_on_sim(make_backend(backend, planar=True), frames)
    # The wheel odometry is planar, so with the constraint the LiDAR stays at its height and level.
    assert max(abs(p[2, 3] - t[2, 3]) for p, t in zip(planar, truth)) < 1e-9
    assert max(np.linalg.norm(p[:3, 2] - [0, 0, 1]) for p in planar) < 1e-9
    # ... which scan matching alone does not quite do (measured 0.5 to 5 cm, 0.2 to 0.5 deg of tilt;
    # simple-icp with its floor-and-ceiling-free height band 2.2 mm).
    assert max(abs(p[2, 3] - t[2, 3]) for p, t in zip(free, truth)) > 0.001
    # And x, y, yaw are still scan matched: the planar ATE is no worse than 1.5 x the free one
    # (measured: lower for every backend; genz-icp 0.012 -> 0.008 m).
    assert ate_rmse(planar, truth) < 1.5 * ate_rmse(free, truth) + 0.005


@pytest.mark.parametrize("name", ["kiss-icp", "genz-icp", "open3d", "small-gicp"])
def test_a_minimum_range_beyond_the_maximum_is_refused(name):
    """min_range 50 with max_range 10 dropped every point: an empty map, exit 0, no word."""
    from dynfilter.config import build_provider

    with pytest.raises(UserError, match=rf"backend '{name}': min_range = 50 m is not below max_range = 10 m"):
        build_provider("backend", name, min_range=50.0, max_range=10.0)
    build_provider("backend", name, min_range=0.5, max_range=10.0)
