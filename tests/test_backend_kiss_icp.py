"""Backend ``kiss-icp``: KISS-ICP's pipeline pieces with the odometry prior as prediction."""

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

from dynfilter.errors import InputError
from dynfilter.geometry import invert, rotation_angle_deg, yaw_transform
from dynfilter_backends.kiss_icp import interpolate_motion


def test_recovers_the_synthetic_trajectory():
    # Odometry: 0.4 deg/frame yaw bias (11.6 deg after 30 frames), 4 % scale error.
    sequence = corridor_sequence(30)
    backend = make_backend("kiss-icp")
    poses = run_backend(backend, sequence)
    assert np.array_equal(poses[0], np.eye(4))
    assert rotation_angle_deg(invert(poses[-1]) @ sequence.poses[-1]) < 1.5  # measured 0.7 deg
    # Measured ATE 0.026 m over 2.3 m (0.20 m when every scan goes into the local map).
    assert ate_rmse(poses, sequence.poses) < 0.06


def test_prior_replaces_constant_velocity():
    # Without any prior the first motion is predicted as zero; with a correct prior the
    # first registration starts at the truth and stays there.
    sequence = corridor_sequence(4)
    backend = make_backend("kiss-icp")
    backend.register(sequence.scans[0])
    with_prior = backend.register(sequence.scans[1], motion_prior=sequence.true_deltas[1])
    plain = make_backend("kiss-icp", use_prior=False)
    plain.register(sequence.scans[0])
    without = plain.register(sequence.scans[1], motion_prior=sequence.true_deltas[1])
    truth = sequence.poses[1][:3, 3]
    assert np.linalg.norm(with_prior[:3, 3] - truth) < np.linalg.norm(without[:3, 3] - truth)


def test_maps_accumulated_and_local_are_bounded():
    sequence = corridor_sequence(30)
    accumulated = make_backend("kiss-icp")
    run_backend(accumulated, sequence)
    local = make_backend("kiss-icp", map_source="local", max_range=5.0)
    poses = run_backend(local, sequence)
    local_points = local.map_points()
    # The local map is bounded by max_range around the robot (KISS-ICP drops farther voxels).
    assert np.linalg.norm(local_points - poses[-1][:3, 3], axis=1).max() < 5.0 + 1.0
    assert len(accumulated.map_points()) > len(local_points)


def test_interpolate_motion():
    delta = yaw_transform(0.2, -0.1, 0.3)
    np.testing.assert_allclose(interpolate_motion(delta, 1.0), delta, atol=1e-12)
    np.testing.assert_allclose(interpolate_motion(delta, 0.0), np.eye(4), atol=1e-12)
    half = interpolate_motion(delta, 0.5)
    assert rotation_angle_deg(half) == pytest.approx(np.degrees(0.15))


def test_deskewing_with_point_times_helps_on_skewed_scans():
    sequence, times = skewed_sequence(30)
    errors = {}
    for deskew in (True, False):
        backend = make_backend("kiss-icp", deskew=deskew)
        poses = [
            backend.register(scan, point_times=t, motion_prior=sequence.odometry_deltas[k] if k else None)
            for k, (scan, t) in enumerate(zip(sequence.scans, times))
        ]
        errors[deskew] = ate_rmse(poses, sequence.poses)
    assert errors[True] < errors[False]


def test_point_times_must_match_the_points():
    backend = make_backend("kiss-icp")
    with pytest.raises(InputError, match="point_times"):
        backend.register(np.zeros((20, 3), np.float32), point_times=np.zeros(10))


def test_simulated_corridor_trajectory():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    poses = run_backend_on_sim(make_backend("kiss-icp"), frames)
    # Measured 0.5 deg, nearly all pitch: a keyframed local map holds fewer floor scans
    # (``planar = true`` removes it, test_backend_common).
    assert rotation_angle_deg(invert(poses[-1]) @ truth[-1]) < 1.0
    assert ate_rmse(poses, truth) < 0.15  # measured 0.096 m


def test_keyframed_local_map_stops_the_rings_piling_up():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    every_scan = ate_rmse(
        run_backend_on_sim(make_backend("kiss-icp", target_update_distance=0.0, target_update_angle_deg=0.0), frames),
        truth,
    )
    keyframed = ate_rmse(run_backend_on_sim(make_backend("kiss-icp"), frames), truth)
    # Measured 0.415 m with every scan in the local map (the robot starts standing: ten copies
    # of one ring pattern), 0.096 m with a scan every 0.5 m or 10 deg.
    assert keyframed < 0.4 * every_scan


def test_height_band_stops_the_floor_and_ceiling_rings_pulling_towards_zero_motion():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    truth = [f.pose for f in frames]
    plain = ate_rmse(run_backend_on_sim(make_backend("kiss-icp", registration_z_range=[]), frames), truth)
    banded_backend = make_backend("kiss-icp")  # the default band, [-0.5, 1.3]
    banded = ate_rmse(run_backend_on_sim(banded_backend, frames), truth)
    # Measured 0.096 m without the band (the rings hold the scan back), 0.037 m with it.
    assert banded < 0.25 and banded < 0.6 * plain
    # The band is for registration only: the map still has the floor (LiDAR 0.95 m above it).
    assert (banded_backend.map_points()[:, 2] < -0.85).sum() > 1000


@pytest.mark.parametrize("use_prior", [False, True])
def test_never_worse_than_kiss_icps_own_api_on_a_held_out_world(use_prior):
    """Our wrapper against ``kiss_icp.kiss_icp.KissICP`` with ``KISSConfig`` defaults on the same scans
    (issue 14: 3.7 m against 2.0 m on a straight corridor). Tuning world 1, an L-shaped corridor."""
    from backend_scenes import held_out_world_frames, kiss_icp_own_poses

    frames = held_out_world_frames(1, 120)
    if frames is None:
        pytest.skip("simulated-world is not available")
    truth = [frame.pose for frame in frames]
    theirs = ate_rmse(kiss_icp_own_poses([f.points for f in frames], [f.point_times for f in frames]), truth)
    backend = make_backend("kiss-icp", use_prior=use_prior, planar=True)
    ours = ate_rmse(run_backend_on_sim(backend, frames), truth)
    assert ours <= theirs * 1.05 + 0.01, (ours, theirs)
