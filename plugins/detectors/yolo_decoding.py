"""Output layouts of YOLO ONNX exports: which family a model is, and decoding its raw output.

Three layouts are known (N candidate boxes, C classes, S x S model input):

``yolox`` (raw)
    ``1 x N x (5 + C)`` *before* grid decoding, N = sum over strides 8, 16, 32 of
    (S / s)^2 (3549 at 416). Per row ``[dx, dy, log w, log h, obj, cls...]`` with
    obj and cls already sigmoided. Decode: ``xy = (dxy + grid) * s``, ``wh = exp(.) * s``.
    Pre-processing: BGR, top-left letterbox, pad 114, raw 0-255.
``yolov5`` (decoded, objectness)
    ``1 x N x (5 + C)`` already decoded: ``cx cy w h`` in input pixels, obj, classes.
    Ultralytics exports have 3 anchors per cell, so N = 3 x the grid count.
    Pre-processing (Ultralytics): RGB, centred letterbox, pad 114, 0-1.
``yolov8`` (decoded, no objectness; also YOLO11)
    ``1 x (4 + C) x N``: ``cx cy w h`` in input pixels, then class scores.
    Pre-processing as ``yolov5``.

Telling YOLOX from YOLOv5 (both ``1 x N x 85``) in ``family = "auto"``: N must equal
the YOLOX grid count for the model's input size *and* the output, on a probe image,
must look raw -- the box-centre column of a raw output is a small offset in grid
cells (|dx| of a few units), while a decoded one spans the input in pixels. A YOLOX
export made with ``decode_in_inference`` (N = grid count, values decoded) is
therefore decoded like YOLOv5 but pre-processed like YOLOX. See :func:`resolve_layout`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = [
    "COCO_CLASSES",
    "FAMILIES",
    "YOLOX_STRIDES",
    "Layout",
    "LayoutError",
    "yolox_grid_count",
    "resolve_layout",
    "decode",
    "decode_yolox_raw",
    "box_iou",
    "nms",
]

#: The 80 COCO class names in the order of the models' class outputs.
COCO_CLASSES: tuple[str, ...] = (
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "airplane",
    "bus",
    "train",
    "truck",
    "boat",
    "traffic light",
    "fire hydrant",
    "stop sign",
    "parking meter",
    "bench",
    "bird",
    "cat",
    "dog",
    "horse",
    "sheep",
    "cow",
    "elephant",
    "bear",
    "zebra",
    "giraffe",
    "backpack",
    "umbrella",
    "handbag",
    "tie",
    "suitcase",
    "frisbee",
    "skis",
    "snowboard",
    "sports ball",
    "kite",
    "baseball bat",
    "baseball glove",
    "skateboard",
    "surfboard",
    "tennis racket",
    "bottle",
    "wine glass",
    "cup",
    "fork",
    "knife",
    "spoon",
    "bowl",
    "banana",
    "apple",
    "sandwich",
    "orange",
    "broccoli",
    "carrot",
    "hot dog",
    "pizza",
    "donut",
    "cake",
    "chair",
    "couch",
    "potted plant",
    "bed",
    "dining table",
    "toilet",
    "tv",
    "laptop",
    "mouse",
    "remote",
    "keyboard",
    "cell phone",
    "microwave",
    "oven",
    "toaster",
    "sink",
    "refrigerator",
    "book",
    "clock",
    "vase",
    "scissors",
    "teddy bear",
    "hair drier",
    "toothbrush",
)

FAMILIES = ("auto", "yolox", "yolov5", "yolov8")
YOLOX_STRIDES = (8, 16, 32)


class LayoutError(ValueError):
    """The model's input/output shapes match no known YOLO layout."""


@dataclass(frozen=True)
class Layout:
    """How to feed a model and read its output.

    ``family`` is the resolved family ("yolox", "yolov5", "yolov8"); ``raw_grid``
    says the output still needs YOLOX grid decoding; ``objectness`` that a column
    of objectness precedes the class scores; ``channels_first`` that the output is
    ``(4 + C) x N`` (YOLOv8) rather than ``N x (5 + C)``. Pre-processing:
    ``bgr``, ``centred`` letterbox, ``scale`` (1.0 for raw 0-255, 1/255 for 0-1).
    """

    family: str
    num_classes: int
    raw_grid: bool
    objectness: bool
    channels_first: bool
    bgr: bool
    centred: bool
    scale: float

    def describe(self) -> str:
        kind = "raw, grid-decoded here" if self.raw_grid else "decoded"
        return f"{self.family} ({kind}, {self.num_classes} classes)"


