"""The engine alone: one frame in, one FrameResult out, with no files, threads or observers."""

from __future__ import annotations

import numpy as np
import pytest

from dynfilter.config import build_provider
from dynfilter.engine import Engine, EngineState, UnusableFrame
from dynfilter.errors import PluginError
from dynfilter.geometry import yaw_transform
from dynfilter.types import Frame, RemovalResult


class Recording:
    """A backend that records what the engine gives it and returns the pose the prior predicts."""

    def __init__(self):
        self.calls, self.pose = [], np.eye(4)

    def register(self, points, *, point_times=None, motion_prior=None):
        self.calls.append((np.array(points), point_times, motion_prior))
        if motion_prior is not None:
            self.pose = self.pose @ motion_prior
        return self.pose

    def map_points(self):
        return np.empty((0, 3), np.float32)


class RemoveFirst:
    """Removes the first two points of whatever scan it is given (indices into that scan)."""

    def __init__(self):
        self.seen = []

    def remove(self, frame, detections):
        self.seen.append(np.array(frame.points))
        return RemovalResult(np.array([0, 1]))


def scan(n=6, offset=0.0):
    return (np.arange(n * 3, dtype=np.float32).reshape(n, 3) + offset) / 10.0


def test_step_removes_then_registers_the_kept_points_with_the_odometry_prior():
    backend, removal = Recording(), RemoveFirst()
    engine, state = Engine(backend, removal=removal), EngineState()
    first = engine.step(Frame(0, 0.0, scan(), odometry=yaw_transform(0, 0, 0)), state)
    second = engine.step(Frame(1, 0.1, scan(), odometry=yaw_transform(0.5, 0.0, 0.1)), state)
    assert first.removal.removed.tolist() == [0, 1] and first.kept.tolist() == [False, False, True, True, True, True]
    points, _, prior = backend.calls[1]
    assert np.array_equal(points, scan()[2:])
    assert np.allclose(prior, yaw_transform(0.5, 0.0, 0.1))
    assert np.allclose(second.pose, yaw_transform(0.5, 0.0, 0.1)) and state.frames == 2
    assert not second.kept.flags.writeable and not second.frame.points.flags.writeable  # observers only read
    assert set(second.timings_ms) == {"detect", "remove", "register"}


def test_on_removed_sees_the_removal_before_the_backend_registers_the_frame():
    backend, seen = Recording(), []

    def on_removed(frame, removal):
        seen.append((frame.index, removal.removed.tolist(), len(backend.calls), frame.points.flags.writeable))

    engine, state = Engine(backend, removal=RemoveFirst()), EngineState()
    for index in range(2):
        result = engine.step(Frame(index, 0.1 * index, scan()), state, on_removed=on_removed)
        assert result.removal.removed.tolist() == [0, 1]
    # Each frame's callback came before its own registration (and after the previous frame's); read-only.
    assert seen == [(0, [0, 1], 0, False), (1, [0, 1], 1, False)]


def test_non_finite_points_are_found_once_and_removal_indices_index_the_full_scan():
    points = scan(8)
    points[[0, 3]] = np.nan
    backend, removal = Recording(), RemoveFirst()
    result = Engine(backend, removal=removal).step(Frame(0, 0.0, points), EngineState())
    assert len(removal.seen[0]) == 6 and np.isfinite(removal.seen[0]).all()  # removal saw finite points only
    # Its indices 0 and 1 (of the finite points) are points 1 and 2 of the full scan.
    assert result.removal.removed.tolist() == [1, 2]
    assert result.kept.tolist() == [False, False, False, False, True, True, True, True]
    assert np.isfinite(backend.calls[0][0]).all() and len(backend.calls[0][0]) == 4
    assert "2 non-finite points ignored" in result.frame.warnings


def test_the_boundary_refuses_a_frame_and_leaves_the_state_unchanged():
    engine, state = Engine(Recording()), EngineState()
    engine.step(Frame(0, 1.0, scan()), state)
    for frame, reason in (
        (Frame(1, 1.0, scan()), "not after the previous frame"),
        (Frame(2, 2.0, np.full((4, 3), 2e6, np.float32)), r"no finite points within 1e\+06 m"),
        (Frame(2, 2.0, np.full((4, 3), np.nan, np.float32)), "no finite points"),
        (Frame(3, 3.0, np.zeros((4, 2), np.float32)), "expected N x 3"),
    ):
        with pytest.raises(UnusableFrame, match=reason):
            engine.step(frame, state)
    assert state.frames == 1 and state.previous.index == 0


def test_replayed_frames_are_not_detected_or_removed_again():
    removal = RemoveFirst()
    engine = Engine(Recording(), removal=removal, replay={0: np.array([4, 5, 5])})
    result = engine.step(Frame(0, 0.0, scan()), EngineState())
    assert result.removal.removed.tolist() == [4, 5] and removal.seen == []


def test_a_removal_index_outside_the_scan_is_an_error_not_a_silent_clip():
    class Outside:
        def remove(self, frame, detections):
            return RemovalResult(np.array([0, 99]))

    with pytest.raises(RuntimeError, match="indices outside the scan"):
        Engine(Recording(), removal=Outside()).step(Frame(0, 0.0, scan()), EngineState())


def test_a_backend_returning_a_non_rigid_pose_is_a_plugin_error():
    class Shearing(Recording):
        def register(self, points, **kwargs):
            pose = np.eye(4)
            pose[0, 1] = 0.3
            return pose

    with pytest.raises(PluginError, match="not rigid"):
        Engine(Shearing()).step(Frame(0, 0.0, scan()), EngineState())


def test_a_real_backend_through_the_engine_follows_a_straight_drive():
    """odometry backend: the pose is the accumulated (checked) odometry, whatever the scan."""
    engine, state = Engine(build_provider("backend", "odometry")), EngineState()
    poses = [
        engine.step(Frame(k, 0.1 * k, scan(50, k), odometry=yaw_transform(0.2 * k, 0.0, 0.0)), state).pose
        for k in range(5)
    ]
    assert np.allclose(poses[-1][:3, 3], [0.8, 0.0, 0.0])
