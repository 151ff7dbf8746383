"""``detect_images``: any detector on image files; rows, JSON, drawings; box scoring helpers."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dynfilter.errors import InputError
from dynfilter.image_detection import (
    IMAGE_CAMERA,
    detect_images,
    format_table,
    image_frame,
    load_coco_boxes,
    load_image,
    load_kitti_tracking_boxes,
    match_boxes,
    recall_at_precision,
)
from dynfilter.types import Detection
from dynfilter_detectors.yolo import YoloDetector, YoloParams


class CentreBox:
    """A detector that is not YOLO: one box in the middle of every camera image."""

    def __init__(self):
        self.frames = []

    def detect(self, frame):
        self.frames.append(frame)
        found = []
        for view in frame.cameras:
            h, w = view.image.shape[:2]
            found.append(Detection(view.name, "person", 0.5, (w / 4, h / 4, 3 * w / 4, 3 * h / 4)))
        return found


def test_any_detector_runs_on_one_camera_frames(tmp_path):
    image = np.zeros((60, 80, 3), np.uint8)
    image[:, :, 0] = 255  # red in RGB
    cv2.imwrite(str(tmp_path / "red.png"), image[:, :, ::-1])
    detector = CentreBox()
    rows = detect_images(detector, [tmp_path / "red.png"])
    (frame,) = detector.frames
    view = frame.cameras[0]
    assert view.name == IMAGE_CAMERA and frame.points.shape == (0, 3) and frame.points.dtype == np.float32
    assert view.image[0, 0].tolist() == [255, 0, 0]  # loaded as RGB
    assert (view.intrinsics.width, view.intrinsics.height) == (80, 60)
    assert rows == [
        {
            "file": str(tmp_path / "red.png"),
            "camera": "image",
            "class": "person",
            "score": 0.5,
            "box": [20.0, 15.0, 60.0, 45.0],
        }
    ]


def test_yolo_rows_json_and_drawings(shared_dir, tmp_path):
    images = shared_dir / "data" / "coco_person" / "images"
    paths = [images / "000000000328.jpg", images / "000000000969.jpg"]
    rows = detect_images(
        YoloDetector(YoloParams(score_threshold=0.3)),
        paths,
        json_out=tmp_path / "out" / "d.json",
        draw_dir=tmp_path / "drawn",
    )
    assert {r["file"] for r in rows} == {str(p) for p in paths}
    assert sum(r["file"].endswith("969.jpg") for r in rows) == 2
    written = json.loads((tmp_path / "out" / "d.json").read_text())
    assert written["detections"] == rows
    assert [i["width"] for i in written["images"]] == [640, 425]
    drawn = load_image(tmp_path / "drawn" / "000000000328.png")
    original = load_image(paths[0])
    assert drawn.shape == original.shape and (drawn != original).any()
    table = format_table(rows)
    assert table.splitlines()[0].split() == ["file", "class", "score", "x1", "y1", "x2", "y2"]
    assert len(table.splitlines()) == len(rows) + 1


def test_folders_stand_for_their_images_and_bad_files_are_named(tmp_path):
    for name in ("b.png", "a.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((10, 10, 3), np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    detector = CentreBox()
    rows = detect_images(detector, [tmp_path])
    assert [r["file"] for r in rows] == [str(tmp_path / "a.png"), str(tmp_path / "b.png")]
    (tmp_path / "broken.png").write_bytes(b"\x89PNG but not really")
    with pytest.raises(InputError, match="broken.png cannot be read"):
        detect_images(detector, [tmp_path / "broken.png"])
    with pytest.raises(InputError, match="nothing.jpg does not exist"):
        detect_images(detector, [tmp_path / "nothing.jpg"])
    with pytest.raises(InputError, match="holds no images"):
        (tmp_path / "empty").mkdir()
        detect_images(detector, [tmp_path / "empty"])


def test_image_frame_has_no_points():
    frame = image_frame(np.zeros((30, 40, 3), np.uint8), index=7)
    assert frame.index == 7 and frame.points.shape == (0, 3) and frame.cameras[0].name == "image"


def test_box_matching_and_recall_at_precision():
    truth = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 0, 31, 10], [50, 50, 60, 60]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    matched = match_boxes([(boxes, scores, truth)])
    assert matched.true_positive.tolist() == [True, False, True, False]  # the duplicate is a miss
    assert matched.at(0.7) == (1.0, 2 / 3, 3)
    best = recall_at_precision(matched, 0.6)
    assert best["recall"] == 1.0 and best["threshold"] == 0.7
    # A detection inside an ignore region (a cyclist, DontCare) is not counted at all.
    ignored = match_boxes([(boxes, scores, truth, np.array([[45, 45, 70, 70]]))])
    assert len(ignored.scores) == 3


def test_ground_truth_readers(shared_dir):
    coco = load_coco_boxes(shared_dir / "data" / "coco_person" / "annotations" / "coco_validation.json")
    assert len(coco) == 10 and sum(len(b) for b in coco.values()) == 31
    label = shared_dir / "data" / "kitti_tracking_mini" / "label_02" / "0016.txt"
    people = load_kitti_tracking_boxes(label, [2, 7, 12])
    assert [len(people[f]) for f in (2, 7, 12)] == [8, 8, 8]
    with pytest.raises(InputError, match="not a readable COCO annotation file"):
        load_coco_boxes(label)
