"""Backend ``genz-icp``: GenZ-ICP's pipeline pieces with the odometry prior as prediction."""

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

pytest.importorskip("genz_icp")


def test_recovers_the_synthetic_trajectory(capfd):
    sequence = corridor_sequence(30)  # odometry: 0.4 deg/frame yaw bias, 4 % scale error
    backend = make_backend("genz-icp")
    poses = run_backend(backend, sequence)
    assert np.array_equal(poses[0], np.eye(4))
    # Point-to-plane where the map is planar: no sliding along the corridor (KISS-ICP: 0.20 m).
    assert ate_rmse(poses, sequence.poses) < 0.03  # measured 0.012 m
    assert rotation_angle_deg(invert(poses[-1]) @ sequence.poses[-1]) < 1.5
    map_points = backend.map_points()
    assert len(voxel_downsample_indices(map_points, 0.05)) == len(map_points)
    # GenZ's per-scan status panel does not reach the console.
    assert "GenZ-ICP" not in capfd.readouterr().out


def test_deskewing_with_point_times_helps_on_skewed_scans():
    sequence, times = skewed_sequence(30)
    errors = {}
    for deskew in (True, False):
        backend = make_backend("genz-icp", deskew=deskew)
        poses = [
            backend.register(scan, point_times=t, motion_prior=sequence.odometry_deltas[k] if k else None)
            for k, (scan, t) in enumerate(zip(sequence.scans[:20], times[:20]))
        ]
        errors[deskew] = ate_rmse(poses, sequence.poses[:20])
    assert errors[True] < errors[False]


def test_simulated_corridor_trajectory():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    poses = run_backend_on_sim(make_backend("genz-icp"), frames)
    assert ate_rmse(poses, truth) < 0.1


def test_removing_standing_people_lowers_the_ate_with_the_fixed_threshold():
    # experiment-1 (7 stops 4.5 m apart, four people standing), 4 seeds, people removed by the
    # simulator's labels. GenZ's adaptive threshold (sigma near 0.45 m here) matched so loosely
    # that removing the people raised the ATE (measured 0.0138 -> 0.0192 m over 12 seeds); with the
    # default fixed 0.1 m it falls (0.0127 -> 0.0114 m).
    errors = {}
    for seed in range(4):
        frames = simulated_frames("experiment-1", 7, seed)
        if frames is None:
            pytest.skip("simulated-corridor sensor not available")
        truth = [f.pose for f in frames]
        for removed in (False, True):
            for threshold in (0.1, 0.0):
                backend = make_backend("genz-icp", planar=True, fixed_threshold=threshold)
                poses = run_backend_on_sim(backend, frames, without_people=removed)
                errors.setdefault((removed, threshold), []).append(ate_rmse(poses, truth))
    mean = {key: float(np.mean(values)) for key, values in errors.items()}
    assert mean[(True, 0.1)] < mean[(False, 0.1)]  # measured 0.0114 < 0.0135 m
    assert mean[(True, 0.1)] < 0.8 * mean[(True, 0.0)]  # measured 0.0114 against 0.0176 m
