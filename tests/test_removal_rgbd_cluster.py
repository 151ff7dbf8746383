"""Strategy ``rgbd-cluster-nn`` (the paper's method): RGB-D cluster in the box, NN-matched to the LiDAR."""

from __future__ import annotations

import dataclasses
import logging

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

from dynfilter.removal.rgbd_cluster import match_clusters


def rgbd(**options):
    return registry_factory("removal", "rgbd-cluster-nn", **options)


def test_experiment_1_people_removed_static_kept():
    view = in_view_scores(simulated_frames("experiment-1"), rgbd())["in_view"]
    assert view["recall"] >= 0.95
    assert view["static_preservation"] >= 0.99
    assert view["precision"] >= 0.95


def test_experiment_2_walking_person_with_100ms_offset_meets_the_acceptance():
    view = in_view_scores(simulated_frames("experiment-2", 100.0), rgbd())["in_view"]
    assert view["recall"] >= 0.97
    assert view["static_preservation"] >= 0.995


def test_without_growing_the_matching_alone_finds_the_people():
    view = in_view_scores(simulated_frames("experiment-1"), rgbd(grow=False))["in_view"]
    assert view["recall"] >= 0.95 and view["static_preservation"] >= 0.99


@pytest.mark.parametrize("voxel", [0.0, 0.005])
def test_lidar_voxel_size_below_the_point_spacing_changes_nothing(voxel):
    frame = make_frame(SceneSpec(people=[(3.0, 0.0), (4.5, 1.0)]))
    detections = truth_detections(frame)
    reference = rgbd(lidar_voxel_size=0.0).remove(frame, detections).removed
    np.testing.assert_array_equal(rgbd(lidar_voxel_size=voxel).remove(frame, detections).removed, reference)


def test_reported_indices_follow_the_input_order_whatever_the_downsampling():
    frame = make_frame(SceneSpec(people=[(3.0, 0.0)]))
    detections = truth_detections(frame)
    order = np.random.default_rng(3).permutation(len(frame.points))
    shuffled = dataclasses.replace(
        frame,
        points=frame.points[order],
        ground_truth=dataclasses.replace(
            frame.ground_truth, point_instance_ids=frame.ground_truth.point_instance_ids[order]
        ),
    )
    for voxel in (0.0, 0.1, 0.3):
        removed = rgbd(lidar_voxel_size=voxel).remove(frame, detections).removed
        removed_shuffled = rgbd(lidar_voxel_size=voxel).remove(shuffled, detections).removed
        # Voxel centroids do not depend on the points' order: the same points are removed.
        np.testing.assert_array_equal(np.sort(order[removed_shuffled]), removed)
        recall, kept = scores(frame, removed)
        assert recall >= 0.97 and kept >= 0.99


def test_match_clusters_reports_every_point_within_the_radius():
    rng = np.random.default_rng(4)
    points = rng.uniform(-3, 3, (5000, 3)).astype(np.float32)
    cluster = rng.uniform(-0.5, 0.5, (300, 3)).astype(np.float32)
    from scipy.spatial import cKDTree

    expected = np.flatnonzero(cKDTree(cluster).query(points, distance_upper_bound=0.2)[0] <= 0.2)
    got = match_clusters(points, {7: cluster}, radius=0.2, voxel_size=0.0)[7]
    np.testing.assert_array_equal(np.sort(got), expected)
    # With voxels: every matched point's voxel has a point within reach, and all exact matches are kept.
    coarse = match_clusters(points, {7: cluster}, radius=0.2, voxel_size=0.1)[7]
    assert len(coarse) > 0.8 * len(expected)


def test_camera_without_depth_falls_back_to_the_frustum_and_says_so_once(caplog):
    frame = make_frame(SceneSpec(occluder=True), with_depth=False)
    detections = truth_detections(frame)
    remover = rgbd()
    with caplog.at_level(logging.WARNING, logger="dynfilter.removal.rgbd_cluster"):
        removed = remover.remove(frame, detections).removed
        remover.remove(frame, detections)
    assert sum("no depth image" in r.getMessage() for r in caplog.records) == 1
    expected = registry_factory("removal", "frustum").remove(frame, detections).removed
    np.testing.assert_array_equal(removed, expected)
    recall, kept = scores(frame, removed)
    assert recall >= 0.9 and kept >= 0.999


def test_people_beyond_the_depth_cameras_range_are_removed_from_the_lidar():
    frame = make_frame(SceneSpec(people=[(12.0, 0.0)], wall_x=16.0))
    assert (frame.cameras[0].depth > 10.0).any()  # the raycast depth has no range limit...
    remover = rgbd(max_depth=9.0)  # ...the L515 has: nothing in the box within range
    recall, kept = scores(frame, remover.remove(frame, truth_detections(frame)).removed)
    assert recall >= 0.9 and kept >= 0.999
