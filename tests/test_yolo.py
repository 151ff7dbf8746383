"""The ``yolo`` detector on the real YOLOX-Nano model, its options and its errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from test_yolo_decoding import make_constant_model, yolov5_output

from dynfilter.config import build_provider
from dynfilter.errors import InputError, UserError
from dynfilter.image_detection import load_coco_boxes, load_image
from dynfilter.plugins import load_registry
from dynfilter.types import CameraIntrinsics, CameraView, Frame
from dynfilter_detectors.yolo import YoloDetector, YoloParams


@pytest.fixture(scope="module")
def coco(shared_dir):
    root = shared_dir / "data" / "coco_person"
    truth = {}
    for name in ("coco_train.json", "coco_validation.json"):
        truth.update(load_coco_boxes(root / "annotations" / name))
    return root / "images", truth


@pytest.fixture(scope="module")
def yolox():
    return YoloDetector(YoloParams(model="yolox-nano", score_threshold=0.3))


def iou(a, b):
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def frame_of(*images, names=None):
    names = names or [f"cam{i}" for i in range(len(images))]
    views = [
        CameraView(name, image, CameraIntrinsics.from_fov(image.shape[1], image.shape[0], 60.0), np.eye(4), 0.0)
        for name, image in zip(names, images)
    ]
    return Frame(index=0, timestamp=0.0, points=np.empty((0, 3), np.float32), cameras=views)


def test_yolox_nano_finds_the_people_of_a_coco_image(yolox, coco):
    images, truth = coco
    assert yolox.layout.family == "yolox" and yolox.layout.raw_grid
    assert (yolox.input_height, yolox.input_width) == (416, 416)  # read from the model
    image = load_image(images / "000000000328.jpg")  # three people, 357-426 px tall
    found = yolox.detect(frame_of(image, names=["front"]))
    assert {d.camera for d in found} == {"front"} and {d.class_name for d in found} == {"person"}
    for box in truth["000000000328.jpg"]:
        assert max(iou(box, d.box) for d in found) >= 0.7
    height, width = image.shape[:2]
    for d in found:
        x1, y1, x2, y2 = d.box
        assert 0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height


def test_every_camera_of_a_frame_is_detected(yolox, coco):
    images, _ = coco
    a, b = load_image(images / "000000000328.jpg"), load_image(images / "000000000969.jpg")
    found = yolox.detect(frame_of(a, b, names=["front", "back"]))
    alone_a = yolox.detect(frame_of(a, names=["front"]))
    alone_b = yolox.detect(frame_of(b, names=["back"]))
    assert [d for d in found if d.camera == "front"] == alone_a
    assert [d for d in found if d.camera == "back"] == alone_b
    assert len(alone_b) == 2


def test_dynamic_batch_runs_all_cameras_in_one_call(tmp_path):
    path = make_constant_model(tmp_path / "v5.onnx", yolov5_output([(100, 150, 40, 80, 0.9, 0, 0.95)]))
    detector = YoloDetector(YoloParams(model=str(path)))
    assert detector.batch_size is None
    calls = []
    run = detector.session.run
    detector.session.run = lambda names, feeds: calls.append(feeds[detector.input_name].shape) or run(names, feeds)
    image = np.zeros((480, 640, 3), np.uint8)
    found = detector.detect(frame_of(image, image, image))
    assert calls == [(3, 3, 320, 320)]
    assert sorted(d.camera for d in found) == ["cam0", "cam1", "cam2"]


def test_tiles_keep_a_person_cut_by_a_tile_edge_one_box(coco):
    images, truth = coco
    tiled = YoloDetector(YoloParams(score_threshold=0.3, tiles="2x2"))
    # 000000000328: three people 357-426 px tall in a 640x491 image, all cut by the
    # 2x2 tiles' inner edges (x ~ 284-356, y ~ 218-273).
    image = load_image(images / "000000000328.jpg")
    found = tiled.detect(frame_of(image))
    for box in truth["000000000328.jpg"]:
        overlapping = [d for d in found if iou(box, d.box) >= 0.3]
        assert max(iou(box, d.box) for d in overlapping) >= 0.7
    # No half-person boxes: every detection is a whole person or a separate one.
    halves = [d for d in found if 0.1 < max(iou(box, d.box) for box in truth["000000000328.jpg"]) < 0.5]
    assert len(halves) <= 1  # YOLOX-Nano itself finds one two-person box here, tiles or not
    assert tiled.last_timings_ms["views"] == 5


def test_tiles_find_small_people_the_whole_image_misses(coco):
    images, truth = coco
    # 000000000531: eight people, six of them 21-36 px tall.
    image = load_image(images / "000000000531.jpg")
    boxes = truth["000000000531.jpg"]
    plain = YoloDetector(YoloParams(score_threshold=0.3)).detect(frame_of(image))
    tiled = YoloDetector(YoloParams(score_threshold=0.3, tiles="2x2")).detect(frame_of(image))

    def hits(found):
        return sum(max((iou(box, d.box) for d in found), default=0.0) >= 0.5 for box in boxes)

    assert hits(tiled) >= hits(plain) + 3
    assert hits(tiled) >= 6


def test_registry_builds_the_detector_with_defaults():
    entry = load_registry().get("detector", "yolo")
    defaults = {o.name: o.default for o in entry.provider.options}
    assert defaults["providers"] == ["CPUExecutionProvider"] and defaults["classes"] == ["person"]
    detector = entry.provider.create(defaults)
    assert detector.model_path.name == "yolox_nano.onnx"


def test_unavailable_provider_falls_back_to_cpu_with_a_warning():
    with pytest.warns(UserWarning, match="CUDAExecutionProvider is not available"):
        detector = YoloDetector(YoloParams(providers=["CUDAExecutionProvider", "CPUExecutionProvider"]))
    assert detector.session.get_providers() == ["CPUExecutionProvider"]
    with pytest.raises(UserError, match="did you mean 'CPUExecutionProvider'"):
        YoloDetector(YoloParams(providers=["CPUExecutionProvder"]))


def test_threads_option_is_used():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        detector = YoloDetector(YoloParams(intra_op_threads=1))
    assert detector.session.get_session_options().intra_op_num_threads == 1


def test_unknown_class_says_did_you_mean():
    with pytest.raises(UserError, match=r"unknown class 'persn' \(did you mean 'person'\?\)"):
        YoloDetector(YoloParams(classes=["persn"]))


def test_bad_model_files(tmp_path):
    not_onnx = tmp_path / "weights.onnx"
    not_onnx.write_bytes(b"PK\x03\x04 this is a zip, not an ONNX model")
    with pytest.raises(InputError, match="weights.onnx: onnxruntime cannot load it"):
        YoloDetector(YoloParams(model=str(not_onnx)))
    with pytest.raises(InputError, match="missing.onnx does not exist"):
        YoloDetector(YoloParams(model=str(tmp_path / "missing.onnx")))
    with pytest.raises(UserError, match="tiles must be 'none', 'band' or COLSxROWS"):
        YoloDetector(YoloParams(tiles="four"))


def test_bad_images_name_the_camera_and_what_was_found(yolox):
    with pytest.raises(InputError, match=r"camera 'front': image has dtype float32, expected uint8"):
        yolox.detect(frame_of(np.zeros((100, 100, 3), np.float32), names=["front"]))
    with pytest.raises(InputError, match=r"camera 'side': image has shape \(100, 100\), expected H x W x 3"):
        yolox.detect_images([np.zeros((100, 100), np.uint8)], ["side"])
    with pytest.raises(InputError, match=r"image has shape \(100, 100, 4\)"):
        yolox.detect_images([np.zeros((100, 100, 4), np.uint8)])


def test_yolox_nano_finds_the_simulated_corridor_people():
    """The simulator's rendered people are people to YOLOX-Nano (ground-truth boxes as reference)."""
    sensor = build_provider("sensor", "simulated-corridor", preset="experiment-1", frames=3)
    truth_detector = build_provider("detector", "ground-truth")
    yolox = YoloDetector(YoloParams(score_threshold=0.3))
    hits = found_count = truth_count = 0
    for frame in sensor.frames():
        found = yolox.detect(frame)
        truth = [d for d in truth_detector.detect(frame) if d.box[2] - d.box[0] >= 15]  # not edge slivers
        found_count += len(found)
        truth_count += len(truth)
        hits += sum(max((iou(t.box, d.box) for d in found if d.camera == t.camera), default=0) >= 0.5 for t in truth)
    # Measured: 6 of 8 people 15+ px wide found; 6 of the 7 detections match one.
    assert truth_count >= 6
    assert hits / truth_count >= 0.6
    assert hits / max(found_count, 1) >= 0.8
