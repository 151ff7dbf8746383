"""Backend ``small-gicp``: scan-to-local-map GICP / VGICP on small_gicp."""

import numpy as np
import pytest
from backend_scenes import (
    ate_rmse,
    corridor_sequence,
    make_backend,
    run_backend,
    run_backend_on_sim,
    simulated_frames,
    skewed_sequence,
)

from dynfilter.geometry import invert, rotation_angle_deg
from dynfilter.pointcloud import voxel_downsample_indices


@pytest.mark.parametrize("method, tolerance", [("vgicp", 0.03), ("gicp", 0.01)])  # measured 0.011 / 0.002 m
def test_recovers_the_synthetic_trajectory(method, tolerance):
    sequence = corridor_sequence(30)  # odometry: 0.4 deg/frame yaw bias, 4 % scale error
    backend = make_backend("small-gicp", method=method)
    poses = run_backend(backend, sequence)
    assert np.array_equal(poses[0], np.eye(4))
    assert ate_rmse(poses, sequence.poses) < tolerance
    assert rotation_angle_deg(invert(poses[-1]) @ sequence.poses[-1]) < 1.0
    map_points = backend.map_points()
    assert map_points.dtype == np.float32
    assert len(voxel_downsample_indices(map_points, 0.05)) == len(map_points)


def test_without_prior_constant_velocity_suffices():
    sequence = corridor_sequence(30)
    poses = run_backend(make_backend("small-gicp"), sequence, use_prior=False)
    assert ate_rmse(poses, sequence.poses) < 0.05


def test_deskewing_with_point_times_helps_on_skewed_scans():
    sequence, times = skewed_sequence(30)
    errors = {}
    for deskew in (True, False):
        backend = make_backend("small-gicp", deskew=deskew)
        poses = [
            backend.register(scan, point_times=t, motion_prior=sequence.odometry_deltas[k] if k else None)
            for k, (scan, t) in enumerate(zip(sequence.scans, times))
        ]
        errors[deskew] = ate_rmse(poses, sequence.poses)
    assert errors[True] < errors[False]


def test_simulated_corridor_trajectory():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    poses = run_backend_on_sim(make_backend("small-gicp"), frames)
    assert ate_rmse(poses, truth) < 0.06  # measured 0.03 m (people not removed)


def test_gicp_target_kept_between_local_map_updates_changes_nothing():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    kept = make_backend("small-gicp", method="gicp")
    rebuilt = make_backend("small-gicp", method="gicp")
    align = rebuilt._align

    def align_on_a_fresh_target(source, guess):
        rebuilt._gicp_target = None  # rebuild points, KD-tree and covariances for every scan
        return align(source, guess)

    rebuilt._align = align_on_a_fresh_target
    for a, b in zip(run_backend_on_sim(kept, frames), run_backend_on_sim(rebuilt, frames)):
        np.testing.assert_array_equal(a, b)
