"""Backend ``odometry``: chains the motion priors exactly, first pose identity, bounded map."""

import numpy as np
import pytest
from backend_scenes import ate_rmse, corridor_sequence, make_backend, run_backend, run_backend_on_sim, simulated_frames

from dynfilter.errors import InputError
from dynfilter.geometry import yaw_transform


def test_chains_the_priors_exactly():
    backend = make_backend("odometry")
    rng = np.random.default_rng(3)
    points = rng.normal(size=(200, 3)).astype(np.float32)
    expected = np.eye(4)
    # The first call's prior is ignored: the first scan defines the map frame.
    assert np.array_equal(backend.register(points, motion_prior=yaw_transform(1, 2, 0.3)), np.eye(4))
    for _ in range(50):
        delta = yaw_transform(*rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.1, 0.1))
        expected = expected @ delta
        pose = backend.register(points, motion_prior=delta)
        assert pose.dtype == np.float64 and pose.shape == (4, 4)
    np.testing.assert_allclose(pose, expected, atol=1e-12)


def test_no_prior_means_no_motion():
    backend = make_backend("odometry")
    points = np.zeros((10, 3), np.float32)
    backend.register(points)
    backend.register(points, motion_prior=yaw_transform(0.5, 0, 0))
    np.testing.assert_allclose(backend.register(points)[:3, 3], [0.5, 0, 0])


def test_on_synthetic_corridor_equals_odometry_and_map_is_bounded():
    sequence = corridor_sequence(30)
    backend = make_backend("odometry")
    poses = run_backend(backend, sequence)
    chained = [np.eye(4)]
    for delta in sequence.odometry_deltas[1:]:
        chained.append(chained[-1] @ delta)
    np.testing.assert_allclose(np.array(poses), np.array(chained), atol=1e-12)
    # One point per 5 cm voxel: re-registering the same scans at the same poses adds nothing.
    size = len(backend.map_points())
    again = make_backend("odometry")
    for _ in range(3):
        run_backend(again, sequence)
        again._pose = None  # start over at the same poses
    assert len(again.map_points()) == size
    assert backend.map_points().dtype == np.float32


def test_bad_input_is_a_user_error():
    backend = make_backend("odometry")
    with pytest.raises(InputError, match="odometry"):
        backend.register(np.zeros((5, 2), np.float32))
    with pytest.raises(InputError, match="motion_prior"):
        backend.register(np.zeros((5, 3), np.float32), motion_prior=np.eye(3))


def test_simulated_corridor_trajectory():
    frames = simulated_frames("continuous", 30)
    if frames is None:
        pytest.skip("simulated-corridor sensor not available")
    poses = run_backend_on_sim(make_backend("odometry"), frames)
    # The simulated wheel odometry drifts slowly: over 30 frames (about 1 m) it stays within 5 cm.
    assert ate_rmse(poses, [f.pose for f in frames]) < 0.05
