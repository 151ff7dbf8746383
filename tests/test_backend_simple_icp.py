"""Backend ``simple-icp``: the paper's ICP, scan to (key)scan, point to plane or point to point."""

import numpy as np
import pytest
from backend_scenes import (
    ate_rmse,
    corridor_sequence,
    make_backend,
    run_backend,
    run_backend_on_sim,
    simulated_frames,
    surface_cloud,
)
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dynfilter.geometry import invert, rotation_angle_deg, transform_points, yaw_transform
from dynfilter.pointcloud import voxel_downsample_indices
from dynfilter_backends.simple_icp import icp, kabsch


def test_kabsch_is_exact_on_noise_free_pairs():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(100, 3))
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    truth[:3, 3] = [1.0, -2.0, 0.5]
    target = source @ truth[:3, :3].T + truth[:3, 3]
    np.testing.assert_allclose(kabsch(source, target), truth, atol=1e-10)


def test_icp_recovers_a_known_transform_on_a_corridor_cloud():
    # Two independent samplings of the corridor's surfaces (10 m around the robot),
    # the source moved by a known transform: the sampling differs, as between scans.
    target = surface_cloud(150_000, seed=1)
    source = surface_cloud(150_000, seed=2)
    target, source = (c[np.linalg.norm(c, axis=1) < 8.0] for c in (target, source))
    truth = yaw_transform(0.12, -0.05, np.radians(3.0), z=0.01)
    source = transform_points(invert(truth), source[voxel_downsample_indices(source, 0.1)])
    target = target[voxel_downsample_indices(target, 0.05)].astype(np.float64)
    result = icp(
        source,
        cKDTree(target),
        np.eye(4),
        max_correspondence_distance=0.5,
        max_iterations=100,
        convergence_threshold=1e-6,
    )
    error = invert(truth) @ result.transform
    assert rotation_angle_deg(error) < 0.1
    assert np.linalg.norm(error[:3, 3]) < 0.01


def test_first_pose_identity_and_map_bounded():
    sequence = corridor_sequence(30)
    backend = make_backend("simple-icp")
    poses = run_backend(backend, sequence)
    assert np.array_equal(poses[0], np.eye(4))
    map_points = backend.map_points()
    assert map_points.dtype == np.float32 and map_points.shape[1] == 3
    # At most one point per 5 cm voxel.
    assert len(voxel_downsample_indices(map_points, 0.05)) == len(map_points)
    assert len(map_points) < sum(len(scan) for scan in sequence.scans) / 4


def test_corrects_the_odometry_heading_on_a_synthetic_corridor():
    # The odometry has a 0.4 deg/frame yaw bias (11.6 deg after 30 frames) and a 4 % scale error.
    sequence = corridor_sequence(30)
    plane = run_backend(make_backend("simple-icp"), sequence)  # point to plane
    assert rotation_angle_deg(invert(plane[-1]) @ sequence.poses[-1]) < 3.0  # measured 1.7 deg
    assert ate_rmse(plane, sequence.poses) < 0.06  # measured 0.021 m
    # Point to point is pulled towards zero motion along a corridor by the LiDAR's rings on
    # floor and walls: measured 0.18 m, keyframed.
    # (Every point registered: the default height band leaves the floor and ceiling rings out.)
    point = run_backend(make_backend("simple-icp", metric="point-to-point", registration_z_range=[]), sequence)
    assert rotation_angle_deg(invert(point[-1]) @ sequence.poses[-1]) < 3.0
    assert ate_rmse(point, sequence.poses) < 1.0
    plane_all = run_backend(make_backend("simple-icp", registration_z_range=[]), sequence)
    assert ate_rmse(plane_all, sequence.poses) < 0.5 * ate_rmse(point, sequence.poses)


def test_without_prior_constant_velocity_and_identity_guesses_run():
    sequence = corridor_sequence(30)
    for guess in ("constant-velocity", "identity"):
        poses = run_backend(make_backend("simple-icp", initial_guess=guess), sequence, use_prior=False)
        assert rotation_angle_deg(invert(poses[-1]) @ sequence.poses[-1]) < 3.0


def test_empty_scan_keeps_the_initial_guess():
    sequence = corridor_sequence(30)
    backend = make_backend("simple-icp")
    backend.register(sequence.scans[0])
    pose = backend.register(np.empty((0, 3), np.float32), motion_prior=sequence.odometry_deltas[1])
    np.testing.assert_allclose(pose, sequence.odometry_deltas[1])


def test_simulated_corridor_trajectory():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    plane = run_backend_on_sim(make_backend("simple-icp"), frames)
    assert rotation_angle_deg(invert(plane[-1]) @ truth[-1]) < 0.6  # measured 0.27 deg
    assert ate_rmse(plane, truth) < 0.08  # measured 0.037 m
    # Point to point, keyframed (measured 0.106 m) and strictly scan to scan as in the paper
    # (0.42 m): the LiDAR rings of two scans 5 cm apart pull the match towards zero motion.
    point = make_backend("simple-icp", metric="point-to-point")
    keyframed = ate_rmse(run_backend_on_sim(point, frames), truth)
    scan_to_scan = run_backend_on_sim(
        make_backend("simple-icp", metric="point-to-point", target_update_distance=0.0, target_update_angle_deg=0.0),
        frames,
    )
    assert keyframed < 0.2 and keyframed < 0.5 * ate_rmse(scan_to_scan, truth)


def test_degenerate_directions_keep_the_prediction():
    """A corridor seen through its walls, floor and ceiling: the few points with a normal along the
    axis (x) are all that constrain it. Their pull moves an unconstrained update along x; the
    degeneracy-aware update (Zhang et al. 2016) leaves x at the prediction and still solves y and z."""
    from dynfilter_backends.simple_icp import constrained_basis, point_to_plane_step

    rng = np.random.default_rng(0)
    n = 4000
    normals = np.zeros((n, 3))
    normals[: n // 2, 1] = np.where(rng.random(n // 2) < 0.5, 1.0, -1.0)  # walls
    normals[n // 2 :, 2] = np.where(rng.random(n - n // 2) < 0.5, 1.0, -1.0)  # floor, ceiling
    normals[:8] = [1.0, 0.0, 0.0]  # a door jamb's few points, 8 of 4000: a ratio of 0.004
    target = rng.uniform([-10, -1.2, -0.6], [10, 1.2, 2.0], (n, 3))
    offset = np.array([0.0, 0.03, -0.02])  # the scan is off by 3 cm in y and 2 cm in z ...
    moved = target + offset
    moved[:8, 0] += 0.5  # ... and the jamb's points are mismatched by 0.5 m along x
    free, cut = point_to_plane_step(moved, target, normals, 0.0)
    constrained, degenerate = point_to_plane_step(moved, target, normals, 0.02)
    assert cut == 0 and degenerate == 1
    assert abs(free[0, 3]) > 0.3  # the unconstrained update slides along the axis
    assert abs(constrained[0, 3]) < 1e-9  # the constrained one keeps the prediction there
    assert np.allclose(constrained[1:3, 3], -offset[1:], atol=2e-3)  # and corrects y and z
    assert constrained_basis(np.diag([1.0, 1.0, 1.0, 5.0, 2000.0, 2000.0]), 0.02).shape == (6, 5)
