"""LiDAR tracks seeded by the camera strategy's removals (dynfilter.removal.detection_tracking).

On the simulated corridor (preset ``walkers``, one forward camera, ground-truth
detector, ``frustum`` strategy): a person the robot drives past keeps being
removed after they left the camera's view, static things are not removed, and a
track is dropped once its person is gone from the scan.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dynfilter.config import build_provider as make
from dynfilter.geometry import yaw_transform
from dynfilter.projection import in_view_mask
from dynfilter.removal.detection_tracking import DetectionSeededTracker, TrackingParams
from dynfilter.types import STATIC_ID, CameraTrackRecord, Detection, Frame, GroundTruth, RemovalResult, TrackRecord

#: People of the ``walkers`` preset (instance ids): standing at x = 4.0, 8.5 and 13.0 m.
STANDING_NEAR = 1


@dataclass
class Step:
    """One simulated frame with what the camera stage made of it."""

    frame: Frame
    detections: list[Detection]
    camera: RemovalResult
    in_view: np.ndarray


@functools.lru_cache(maxsize=2)
def simulated_steps(preset: str = "walkers", frames: int = 120, cameras: int = 1) -> tuple[Step, ...]:
    """Frames of a simulated sequence through the ground-truth detector and the frustum strategy.

    Small images (320 x 240) keep the simulation quick; the images are dropped after
    the camera stage (the tracker needs only the cameras' geometry). Shared with
    test_removal_moving_objects.
    """
    sensor = make(
        "sensor", "simulated-corridor", preset=preset, frames=frames, cameras=cameras, image_width=320, image_height=240
    )
    detector = make("detector", "ground-truth")
    strategy = make("removal", "frustum")
    steps = []
    for frame in sensor.frames():
        detections = detector.detect(frame)
        camera = strategy.remove(frame, detections)
        in_view = in_view_mask(frame.points, frame.cameras)
        frame.cameras = [
            replace(view, image=view.image[:1, :1], depth=None, gt_instance_ids=None) for view in frame.cameras
        ]
        steps.append(Step(frame, [replace(d, mask=None) for d in detections], camera, in_view))
    return tuple(steps)


def new_tracker(**overrides) -> DetectionSeededTracker:
    return DetectionSeededTracker(TrackingParams(**overrides))


def removed_mask(result: RemovalResult, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[result.removed] = True
    return mask


def holds(result: RemovalResult, ids: np.ndarray, instance: int) -> list[TrackRecord]:
    """The tracks whose points are mostly this instance's."""
    return [t for t in result.tracks if len(t.points) and np.mean(ids[t.points] == instance) > 0.5]


@pytest.fixture(scope="module")
def steps():
    return simulated_steps()


@pytest.fixture(scope="module")
def tracked(steps):
    """The tracker's results over the sequence."""
    tracker = new_tracker()
    return [tracker.update(step.frame, step.detections, step.camera) for step in steps]


def test_result_contract(steps, tracked):
    """A new result, a sorted unique superset of the camera's, with the tracks for observers.

    Every track is a TrackRecord as types.py documents it: centroid, extent and velocity 3-vectors
    of float64 in the LiDAR frame, int64 points into the scan (all removed); the camera strategy's
    motion-compensation tracks and its per-detection indices are carried over untouched.
    """
    saw_tracks = False
    for step, result in zip(steps, tracked):
        assert result is not step.camera
        assert result.removed.dtype == np.int64
        assert np.all(np.diff(result.removed) > 0)
        assert np.all(np.isin(step.camera.removed, result.removed))
        assert result.removed.max(initial=0) < len(step.frame.points)
        assert result.camera_tracks == step.camera.camera_tracks and not result.moving_clusters
        assert result.per_detection.keys() == step.camera.per_detection.keys()
        assert all(isinstance(track, CameraTrackRecord) for track in result.camera_tracks)
        for track in result.tracks:
            saw_tracks = True
            assert isinstance(track, TrackRecord) and track.free_fraction is None
            for vector in (track.centroid, track.extent, track.velocity):
                assert vector.shape == (3,) and vector.dtype == np.float64
            assert track.points.dtype == np.int64 and np.all(np.isin(track.points, result.removed))
            assert track.age >= 1 and track.missed >= 0 and track.class_name == "person"
            # The velocity is horizontal (people walk on the floor), in the LiDAR frame.
            assert abs(track.velocity[2]) < 1e-9
    assert saw_tracks


def test_person_leaving_the_view_keeps_being_removed(steps, tracked):
    """The person the robot drives past stays removed beside and behind it while the track is held."""
    held_frames = out_frames = 0
    removed = total = camera_removed = 0
    first_seen = min(
        step.frame.index
        for step in steps
        if step.in_view[step.frame.ground_truth.point_instance_ids == STANDING_NEAR].sum() >= 20
    )
    for step, result in zip(steps, tracked):
        ids = step.frame.ground_truth.point_instance_ids
        mine = ids == STANDING_NEAR
        if step.frame.index <= first_seen or mine.sum() < 20 or step.in_view[mine].mean() > 0.05:
            continue
        out_frames += 1
        mask = removed_mask(result, len(ids))
        if holds(result, ids, STANDING_NEAR):
            held_frames += 1
            removed += int((mask & mine).sum())
            total += int(mine.sum())
            camera_removed += int((removed_mask(step.camera, len(ids)) & mine).sum())
    assert out_frames >= 30  # the sequence does take the person out of view
    assert held_frames >= 0.9 * out_frames
    assert removed / total >= 0.9
    assert camera_removed / total <= 0.1  # the camera alone would leave them in the map


def test_static_objects_never_detected_are_never_removed(steps, tracked):
    """Nothing the tracker adds is static scenery away from people (pillars, cabinets, walls, floor)."""
    static_added = static_total = 0
    for step, result in zip(steps, tracked):
        ids = step.frame.ground_truth.point_instance_ids
        added = removed_mask(result, len(ids)) & ~removed_mask(step.camera, len(ids))
        static = ids == STATIC_ID
        static_total += int(static.sum())
        static_added += int((added & static).sum())
        people = step.frame.points[ids != STATIC_ID]
        if len(people) and np.any(added & static):
            distance, _ = cKDTree(people).query(step.frame.points[added & static])
            assert distance.max() < 1.0, f"frame {step.frame.index}: removed static points far from any person"
        elif not len(people):
            assert not np.any(added & static)
    assert static_added / static_total < 0.001


def _without_instance(step: Step, instance: int) -> Step:
    """The step with one person's points cut out of the scan (as if they had left)."""
    ids = step.frame.ground_truth.point_instance_ids
    keep = ids != instance
    new_index = np.cumsum(keep) - 1
    truth = replace(step.frame.ground_truth, point_instance_ids=ids[keep])
    frame = replace(
        step.frame,
        points=step.frame.points[keep],
        ground_truth=truth,
        intensity=None if step.frame.intensity is None else step.frame.intensity[keep],
        ring=None if step.frame.ring is None else step.frame.ring[keep],
        point_times=None if step.frame.point_times is None else step.frame.point_times[keep],
    )
    camera_removed = step.camera.removed[keep[step.camera.removed]]
    per_detection = {k: new_index[v[keep[v]]] for k, v in step.camera.per_detection.items()}
    return Step(
        frame,
        step.detections,
        RemovalResult(new_index[camera_removed].astype(np.int64), per_detection),
        step.in_view[keep],
    )


def test_tracks_are_dropped_when_their_person_leaves_the_scan(steps):
    """Cut the passed person out of the scans from frame 90 on: their track goes within max_missed scans."""
    max_missed = 5
    tracker = new_tracker(max_missed=max_missed)
    vanish = 90
    person_track = None
    for step in steps:
        if step.frame.index >= vanish:
            step = _without_instance(step, STANDING_NEAR)
        result = tracker.update(step.frame, step.detections, step.camera)
        ids = step.frame.ground_truth.point_instance_ids
        if step.frame.index == vanish - 1:
            holders = holds(result, ids, STANDING_NEAR)
            assert holders, "the person's track should be held right before they leave"
            person_track = holders[0].id
        if step.frame.index >= vanish + max_missed + 1:
            assert person_track not in [t.id for t in result.tracks]
    assert person_track is not None


def test_without_odometry_tracks_still_follow_the_person(steps):
    """Without wheel odometry the scan-to-scan alignment stands in: the person stays removed."""
    tracker = new_tracker()
    removed = total = 0
    for step in steps:
        frame = replace(step.frame, odometry=None)
        result = tracker.update(frame, step.detections, step.camera)
        ids = frame.ground_truth.point_instance_ids
        mine = ids == STANDING_NEAR
        if mine.sum() >= 20 and step.in_view[mine].mean() < 0.05 and step.frame.index > 60:
            removed += int((removed_mask(result, len(ids)) & mine).sum())
            total += int(mine.sum())
    assert total > 0 and removed / total >= 0.8


def test_no_camera_removal_means_no_tracks():
    """Without camera removals nothing is ever seeded: a scan with a static pillar stays whole."""
    tracker = new_tracker()
    rng = np.random.default_rng(0)
    angle = rng.uniform(0, 2 * np.pi, 400)
    pillar = np.column_stack([3 + 0.2 * np.cos(angle), 0.2 * np.sin(angle), rng.uniform(-0.9, 0.8, 400)])
    floor = np.column_stack([rng.uniform(-8, 8, 4000), rng.uniform(-8, 8, 4000), np.full(4000, -0.95)])
    points = np.concatenate([pillar, floor]).astype(np.float32)
    for index in range(5):
        frame = Frame(index, 0.1 * index, points, odometry=yaw_transform(0.0, 0.0, 0.0), ground_truth=GroundTruth())
        result = tracker.update(frame, [], RemovalResult.nothing())
        assert len(result.removed) == 0 and result.tracks == []


class _Replayed:
    """A camera strategy that gives the results the frustum strategy gave these frames."""

    def __init__(self, steps):
        self.results = {step.frame.index: step.camera for step in steps}

    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        return self.results[frame.index]


def _with_non_finite_rows(frame: Frame, count: int) -> Frame:
    """The frame with ``count`` NaN points put in front (every per-point array grown alike)."""

    def grown(values):
        return None if values is None else np.concatenate([np.repeat(values[:1], count, axis=0), values])

    points = np.concatenate([np.full((count, 3), np.nan, dtype=np.float32), frame.points])
    truth = replace(frame.ground_truth, point_instance_ids=grown(frame.ground_truth.point_instance_ids))
    return replace(
        frame,
        points=points,
        intensity=grown(frame.intensity),
        ring=grown(frame.ring),
        point_times=grown(frame.point_times),
        ground_truth=truth,
        warnings=[],
    )


def test_track_points_index_the_full_scan_when_the_scan_has_non_finite_points(steps):
    """The engine runs removal on the finite points only; the tracks' points are mapped back like ``removed``."""
    from dynfilter.config import build_provider
    from dynfilter.engine import Engine, EngineState
    from dynfilter.removal import RemovalStage

    def engine():
        stage = RemovalStage(_Replayed(steps), tracker=new_tracker())
        return Engine(build_provider("backend", "odometry"), removal=stage), EngineState()

    (clean, clean_state), (dirty, dirty_state) = engine(), engine()
    offset, compared = 7, 0
    for step in steps[:80]:
        expected = clean.step(step.frame, clean_state, step.detections).removal
        got = dirty.step(_with_non_finite_rows(step.frame, offset), dirty_state, step.detections).removal
        assert got.removed.tolist() == (expected.removed + offset).tolist()
        assert [t.id for t in got.tracks] == [t.id for t in expected.tracks]
        for mine, theirs in zip(got.tracks, expected.tracks):
            assert mine.points.tolist() == (theirs.points + offset).tolist()
            compared += len(theirs.points)
    assert compared > 100  # the tracks held points to compare
