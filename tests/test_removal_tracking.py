"""LiDAR tracks seeded by the camera strategy's removals (dynfilter.removal.tracking).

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

from dynfilter.geometry import yaw_transform
from dynfilter.plugins import load_registry
from dynfilter.projection import in_view_mask
from dynfilter.removal.tracking import TRACKING_OPTIONS, DetectionSeededTracker
from dynfilter.types import STATIC_ID, Detection, Frame, GroundTruth, RemovalResult

#: People of the ``walkers`` preset (instance ids): standing at x = 4.0, 8.5 and 13.0 m.
STANDING_NEAR = 1


def make(kind: str, name: str, **options):
    entry = load_registry().get(kind, name)
    defaults = {option.name: option.default for option in entry.provider.options}
    return entry.provider.create({**defaults, **options})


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


def tracker_options(**overrides) -> dict:
    return {**{o.name: o.default for o in TRACKING_OPTIONS if o.name != "enabled"}, **overrides}


def removed_mask(result: RemovalResult, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    mask[result.removed] = True
    return mask


def holds(result: RemovalResult, ids: np.ndarray, instance: int) -> list[dict]:
    """The tracks whose points are mostly this instance's."""
    return [t for t in result.extra["tracks"] if len(t["points"]) and np.mean(ids[t["points"]] == instance) > 0.5]


@pytest.fixture(scope="module")
def steps():
    return simulated_steps()


@pytest.fixture(scope="module")
def tracked(steps):
    """The tracker's results over the sequence."""
    tracker = DetectionSeededTracker(**tracker_options())
    return [tracker.update(step.frame, step.detections, step.camera) for step in steps]


def test_options_are_the_constructor_keywords():
    """The lead builds the stage from ``[removal.tracking]`` with every option but ``enabled``."""
    import inspect

    names = [o.name for o in TRACKING_OPTIONS]
    assert names[0] == "enabled" and len(set(names)) == len(names)
    enabled = TRACKING_OPTIONS[0]
    assert enabled.type is bool and enabled.default is False
    signature = inspect.signature(DetectionSeededTracker)
    for option in TRACKING_OPTIONS[1:]:
        assert isinstance(option.default, option.type), option.name
        if option.name in signature.parameters:
            assert signature.parameters[option.name].default == option.default, option.name
    DetectionSeededTracker(**tracker_options())
    with pytest.raises(TypeError):
        DetectionSeededTracker(**tracker_options(no_such_option=1))


def test_result_contract(steps, tracked):
    """A new result, a sorted unique superset of the camera's, with the tracks for observers."""
    keys = {"id", "class_name", "centroid", "extent", "velocity", "points", "age", "missed", "seeded_by_camera"}
    saw_tracks = False
    for step, result in zip(steps, tracked):
        assert result is not step.camera
        assert result.removed.dtype == np.int64
        assert np.all(np.diff(result.removed) > 0)
        assert np.all(np.isin(step.camera.removed, result.removed))
        assert result.removed.max(initial=0) < len(step.frame.points)
        for track in result.extra["tracks"]:
            saw_tracks = True
            assert keys <= set(track)
            assert np.shape(track["centroid"]) == (3,) and np.shape(track["velocity"]) == (3,)
            assert np.all(np.isin(track["points"], result.removed))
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
    tracker = DetectionSeededTracker(**tracker_options(max_missed=max_missed))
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
            person_track = holders[0]["id"]
        if step.frame.index >= vanish + max_missed + 1:
            assert person_track not in [t["id"] for t in result.extra["tracks"]]
    assert person_track is not None


def test_without_odometry_tracks_still_follow_the_person(steps):
    """Without wheel odometry the scan-to-scan alignment stands in: the person stays removed."""
    tracker = DetectionSeededTracker(**tracker_options())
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
    tracker = DetectionSeededTracker(**tracker_options())
    rng = np.random.default_rng(0)
    angle = rng.uniform(0, 2 * np.pi, 400)
    pillar = np.column_stack([3 + 0.2 * np.cos(angle), 0.2 * np.sin(angle), rng.uniform(-0.9, 0.8, 400)])
    floor = np.column_stack([rng.uniform(-8, 8, 4000), rng.uniform(-8, 8, 4000), np.full(4000, -0.95)])
    points = np.concatenate([pillar, floor]).astype(np.float32)
    for index in range(5):
        frame = Frame(index, 0.1 * index, points, odometry=yaw_transform(0.0, 0.0, 0.0), ground_truth=GroundTruth())
        result = tracker.update(frame, [], RemovalResult.nothing())
        assert len(result.removed) == 0 and result.extra["tracks"] == []