def yolox_grid_count(input_height: int, input_width: int, strides: Sequence[int] = YOLOX_STRIDES) -> int:
    """Rows of a YOLOX output for this input size: one per grid cell over all strides."""
    return int(sum((input_height // s) * (input_width // s) for s in strides))


def _yolox(num_classes: int, raw: bool) -> Layout:
    return Layout(
        "yolox", num_classes, raw_grid=raw, objectness=True, channels_first=False, bgr=True, centred=False, scale=1.0
    )


def _yolov5(num_classes: int) -> Layout:
    return Layout(
        "yolov5",
        num_classes,
        raw_grid=False,
        objectness=True,
        channels_first=False,
        bgr=False,
        centred=True,
        scale=1.0 / 255.0,
    )


def _yolov8(num_classes: int) -> Layout:
    return Layout(
        "yolov8",
        num_classes,
        raw_grid=False,
        objectness=False,
        channels_first=True,
        bgr=False,
        centred=True,
        scale=1.0 / 255.0,
    )


def looks_raw(output: np.ndarray, input_size: int) -> bool:
    """True when an ``N x (5 + C)`` output's box centres are grid offsets, not pixels.

    A decoded output's centre column spans the input (hundreds of pixels); a raw
    YOLOX output holds offsets within a grid cell, a few units at most.
    """
    centres = np.abs(output[:, :2])
    return bool(np.percentile(centres, 95) < max(8.0, 0.05 * input_size))


def resolve_layout(
    input_shape: Sequence[int],
    output_shape: Sequence,
    family: str = "auto",
    num_classes: int | None = None,
    probe: Callable[[], np.ndarray] | None = None,
) -> Layout:
    """The layout of a model from its input (``1 x 3 x H x W``) and output shapes.

    ``output_shape`` may hold None/str for dynamic dims. ``num_classes`` (known
    from metadata) is used when given, otherwise 80 (COCO). ``probe`` runs the
    model once and returns its ``N x (5 + C)`` output; it is needed only to tell
    YOLOX from YOLOv5 in ``auto``. Raises :class:`LayoutError` naming the shapes.
    """
    if family not in FAMILIES:
        raise LayoutError(f"unknown model family {family!r}; choose one of {', '.join(FAMILIES)}")
    height, width = int(input_shape[2]), int(input_shape[3])
    shape = tuple(output_shape)
    found = f"input {list(input_shape)}, output {list(shape)}"
    if len(shape) != 3:
        raise LayoutError(
            f"model output has {len(shape)} dims ({found}); known layouts are "
            f"1xNx(5+C) (YOLOX, YOLOv5) and 1x(4+C)xN (YOLOv8/YOLO11)"
        )
    _, d1, d2 = (d if isinstance(d, int) and d > 0 else None for d in shape)
    grid = yolox_grid_count(height, width)
    classes = num_classes or 80

    if family == "yolov8" or (family == "auto" and d1 == 4 + classes and (d2 is None or d2 > d1)):
        if d1 is None or d1 < 5 or (d2 is not None and d2 <= d1):
            raise LayoutError(f"family yolov8 expects output 1x(4+C)xN (N > 4+C), found {found}")
        return _yolov8(d1 - 4)
    if family in ("yolox", "yolov5") or (family == "auto" and d2 == 5 + classes):
        if d2 is None or d2 < 6:
            raise LayoutError(f"family {family} expects output 1xNx(5+C), found {found}")
        if family == "yolov5":
            return _yolov5(d2 - 5)
        if d1 is not None and d1 != grid:
            if family == "yolox":
                raise LayoutError(
                    f"family yolox expects N = {grid} rows for a {height}x{width} input "
                    f"(strides 8, 16, 32), found {found}"
                )
            return _yolov5(d2 - 5)
        # N equals the YOLOX grid count (or is dynamic): raw or decoded YOLOX, or a YOLOv5 oddity.
        raw = looks_raw(probe(), max(height, width)) if probe is not None else True
        if family == "yolox":
            return _yolox(d2 - 5, raw)
        return _yolox(d2 - 5, raw=True) if raw else _yolov5_or_decoded_yolox(d2 - 5, d1, grid)
    raise LayoutError(
        f"unknown YOLO output layout ({found}); known: YOLOX 1xNx{5 + classes} with N = {grid} "
        f"(raw, before grid decoding), YOLOv5 1xNx{5 + classes} (decoded), YOLOv8/YOLO11 "
        f"1x{4 + classes}xN (decoded). Set the detector's `family` option if the model is one of these"
    )


def _yolov5_or_decoded_yolox(num_classes: int, rows: int | None, grid: int) -> Layout:
    # N == grid count and decoded values: a YOLOX export with decode_in_inference=True.
    # It keeps YOLOX's input contract (BGR, top-left letterbox, 0-255).
    if rows == grid:
        return _yolox(num_classes, raw=False)
    return _yolov5(num_classes)


@lru_cache(maxsize=8)
def _yolox_grid(input_height: int, input_width: int, strides: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Cell offsets (N x 2) and strides (N x 1) of a YOLOX output, in its row order (cached)."""
    grids, expanded = [], []
    for stride in strides:
        rows, cols = input_height // stride, input_width // stride
        xv, yv = np.meshgrid(np.arange(cols), np.arange(rows))
        grids.append(np.stack([xv, yv], axis=-1).reshape(-1, 2))
        expanded.append(np.full((rows * cols, 1), stride))
    grid = np.concatenate(grids).astype(np.float32)
    stride_column = np.concatenate(expanded).astype(np.float32)
    grid.flags.writeable = stride_column.flags.writeable = False
    return grid, stride_column


def decode_yolox_raw(
    output: np.ndarray, input_height: int, input_width: int, strides: Sequence[int] = YOLOX_STRIDES
) -> np.ndarray:
    """Grid-decode a raw YOLOX ``N x (5 + C)`` output into ``cx cy w h`` input pixels (N x 4)."""
    grid, stride_column = _yolox_grid(int(input_height), int(input_width), tuple(strides))
    if len(grid) != len(output):
        raise LayoutError(
            f"YOLOX output has {len(output)} rows, the grid of a {input_height}x{input_width} input has {len(grid)}"
        )
    raw = np.asarray(output[:, :4], dtype=np.float32)
    xy = (raw[:, :2] + grid) * stride_column
    wh = np.exp(np.clip(raw[:, 2:4], -20.0, 20.0)) * stride_column
    return np.concatenate([xy, wh], axis=1)


def decode(output: np.ndarray, layout: Layout, input_height: int, input_width: int) -> tuple[np.ndarray, np.ndarray]:
    """One image's model output as ``(boxes, class_scores)``.

    ``output`` is the per-image array (batch dim removed). Returns ``boxes`` N x 4
    float32 ``x1 y1 x2 y2`` in the model's input pixels and ``class_scores`` N x C
    float32 (objectness folded in where the layout has it).
    """
    rows = np.asarray(output.T if layout.channels_first else output, dtype=np.float32)
    geometry = decode_yolox_raw(rows, input_height, input_width) if layout.raw_grid else rows[:, :4]
    centre, size = geometry[:, 0:2], geometry[:, 2:4]
    boxes = np.concatenate([centre - size / 2.0, centre + size / 2.0], axis=1)
    if layout.objectness:
        scores = rows[:, 5:] * rows[:, 4:5]
    else:
        scores = rows[:, 4:]
    return boxes, np.ascontiguousarray(scores)


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one ``x1 y1 x2 y2`` box with each of M boxes (M floats)."""
    x1 = np.maximum(box[0], boxes[:, 0])
    y1 = np.maximum(box[1], boxes[:, 1])
    x2 = np.minimum(box[2], boxes[:, 2])
    y2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, class_ids: np.ndarray | None = None) -> np.ndarray:
    """Greedy non-maximum suppression, per class; returns the kept indices, best first.

    Classes are kept apart by offsetting each class's boxes far from the others
    (the usual batched-NMS trick), so one vectorised pass serves all classes.
    """
    if len(boxes) == 0:
        return np.empty(0, dtype=np.int64)
    boxes = np.asarray(boxes, dtype=np.float64)
    if class_ids is not None:
        offset = (boxes.max() + 1.0) * np.asarray(class_ids, dtype=np.float64)
        boxes = boxes + offset[:, None]
    order = np.argsort(-np.asarray(scores), kind="stable")
    keep = []
    while len(order):
        best = order[0]
        keep.append(best)
        rest = order[1:]
        order = rest[box_iou(boxes[best], boxes[rest]) <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)
