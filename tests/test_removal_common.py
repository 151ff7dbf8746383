"""Invariants every camera-driven removal strategy keeps (``frustum``, ``rgbd-cluster-nn``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from removal_scenes import (
    INTRINSICS,
    SceneSpec,
    make_frame,
    registry_factory,
    scores,
    simulated_frames,
    truth_detections,
)

from dynfilter.errors import ConfigError, InputError
from dynfilter.types import Detection

STRATEGIES = ("frustum", "rgbd-cluster-nn")


def strategy(name: str, **options):
    return registry_factory("removal", name, **options)


@pytest.fixture(scope="module")
def scene():
    frame = make_frame(SceneSpec(people=[(3.0, 0.0), (4.5, 1.0)]))
    return frame, truth_detections(frame)


def test_registry_offers_the_strategies_and_keeps_none():
    from dynfilter.plugins import load_registry

    names = load_registry().names("removal")
    assert {"none", "frustum", "rgbd-cluster-nn"} <= set(names)


@pytest.mark.parametrize("name", STRATEGIES)
def test_removed_indices_are_sorted_unique_int64_into_the_full_scan(name):
    remover = strategy(name)
    for frame, detections in simulated_frames("experiment-1"):
        result = remover.remove(frame, detections)
        removed = result.removed
        assert removed.dtype == np.int64
        assert np.all(np.diff(removed) > 0)
        assert len(removed) == 0 or (removed[0] >= 0 and removed[-1] < len(frame.points))
        parts = [v for v in result.per_detection.values() if len(v)]
        union = np.unique(np.concatenate(parts)) if parts else np.empty(0, dtype=np.int64)
        np.testing.assert_array_equal(union, removed)
        assert set(result.per_detection) <= set(range(len(detections)))


@pytest.mark.parametrize("name", STRATEGIES)
def test_no_detections_remove_nothing(name, scene):
    frame, _ = scene
    result = strategy(name).remove(frame, [])
    assert len(result.removed) == 0 and result.removed.dtype == np.int64


@pytest.mark.parametrize("name", STRATEGIES)
def test_synthetic_people_are_removed_and_the_rest_kept(name, scene):
    frame, detections = scene
    recall, kept = scores(frame, strategy(name).remove(frame, detections).removed)
    assert recall >= 0.97 and kept >= 0.995


@pytest.mark.parametrize("name", STRATEGIES)
def test_box_partly_outside_the_image_is_clipped(name):
    # The person stands at the left image edge: part of them is outside the view.
    frame = make_frame(SceneSpec(people=[(3.0, 1.95)]))
    (detection,) = truth_detections(frame)
    x1, y1, x2, y2 = detection.box
    assert x1 == 0.0
    wider = dataclasses.replace(detection, box=(-80.0, y1, x2, y2))  # clips back to the tight box
    tight = strategy(name, grow=False).remove(frame, [detection]).removed
    clipped = strategy(name, grow=False).remove(frame, [wider]).removed
    np.testing.assert_array_equal(tight, clipped)
    assert len(tight) > 0


@pytest.mark.parametrize("name", STRATEGIES)
def test_box_wholly_outside_the_image_is_skipped(name, scene):
    frame, detections = scene
    outside = Detection("front", "person", 0.9, (INTRINSICS.width + 10.0, 10.0, INTRINSICS.width + 60.0, 90.0))
    result = strategy(name).remove(frame, [outside])
    assert len(result.removed) == 0


@pytest.mark.parametrize("name", STRATEGIES)
def test_depth_image_of_the_wrong_size_is_a_clear_input_error(name, scene):
    frame, detections = scene
    view = dataclasses.replace(frame.cameras[0], depth=np.zeros((240, 320), dtype=np.float32))
    bad = dataclasses.replace(frame, cameras=[view])
    with pytest.raises(InputError) as error:
        strategy(name).remove(bad, detections)
    message = str(error.value)
    assert "'front'" in message and "(240, 320)" in message and "(480, 640)" in message


@pytest.mark.parametrize("name", STRATEGIES)
def test_missing_extrinsic_is_a_clear_input_error(name, scene):
    frame, detections = scene
    view = dataclasses.replace(frame.cameras[0], T_camera_lidar=None)
    with pytest.raises(InputError, match="front.*T_camera_lidar"):
        strategy(name).remove(dataclasses.replace(frame, cameras=[view]), detections)


@pytest.mark.parametrize("name", STRATEGIES)
def test_detection_on_an_unknown_camera_is_a_clear_input_error(name, scene):
    frame, detections = scene
    stray = dataclasses.replace(detections[0], camera="left")
    with pytest.raises(InputError, match="'left'.*\\['front'\\]"):
        strategy(name).remove(frame, [stray])


@pytest.mark.parametrize("name", STRATEGIES)
def test_mask_of_the_wrong_shape_is_a_clear_input_error(name, scene):
    frame, detections = scene
    bad = dataclasses.replace(detections[0], mask=np.ones((10, 10), dtype=bool))
    with pytest.raises(InputError, match="mask.*\\(10, 10\\).*\\(480, 640\\)"):
        strategy(name).remove(frame, [bad])


@pytest.mark.parametrize("name", STRATEGIES)
def test_instance_mask_replaces_the_box(name, scene):
    frame, detections = scene
    detection = detections[0]
    x1, y1, x2, y2 = (int(v) for v in detection.box)
    # Only the left half of the person's mask: points projecting into the right half are not matched.
    half = np.zeros((INTRINSICS.height, INTRINSICS.width), dtype=bool)
    half[y1:y2, x1 : (x1 + x2) // 2] = True
    masked = dataclasses.replace(detection, mask=half & (frame.cameras[0].gt_instance_ids == detection.instance_id))
    from dynfilter.projection import project_points

    view = frame.cameras[0]
    projection = project_points(frame.points, view.T_camera_lidar, view.intrinsics)
    removed = strategy(name, grow=False).remove(frame, [masked]).removed
    columns = projection.uv[removed, 0]
    assert len(removed) > 10
    # frustum: exactly the mask; rgbd: the mask's RGB-D points matched within match_radius (0.15 m).
    slack = 0 if name == "frustum" else INTRINSICS.fx * 0.2 / 3.0
    assert columns.max() < (x1 + x2) / 2 + slack


@pytest.mark.parametrize("name", STRATEGIES)
def test_class_names_are_not_hard_coded(name, scene):
    frame, detections = scene
    as_robot = [dataclasses.replace(d, class_name="Robot") for d in detections]
    remover = strategy(name, class_sizes=["robot=0.8x0.8x2.0"])
    recall, kept = scores(frame, remover.remove(frame, as_robot).removed)
    assert recall >= 0.97 and kept >= 0.995
    # A class without a size prior gets the default size.
    recall, _ = scores(frame, strategy(name).remove(frame, as_robot).removed)
    assert recall >= 0.97


def test_bad_class_sizes_are_config_errors():
    with pytest.raises(ConfigError, match="class_sizes"):
        strategy("frustum", class_sizes=["person:0.8x0.8x2.0"])
    with pytest.raises(ConfigError, match="WIDTHxLENGTHxHEIGHT"):
        strategy("frustum", class_sizes=["person=0.8x2.0"])


@pytest.mark.parametrize("name", STRATEGIES)
def test_four_cameras_remove_the_union_counting_shared_points_once(name):
    frames = simulated_frames("walkers", 0.0, 4, 6)
    for frame, detections in frames[-2:]:
        all_cameras = strategy(name, compensate_motion=False).remove(frame, detections).removed
        per_camera = [
            strategy(name, compensate_motion=False)
            .remove(frame, [d for d in detections if d.camera == view.name])
            .removed
            for view in frame.cameras
        ]
        np.testing.assert_array_equal(all_cameras, np.unique(np.concatenate(per_camera)))
        assert len({d.camera for d in detections}) >= 2


@pytest.mark.parametrize("name", STRATEGIES)
def test_duplicated_points_are_removed_together(name, scene):
    frame, detections = scene
    doubled = dataclasses.replace(frame, points=np.concatenate([frame.points, frame.points]))
    removed = strategy(name).remove(doubled, detections).removed
    n = len(frame.points)
    first, second = removed[removed < n], removed[removed >= n] - n
    np.testing.assert_array_equal(first, second)
