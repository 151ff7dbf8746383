"""Backend ``open3d``: multi-scale scan-to-local-map ICP/GICP, optional pose-graph loop closure."""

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

from dynfilter.errors import UserError
from dynfilter.geometry import invert, rotation_angle_deg
from dynfilter.pointcloud import voxel_downsample_indices


@pytest.mark.parametrize("method, tolerance", [("point-to-plane", 0.02), ("gicp", 0.04)])  # measured 0.004 / 0.012
def test_recovers_the_synthetic_trajectory(method, tolerance):
    sequence = corridor_sequence(30)  # odometry: 0.4 deg/frame yaw bias, 4 % scale error
    backend = make_backend("open3d", method=method)
    poses = run_backend(backend, sequence)
    assert np.array_equal(poses[0], np.eye(4))
    assert ate_rmse(poses, sequence.poses) < tolerance
    assert rotation_angle_deg(invert(poses[-1]) @ sequence.poses[-1]) < 1.0
    map_points = backend.map_points()
    assert len(voxel_downsample_indices(map_points, 0.05)) == len(map_points)
    # The local map keeps only points near the robot.
    assert np.linalg.norm(backend._local - poses[-1][:3, 3], axis=1).max() <= 25.0 + 1e-3


def _out_and_back(local_map_radius: float):
    """12 m out and back (reversing) with a deliberately weak front end (one coarse level,
    three iterations), so that drift exists: (truth, poses without and with loop closure,
    the loop-closing backend)."""
    sequence = corridor_sequence(160, step=0.15, out_and_back=True)
    weak = dict(voxel_sizes=[0.4], max_iterations=3, local_map_radius=local_map_radius)
    open_loop = run_backend(make_backend("open3d", **weak), sequence)
    backend = make_backend(
        "open3d", loop_closure=True, keyframe_distance=0.5, loop_min_gap=4, loop_search_radius=1.0, **weak
    )
    return sequence.poses, open_loop, run_backend(backend, sequence), backend


def test_loop_closure_on_an_out_and_back_run():
    # A 10 m local map: the start has left it when the robot comes back, so revisiting
    # its keyframes closes loops.
    truth, open_loop, closed, backend = _out_and_back(local_map_radius=10.0)
    # How many revisits pass the loop test depends on Open3D's thread count (its parallel ICP
    # differs in the last bits): measured 7 loops with two threads, 4 with OMP_NUM_THREADS=1;
    # the end error and the ATE below hold with either.
    assert len(backend.loops) >= 4
    end_open = np.linalg.norm(open_loop[-1][:3, 3] - truth[-1][:3, 3])
    end_closed = np.linalg.norm(closed[-1][:3, 3] - truth[-1][:3, 3])
    assert end_closed < 0.4 * end_open  # measured 0.065 (1 thread: 0.095) vs 0.404 m
    assert ate_rmse(closed, truth) < ate_rmse(open_loop, truth)  # 0.160 vs 0.188 m
    # The map is rebuilt from the optimised keyframes: it is a bounded voxel map around the truth.
    map_points = backend.map_points()
    assert len(voxel_downsample_indices(map_points, 0.05)) == len(map_points)
    assert len(map_points) > 10_000


def test_a_revisit_the_local_map_still_holds_is_not_a_loop():
    # A 12 m local map: the start never leaves it, the front end tracks the revisit
    # against it, and no loop edge (with its own error) is added.
    _, open_loop, closed, backend = _out_and_back(local_map_radius=12.0)
    assert backend.loops == []
    # The same poses (Open3D's threaded ICP differs between runs in the last bits only).
    assert all(np.allclose(a, b, rtol=0, atol=1e-9) for a, b in zip(open_loop, closed))


def test_deskewing_with_point_times_helps_on_skewed_scans():
    sequence, times = skewed_sequence(30)
    errors = {}
    for deskew in (True, False):
        backend = make_backend("open3d", deskew=deskew)
        poses = [
            backend.register(scan, point_times=t, motion_prior=sequence.odometry_deltas[k] if k else None)
            for k, (scan, t) in enumerate(zip(sequence.scans, times))
        ]
        errors[deskew] = ate_rmse(poses, sequence.poses)
    assert errors[True] < errors[False]


def test_bad_voxel_sizes_are_a_user_error():
    with pytest.raises(UserError, match="voxel_sizes"):
        make_backend("open3d", voxel_sizes=[0.2, 0.0])


def test_simulated_corridor_trajectory():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    poses = run_backend_on_sim(make_backend("open3d"), frames)
    assert ate_rmse(poses, truth) < 0.03  # measured 0.009 m (people not removed)
