"""Strategy ``frustum``: box (or mask) x depth range, with and without a depth image."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from removal_scenes import (
    SceneSpec,
    in_view_scores,
    make_frame,
    registry_factory,
    scores,
    simulated_frames,
    truth_detections,
)

from dynfilter.removal.depth_range import depth_groups, object_depth_group
from dynfilter.removal.floor import local_floor_height


def frustum(**options):
    return registry_factory("removal", "frustum", **options)


def without_depth(frames):
    """The same frames with the depth images taken away (a colour-only camera, as on KITTI/Argoverse)."""
    return tuple(
        (dataclasses.replace(f, cameras=[dataclasses.replace(v, depth=None) for v in f.cameras]), d) for f, d in frames
    )


@pytest.mark.parametrize("use_depth", [True, False])
def test_experiment_1_people_removed_static_kept(use_depth):
    frames = simulated_frames("experiment-1")
    if not use_depth:
        frames = without_depth(frames)
    view = in_view_scores(frames, frustum())["in_view"]
    assert view["recall"] >= 0.95
    assert view["static_preservation"] >= 0.99
    assert view["precision"] >= 0.95


def test_experiment_2_walking_person_with_100ms_offset_meets_the_acceptance():
    view = in_view_scores(simulated_frames("experiment-2", 100.0), frustum())["in_view"]
    assert view["recall"] >= 0.97
    assert view["static_preservation"] >= 0.995


def test_lidar_only_depth_range_ignores_an_occluder_in_front_and_the_wall_behind():
    frame = make_frame(SceneSpec(occluder=True), with_depth=False)
    detections = truth_detections(frame)
    recall, kept = scores(frame, frustum(grow=False).remove(frame, detections).removed)
    # The LiDAR, higher than the camera, sees more of the legs than the box holds: growing adds them.
    assert recall >= 0.85
    assert kept >= 0.999  # neither the low box in front of the legs nor the wall 3 m behind
    recall, kept = scores(frame, frustum(grow=True).remove(frame, detections).removed)
    assert recall >= 0.97 and kept >= 0.999


def test_growing_does_not_run_into_a_wall_beside_the_person():
    # The person stands 0.2 m from a side wall.
    frame = make_frame(SceneSpec(people=[(3.0, 0.0)], side_wall_y=0.42))
    detections = truth_detections(frame)
    recall, kept = scores(frame, frustum(grow=True).remove(frame, detections).removed)
    assert recall >= 0.97
    ids = frame.ground_truth.point_instance_ids
    removed = frustum(grow=True).remove(frame, detections).removed
    wall = (frame.points[:, 1] > 0.41) & (ids == 0)
    assert np.isin(np.flatnonzero(wall), removed).sum() <= 3


def test_depth_groups_split_at_gaps_and_choose_the_nearest_dominant():
    rng = np.random.default_rng(1)
    person = 3.0 + rng.normal(0, 0.05, 200)
    wall = 6.0 + rng.normal(0, 0.01, 300)
    crumbs = np.array([1.0, 1.02])  # a few samples in front (below min_fraction)
    groups = depth_groups(np.concatenate([person, wall, crumbs]), gap=0.3)
    assert len(groups) == 3
    chosen = object_depth_group(np.concatenate([person, wall, crumbs]), gap=0.3, min_fraction=0.2)
    assert 2.8 < chosen.median < 3.2
    # The size prior tells a thin person from the wall behind even when the wall has more samples.
    thin = object_depth_group(
        np.concatenate([person[:40], wall]), gap=0.3, min_fraction=0.05, max_depth=4.0, expected_depth=3.2
    )
    assert 2.8 < thin.median < 3.2
    # Beyond the farthest an object of the class can be with that box: background, not the object.
    assert object_depth_group(wall, gap=0.3, max_depth=4.0, expected_depth=3.2) is None


def test_local_floor_is_the_top_of_the_lowest_dense_band():
    rng = np.random.default_rng(2)
    floor = np.c_[rng.uniform(-2, 2, (500, 2)), rng.normal(-0.95, 0.01, 500)]
    person = np.c_[rng.normal(0, 0.1, (200, 2)), rng.uniform(-0.95, 0.8, 200)]
    outlier = np.array([[1.0, 1.0, -1.5]])
    points = np.concatenate([floor, person, outlier]).astype(np.float32)
    height = local_floor_height(points, (0.0, 0.0), inner_radius=0.4)
    assert -0.96 < height < -0.93
    # No floor in view around the object: no estimate (rather than the object's own lowest points).
    assert local_floor_height(person.astype(np.float32), (0.0, 0.0), inner_radius=0.4) is None


def test_local_floor_is_not_the_bottom_of_legs_behind_an_occluder():
    """People on a sidewalk behind parked cars: the LiDAR sees them only from 0.7 m up, the floor only
    farther away. The lowest dense band near them is their legs -- points with more points right above
    them -- not the floor."""
    rng = np.random.default_rng(3)
    # Three neighbours' legs in the annulus, seen from 0.7 m above the sidewalk (z = -0.3) up.
    legs = np.concatenate(
        [
            np.c_[rng.normal(x, 0.05, (60, 1)), rng.normal(y, 0.05, (60, 1)), rng.uniform(0.4, 1.3, (60, 1))]
            for x, y in ((0.8, 0.3), (-0.7, 0.6), (0.2, -0.9))
        ]
    )
    # The sidewalk, seen only in the outer part of the annulus.
    sidewalk = np.c_[rng.uniform(1.4, 2.0, (80, 1)), rng.uniform(-2.0, 2.0, (80, 1)), rng.normal(-0.3, 0.01, 80)]
    points = np.concatenate([legs, sidewalk]).astype(np.float32)
    height = local_floor_height(points, (0.0, 0.0), inner_radius=0.4, ceiling=0.5)
    assert height is not None and -0.32 < height < -0.27
    # Without the sidewalk in view, no floor at all (not the legs' bottom at 0.4 m).
    assert local_floor_height(legs.astype(np.float32), (0.0, 0.0), inner_radius=0.4, ceiling=0.5) is None


@pytest.mark.parametrize("strategy", ["frustum", "rgbd-cluster-nn"])  # the latter's frustum fallback
def test_lidar_only_a_person_mostly_hidden_behind_another_gets_their_own_points(strategy):
    """A crowd: the rear person's box (their whole body, as a 3D label or a detector sees it) holds more
    of the front person's points than of their own; both boxes choose the front person first, then the
    rear one, not centred on those points, chooses again behind them."""
    people = [(4.0, 0.0), (5.0, 0.2)]
    frame = make_frame(SceneSpec(people=people), with_depth=False)
    front = next(d for d in truth_detections(frame) if d.instance_id == 1)
    unhidden = truth_detections(make_frame(SceneSpec(people=people[1:]), with_depth=False))[0]
    rear = dataclasses.replace(unhidden, instance_id=2)
    ids = frame.ground_truth.point_instance_ids
    removed = registry_factory("removal", strategy, grow=False).remove(frame, [front, rear]).removed
    rear_points = np.flatnonzero(ids == 2)
    assert len(rear_points) >= 20
    assert np.isin(rear_points, removed).mean() >= 0.9
    recall, kept = scores(frame, removed)
    assert recall >= 0.9 and kept >= 0.999


def test_crowd_separation_costs_at_most_one_choice_more_per_box(monkeypatch):
    """A detector plugin returning hundreds of overlapping boxes must not make a frame quadratic in
    re-choices: each box chooses again at most once, and the person is still removed."""
    from dynfilter.removal import frustum as module

    frame = make_frame(SceneSpec(people=[(4.0, 0.0), (5.0, 0.2)]), with_depth=False)
    person = truth_detections(frame)[0]
    rng = np.random.default_rng(5)
    shifted = [
        dataclasses.replace(person, box=tuple(np.add(person.box, np.repeat(rng.integers(-30, 30, 2), 2))))
        for _ in range(120)
    ]
    duplicates = [dataclasses.replace(person, box=tuple(np.add(person.box, (k % 3, 0, k % 3, 0)))) for k in range(120)]
    real = module.frustum_seeds
    ids = frame.ground_truth.point_instance_ids
    for boxes in (shifted, duplicates):
        calls = []
        monkeypatch.setattr(module, "frustum_seeds", lambda *a, **k: calls.append(1) or real(*a, **k))
        removed = frustum().remove(frame, boxes).removed
        assert len(boxes) < len(calls) <= 2 * len(boxes)
        assert np.isin(np.flatnonzero(ids == 1), removed).mean() >= 0.9
