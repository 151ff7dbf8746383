"""Moving clusters no camera saw (dynfilter.removal.moving_objects).

On the simulated corridor (preset ``walkers``): the walker overtaking the robot
from behind and the one following it are removed before any camera sees them;
standing people no camera saw, and static things, are never removed.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_removal_tracking import removed_mask, simulated_steps

from dynfilter.geometry import yaw_transform
from dynfilter.removal.moving_objects import MovingObjectFilter, MovingParams, RangeImage
from dynfilter.types import STATIC_ID, Frame, GroundTruth, RemovalResult, TrackRecord

#: Instances of the ``walkers`` preset: three standing, an overtaker (from behind, right),
#: one meeting the robot (from ahead, left) and one following a few metres behind.
STANDING = (1, 2, 3)
OVERTAKER, FOLLOWER = 4, 6


def moving_filter(**overrides) -> MovingObjectFilter:
    return MovingObjectFilter(MovingParams(**overrides))


@pytest.fixture(scope="module")
def steps():
    return simulated_steps()


@pytest.fixture(scope="module")
def lidar_only(steps):
    """The filter alone, without any camera removal: what it finds is what it found itself."""
    moving = moving_filter()
    return [moving.update(step.frame, RemovalResult.nothing()) for step in steps]


def test_result_contract(steps, lidar_only):
    """Every moving cluster is a TrackRecord (LiDAR frame, float64 3-vectors) with its free-space share."""
    flagged = 0
    for _step, result in zip(steps, lidar_only):
        assert result.removed.dtype == np.int64 and np.all(np.diff(result.removed) > 0)
        assert result.tracks == [] and result.camera_tracks == []
        for cluster in result.moving_clusters:
            flagged += 1
            assert isinstance(cluster, TrackRecord) and cluster.class_name == "moving"
            assert not cluster.seeded_by_camera and 0.0 <= cluster.free_fraction <= 1.0
            for vector in (cluster.centroid, cluster.extent, cluster.velocity):
                assert vector.shape == (3,) and vector.dtype == np.float64
            assert cluster.points.dtype == np.int64
            assert len(cluster.points) > 0 and np.all(np.isin(cluster.points, result.removed))
    assert flagged > 0


def test_walkers_behind_the_robot_are_removed_before_any_camera_sees_them(steps, lidar_only):
    """Out of view, after a short warm-up (the tracks need a second to prove they move)."""
    for instance, start in ((OVERTAKER, 12), (FOLLOWER, 25)):
        removed = total = 0
        for step, result in zip(steps, lidar_only):
            ids = step.frame.ground_truth.point_instance_ids
            mine = (ids == instance) & ~step.in_view
            if step.frame.index < start or mine.sum() < 20:
                continue
            removed += int((removed_mask(result, len(ids)) & mine).sum())
            total += int(mine.sum())
        assert total > 1000
        assert removed / total >= 0.8, f"instance {instance}: {removed}/{total}"


def test_standing_people_and_static_things_are_never_removed(steps, lidar_only):
    """A person standing still is static in the scene: without a camera they stay, as do pillars."""
    standing_removed = standing_total = static_removed = static_total = 0
    for step, result in zip(steps, lidar_only):
        ids = step.frame.ground_truth.point_instance_ids
        mask = removed_mask(result, len(ids))
        standing = np.isin(ids, STANDING)
        standing_removed += int((mask & standing).sum())
        standing_total += int(standing.sum())
        static = ids == STATIC_ID
        static_removed += int((mask & static).sum())
        static_total += int(static.sum())
    assert standing_removed / standing_total < 0.01
    assert static_removed / static_total < 0.0005


def test_without_odometry_it_does_nothing_unless_asked(steps):
    """Scan alignment alone cannot tell walkers from walls in a corridor: no odometry, no removal."""
    from dataclasses import replace

    moving = moving_filter()
    camera = RemovalResult(np.array([3, 5], dtype=np.int64))
    for step in steps[:15]:
        result = moving.update(replace(step.frame, odometry=None), camera)
        assert result.removed.tolist() == [3, 5] and result.moving_clusters == []


def test_range_image_free_space():
    """A point lies in free space where the previous scan saw farther, not where it saw the same."""
    azimuth = np.radians(np.arange(0, 360, 0.4))
    elevation = np.radians(np.arange(-15, 16, 2.0))
    a, e = np.meshgrid(azimuth, elevation)
    directions = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    wall = (directions * 5.0).astype(np.float32)  # everything 5 m away
    image = RangeImage(wall, azimuth_resolution=0.4, elevation_resolution=1.0)
    ahead = np.array([[3.0, 0.0, 0.0], [5.0, 0.0, 0.0], [6.0, 0.0, 0.0], [3.0, 0.0, 2.5]], dtype=np.float32)
    # 3 m ahead: free (seen past); on the wall: not free; behind it: occluded; above the scanned band: unknown.
    assert image.free(ahead, margin=0.3).tolist() == [True, False, False, False]


def test_a_box_moving_across_an_empty_room_is_removed_and_a_still_one_is_not():
    """Synthetic scans: one person-sized box walks at 1 m/s, another stands; the floor is flat."""
    rng = np.random.default_rng(0)
    moving = moving_filter()
    floor = np.column_stack([rng.uniform(-10, 10, 6000), rng.uniform(-10, 10, 6000), np.full(6000, -0.95)])

    def box(x, y, n=300):
        return np.column_stack(
            [x + rng.uniform(-0.2, 0.2, n), y + rng.uniform(-0.15, 0.15, n), rng.uniform(-0.9, 0.75, n)]
        )

    walker_removed = still_removed = 0
    for index in range(30):
        walker = box(-4.0 + 0.1 * index, 2.0)
        still = box(3.0, -2.0)
        points = np.concatenate([floor, walker, still]).astype(np.float32)
        ids = np.concatenate([np.zeros(len(floor)), np.ones(len(walker)), np.full(len(still), 2)])
        frame = Frame(
            index,
            0.1 * index,
            points,
            odometry=yaw_transform(0.0, 0.0, 0.0),
            ground_truth=GroundTruth(point_instance_ids=ids.astype(np.int32)),
        )
        result = moving.update(frame, RemovalResult.nothing())
        mask = removed_mask(result, len(points))
        if index >= 15:
            walker_removed += int(mask[ids == 1].all())
        still_removed += int(mask[ids == 2].sum())
        assert not mask[ids == 0].any()
    assert walker_removed >= 14
    assert still_removed == 0
