"""The ground-truth detector: boxes and masks from instance images or labelled detections."""

from __future__ import annotations

import numpy as np

from dynfilter.plugins import load_registry
from dynfilter.types import CameraIntrinsics, CameraView, Detection, Frame, GroundTruth


def make_detector(**options):
    entry = load_registry().get("detector", "ground-truth")
    defaults = {option.name: option.default for option in entry.provider.options}
    return entry.provider.create({**defaults, **options})


def frame_with(ids: np.ndarray, classes: dict[int, str], detections=None, cameras=("front",)) -> Frame:
    h, w = ids.shape
    intrinsics = CameraIntrinsics.from_fov(w, h, 70.0)
    views = [
        CameraView(name, np.zeros((h, w, 3), np.uint8), intrinsics, np.eye(4), 0.0, gt_instance_ids=ids)
        for name in cameras
    ]
    return Frame(
        0,
        0.0,
        np.zeros((0, 3), np.float32),
        cameras=views,
        ground_truth=GroundTruth(instance_classes=classes, detections=detections),
    )


def test_one_tight_box_per_instance():
    ids = np.zeros((40, 60), np.int32)
    ids[5:15, 10:20] = 3
    ids[20:38, 30:35] = 7
    ids[0, 0] = 9  # a cart, not reported by default
    detections = make_detector(min_pixels=1).detect(frame_with(ids, {3: "person", 7: "person", 9: "cart"}))
    by_id = {d.instance_id: d for d in detections}
    assert set(by_id) == {3, 7}
    assert by_id[3].box == (10.0, 5.0, 20.0, 15.0)
    assert by_id[7].box == (30.0, 20.0, 35.0, 38.0)
    assert all(d.score == 1.0 and d.class_name == "person" and d.camera == "front" for d in detections)
    assert all(d.mask is None for d in detections)


def test_classes_min_pixels_and_masks():
    ids = np.zeros((20, 20), np.int32)
    ids[2:4, 2:4] = 1  # 4 pixels
    ids[10:20, 5:15] = 2  # 100 pixels
    frame = frame_with(ids, {1: "person", 2: "cart"})
    assert make_detector(min_pixels=10).detect(frame) == []
    detections = make_detector(classes=["person", "cart"], min_pixels=3, masks=True).detect(frame)
    assert sorted(d.class_name for d in detections) == ["cart", "person"]
    for d in detections:
        np.testing.assert_array_equal(d.mask, ids == d.instance_id)


def test_labelled_detections_are_used_when_present():
    labelled = [
        Detection("front", "person", 1.0, (1, 2, 3, 4)),
        Detection("left", "person", 1.0, (5, 6, 7, 8)),
        Detection("front", "car", 1.0, (0, 0, 1, 1)),
    ]
    ids = np.ones((10, 10), np.int32)  # ignored: labels win
    detections = make_detector().detect(frame_with(ids, {1: "person"}, detections=labelled))
    assert detections == [labelled[0]]


def test_empty_frames_give_no_detections():
    detector = make_detector()
    assert detector.detect(frame_with(np.zeros((10, 10), np.int32), {})) == []
    assert detector.detect(Frame(0, 0.0, np.zeros((0, 3), np.float32))) == []


def test_boxes_cover_every_instance_pixel_on_the_simulator():
    entry = load_registry().get("sensor", "simulated-corridor")
    defaults = {option.name: option.default for option in entry.provider.options}
    sensor = entry.provider.create(
        {**defaults, "preset": "experiment-2", "frames": 2, "cameras": 4, "image_width": 320, "image_height": 240}
    )
    detector = make_detector(min_pixels=1, masks=True)
    found = 0
    for frame in sensor.frames():
        detections = detector.detect(frame)
        for view in frame.cameras:
            ids = view.gt_instance_ids
            mine = [d for d in detections if d.camera == view.name]
            assert {d.instance_id for d in mine} == set(np.unique(ids[ids > 0]).tolist())
            for d in mine:
                rows, cols = np.nonzero(ids == d.instance_id)
                x1, y1, x2, y2 = d.box
                assert cols.min() == x1 and cols.max() + 1 == x2 and rows.min() == y1 and rows.max() + 1 == y2
                assert d.mask.sum() == len(rows)
                found += 1
    assert found >= 3
