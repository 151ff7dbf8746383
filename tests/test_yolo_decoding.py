"""Output layouts: each family decoded from a small ONNX model that emits known boxes in its layout."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from dynfilter.errors import InputError
from dynfilter_detectors.yolo import YoloDetector, YoloParams, letterbox
from dynfilter_detectors.yolo_decoding import (
    LayoutError,
    decode,
    decode_yolox_raw,
    nms,
    resolve_layout,
    yolox_grid_count,
)

SIZE = 320  # model input of the synthetic models
GRID = yolox_grid_count(SIZE, SIZE)  # 2100
PERSON, CAR = 0, 2


def make_constant_model(path, output: np.ndarray, *, batch="N", size: int = SIZE, metadata: dict | None = None):
    """An ONNX model whose output is ``output`` (1 x ...) broadcast over the batch.

    The input is used through a cheap ReduceMean * 0 so the graph is a real one
    with a real input; the result does not depend on the image.
    """
    nodes = [
        helper.make_node(
            "Constant", [], ["constant"], value=numpy_helper.from_array(output.astype(np.float32), "value")
        ),
        helper.make_node("ReduceMean", ["images"], ["mean"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Reshape", ["mean", "shape"], ["mean3"]),
        helper.make_node("Mul", ["mean3", "zero"], ["nothing"]),
        helper.make_node("Add", ["constant", "nothing"], ["output"]),
    ]
    initializers = [
        numpy_helper.from_array(np.zeros(1, np.float32), "zero"),
        numpy_helper.from_array(np.array([-1, 1, 1], np.int64), "shape"),
    ]
    graph = helper.make_graph(
        nodes,
        "constant-yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [batch, 3, size, size])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [batch, *output.shape[1:]])],
        initializer=initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def yolov5_output(rows: list[tuple], n: int = 3 * GRID) -> np.ndarray:
    """1 x N x 85 decoded rows: (cx, cy, w, h, obj, class_id, class_score) in input pixels."""
    out = np.zeros((1, n, 85), np.float32)
    out[0, :, 2:4] = 10.0
    for i, (cx, cy, w, h, obj, cls, score) in enumerate(rows):
        out[0, i, :5] = (cx, cy, w, h, obj)
        out[0, i, 5 + cls] = score
    return out


def yolov8_output(rows: list[tuple], n: int = GRID) -> np.ndarray:
    """1 x 84 x N decoded columns: (cx, cy, w, h, class_id, class_score)."""
    out = np.zeros((1, 84, n), np.float32)
    for i, (cx, cy, w, h, cls, score) in enumerate(rows):
        out[0, :4, i] = (cx, cy, w, h)
        out[0, 4 + cls, i] = score
    return out


def to_image_box(cx, cy, w, h, image_w, image_h, *, centred: bool):
    """Where a box in model-input pixels lands in the original image (the letterbox inverted)."""
    scale = min(SIZE / image_w, SIZE / image_h)
    dx = (SIZE - round(image_w * scale)) // 2 if centred else 0
    dy = (SIZE - round(image_h * scale)) // 2 if centred else 0
    return np.array(
        [(cx - w / 2 - dx) / scale, (cy - h / 2 - dy) / scale, (cx + w / 2 - dx) / scale, (cy + h / 2 - dy) / scale]
    )


def run(detector, image_w=640, image_h=480):
    image = np.full((image_h, image_w, 3), 90, np.uint8)
    return detector.detect_images([image])[0]


def test_yolov5_layout_decodes_known_boxes(tmp_path):
    rows = [
        (100, 150, 40, 80, 0.9, PERSON, 0.95),  # person, score 0.855
        (102, 151, 40, 80, 0.9, PERSON, 0.80),  # its duplicate: NMS drops it
        (250, 200, 60, 50, 0.9, CAR, 0.90),  # a car: not a kept class
        (50, 60, 20, 30, 0.2, PERSON, 0.9),
    ]  # score 0.18, below the threshold
    path = make_constant_model(tmp_path / "v5.onnx", yolov5_output(rows))
    detector = YoloDetector(YoloParams(model=str(path), score_threshold=0.3))
    assert detector.layout.family == "yolov5" and not detector.layout.raw_grid
    found = run(detector)
    assert len(found) == 1
    expected = to_image_box(100, 150, 40, 80, 640, 480, centred=True)
    np.testing.assert_allclose(found[0].box, expected, atol=0.5)
    assert found[0].class_name == "person"
    assert found[0].score == pytest.approx(0.855, abs=1e-4)

    with_cars = YoloDetector(YoloParams(model=str(path), score_threshold=0.3, classes=["person", "car"]))
    assert sorted(d.class_name for d in run(with_cars)) == ["car", "person"]


def test_yolov8_layout_decodes_known_boxes(tmp_path):
    rows = [(160, 120, 50, 100, PERSON, 0.7), (40, 300, 30, 60, PERSON, 0.6), (200, 200, 80, 80, CAR, 0.9)]
    path = make_constant_model(tmp_path / "v8.onnx", yolov8_output(rows))
    detector = YoloDetector(YoloParams(model=str(path), score_threshold=0.3))
    assert detector.layout.family == "yolov8" and detector.layout.channels_first
    found = sorted(run(detector, 480, 640), key=lambda d: -d.score)
    assert [round(d.score, 3) for d in found] == [0.7, 0.6]
    np.testing.assert_allclose(found[0].box, to_image_box(160, 120, 50, 100, 480, 640, centred=True), atol=0.5)
    # Boxes are clipped to the image: the second one hangs over the padding at the bottom.
    second = to_image_box(40, 300, 30, 60, 480, 640, centred=True)
    assert found[1].box[3] == pytest.approx(min(second[3], 640.0))
    assert all(0 <= v <= 640 for d in found for v in d.box)


def yolox_raw_output(cells: list[tuple]) -> np.ndarray:
    """1 x GRID x 85 raw YOLOX rows: (stride, gx, gy, cx, cy, w, h, score) placed in that cell."""
    out = np.zeros((1, GRID, 85), np.float32)
    offset = {}
    start = 0
    for stride in (8, 16, 32):
        offset[stride] = start
        start += (SIZE // stride) ** 2
    for stride, gx, gy, cx, cy, w, h, score in cells:
        row = offset[stride] + gy * (SIZE // stride) + gx
        out[0, row, :4] = (cx / stride - gx, cy / stride - gy, np.log(w / stride), np.log(h / stride))
        out[0, row, 4] = 1.0
        out[0, row, 5 + PERSON] = score
    return out


def test_yolox_raw_layout_is_grid_decoded(tmp_path):
    cells = [(8, 10, 5, 84.0, 46.0, 40.0, 90.0, 0.9), (32, 3, 4, 100.0, 150.0, 60.0, 60.0, 0.8)]
    raw = yolox_raw_output(cells)
    decoded = decode_yolox_raw(raw[0], SIZE, SIZE)
    row = 5 * 40 + 10
    np.testing.assert_allclose(decoded[row, :4], [84.0, 46.0, 40.0, 90.0], rtol=1e-5)

    path = make_constant_model(tmp_path / "yolox.onnx", raw, batch=1)
    detector = YoloDetector(YoloParams(model=str(path), score_threshold=0.3))
    assert detector.layout.family == "yolox" and detector.layout.raw_grid
    assert detector.layout.bgr and not detector.layout.centred
    found = sorted(run(detector, 640, 400), key=lambda d: -d.score)
    assert len(found) == 2
    np.testing.assert_allclose(found[0].box, to_image_box(84, 46, 40, 90, 640, 400, centred=False), atol=0.5)
    np.testing.assert_allclose(found[1].box, to_image_box(100, 150, 60, 60, 640, 400, centred=False), atol=0.5)


def test_auto_tells_decoded_yolox_from_raw_and_from_yolov5(tmp_path):
    """1xNx85 three ways: raw YOLOX (N = grid), decoded YOLOX (N = grid), YOLOv5 (N = 3 x grid)."""
    decoded = yolov5_output([(100, 150, 40, 80, 0.9, PERSON, 0.95)] * 1, n=GRID)
    decoded[0, :, 0] = np.linspace(0, SIZE, GRID)  # centres spread over the input, as decoded ones are
    decoded[0, :, 1] = np.linspace(0, SIZE, GRID)[::-1]
    decoded[0, 0, :2] = (100, 150)
    path = make_constant_model(tmp_path / "yolox_decoded.onnx", decoded)
    layout = YoloDetector(YoloParams(model=str(path))).layout
    assert (layout.family, layout.raw_grid, layout.bgr) == ("yolox", False, True)

    v5 = YoloDetector(YoloParams(model=str(make_constant_model(tmp_path / "v5.onnx", yolov5_output([]))))).layout
    assert (v5.family, v5.raw_grid, v5.bgr) == ("yolov5", False, False)

    raw = YoloDetector(YoloParams(model=str(make_constant_model(tmp_path / "raw.onnx", yolox_raw_output([]))))).layout
    assert (raw.family, raw.raw_grid) == ("yolox", True)


def test_family_option_overrides_auto(tmp_path):
    path = make_constant_model(tmp_path / "v5.onnx", yolov5_output([(100, 150, 40, 80, 0.9, PERSON, 0.95)]))
    assert YoloDetector(YoloParams(model=str(path), family="yolov5")).layout.family == "yolov5"
    with pytest.raises(InputError, match=r"yolox expects N = 2100 rows"):
        YoloDetector(YoloParams(model=str(path), family="yolox"))
    with pytest.raises(InputError, match=r"yolov8 expects output 1x\(4\+C\)xN"):
        YoloDetector(YoloParams(model=str(path), family="yolov8"))


def test_unknown_layout_names_the_shapes(tmp_path):
    path = make_constant_model(tmp_path / "nms_end2end.onnx", np.zeros((1, 300, 6), np.float32))
    with pytest.raises(InputError) as error:
        YoloDetector(YoloParams(model=str(path)))
    message = str(error.value)
    assert "nms_end2end.onnx" in message and "output ['N', 300, 6]" in message
    assert "1x84xN" in message and "family" in message


def test_resolve_layout_without_a_probe_and_bad_family():
    assert resolve_layout((1, 3, 416, 416), (1, 3549, 85)).raw_grid
    assert resolve_layout((1, 3, 640, 640), (1, 25200, 85)).family == "yolov5"
    assert resolve_layout((1, 3, 640, 640), (1, 84, 8400)).family == "yolov8"
    assert resolve_layout((1, 3, 640, 640), (1, 6, 8400), num_classes=2).num_classes == 2
    with pytest.raises(LayoutError, match="unknown model family"):
        resolve_layout((1, 3, 416, 416), (1, 3549, 85), family="yolov9")


def test_decode_folds_objectness_into_class_scores():
    layout = resolve_layout((1, 3, SIZE, SIZE), (1, 3 * GRID, 85))
    out = yolov5_output([(10, 20, 4, 8, 0.5, CAR, 0.8)])[0]
    boxes, scores = decode(out, layout, SIZE, SIZE)
    np.testing.assert_allclose(boxes[0], [8, 16, 12, 24])
    assert scores[0, CAR] == pytest.approx(0.4)


def test_nms_keeps_classes_apart():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10], [50, 50, 60, 60]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    assert nms(boxes, scores, 0.45).tolist() == [0, 3]
    assert sorted(nms(boxes, scores, 0.45, np.array([0, 0, 1, 0])).tolist()) == [0, 2, 3]


def test_letterbox_places_the_image_per_contract():
    image = np.zeros((100, 200, 3), np.uint8)
    top_left, box = letterbox(image, 416, 416, centred=False)
    assert box.scale_x == pytest.approx(416 / 200) and (box.dx, box.dy) == (0, 0)
    assert (top_left[:208] == 0).all() and (top_left[208:] == 114).all()
    centred, box = letterbox(image, 416, 416, centred=True)
    assert box.dy == (416 - 208) // 2 and (centred[: box.dy] == 114).all()


def test_dynamic_input_takes_the_metadata_size_and_class_names(tmp_path):
    """An Ultralytics-style export: dynamic H x W, ``imgsz`` and ``names`` in the metadata."""
    out = yolov8_output([(160, 120, 50, 100, 1, 0.7)], n=GRID)[:, :6]  # 2 classes: 4 + 2 rows
    path = make_constant_model(
        tmp_path / "custom.onnx",
        out,
        size="S",
        metadata={"imgsz": "[320, 320]", "names": "{0: 'forklift', 1: 'worker'}"},
    )
    detector = YoloDetector(YoloParams(model=str(path), classes=["worker"]))
    assert (detector.input_height, detector.layout.family, detector.class_names) == (
        320,
        "yolov8",
        ["forklift", "worker"],
    )
    (found,) = run(detector)
    assert found.class_name == "worker"
    np.testing.assert_allclose(found.box, to_image_box(160, 120, 50, 100, 640, 480, centred=True), atol=0.5)
    with pytest.raises(Exception, match="did you mean 'worker'"):
        YoloDetector(YoloParams(model=str(path), classes=["workers"]))
