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


def _featureless_corridor(frames: int = 30, step: float = 0.1, odometry_scale: float = 1.05):
    """VLP-16 scans down a corridor of bare floor, ceiling and walls (nothing fixes the position
    along it), the truth and a wheel odometry that measures every step 5 % long."""
    import open3d as o3d

    half, floor, ceiling = 1.5, -0.6, 2.0
    mesh = o3d.geometry.TriangleMesh()
    for x0, y0, z0, x1, y1, z1 in (
        (-100, -half - 0.2, floor - 0.2, 100, half + 0.2, floor),
        (-100, -half - 0.2, ceiling, 100, half + 0.2, ceiling + 0.2),
        (-100, half, floor, 100, half + 0.2, ceiling),
        (-100, -half - 0.2, floor, 100, -half, ceiling),
    ):
        part = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
        mesh += part.translate((x0, y0, z0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    elevation, azimuth = np.meshgrid(np.radians(np.arange(-15, 15.1, 2.0)), np.radians(np.arange(0, 360, 0.4)))
    rays = np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1
    ).reshape(-1, 3)
    rng = np.random.default_rng(0)
    scans, truth, priors = [], [], []
    for k in range(frames):
        pose = np.eye(4)
        pose[:2, 3] = k * step, 0.05 * np.sin(k / 5)
        cast = np.hstack([np.broadcast_to(pose[:3, 3], rays.shape), rays]).astype(np.float32)
        distance = scene.cast_rays(o3d.core.Tensor(cast))["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(distance) & (distance < 30.0)
        scans.append((rays[hit] * (distance[hit] + rng.normal(0.0, 0.01, hit.sum()))[:, None]).astype(np.float32))
        if truth:
            prior = invert(truth[-1]) @ pose
            prior[0, 3] *= odometry_scale
            priors.append(prior)
        truth.append(pose)
    return scans, truth, priors


def test_a_featureless_corridor_keeps_the_odometry_along_its_axis():
    """Point to plane has nothing along a bare corridor's axis; ICP then slides (here to zero
    motion: the scans' rings on the floor and ceiling stay where they were). The degeneracy
    test (degeneracy_ratio) keeps that direction at the odometry prior, so the default is no
    worse than the odometry there, where the issue-14 held-out T junctions found open3d worse."""
    scans, truth, priors = _featureless_corridor()
    odometry_end = truth[0] @ np.linalg.multi_dot(priors)
    odometry_error = abs(odometry_end[0, 3] - truth[-1][0, 3])  # 0.145 m: 5 % of 2.9 m
    for options, slides in (({}, False), ({"degeneracy_ratio": 0.0, "registration_z_range": []}, True)):
        backend = make_backend("open3d", planar=True, **options)
        poses = [backend.register(scans[0])]
        poses += [backend.register(scan, motion_prior=prior) for scan, prior in zip(scans[1:], priors)]
        along = abs(poses[-1][0, 3] - truth[-1][0, 3])
        across = max(abs(p[1, 3] - t[1, 3]) for p, t in zip(poses, truth))
        if slides:  # measured: 2.9 m behind, the whole run (the old default)
            assert along > 1.0, options
        else:  # measured: 0.145 m, the odometry's own error; one degenerate direction reported
            assert along <= odometry_error + 0.01, options
            assert backend.last_registration.degenerate_directions >= 1
        assert across < 0.02  # the walls fix the position across the corridor either way
