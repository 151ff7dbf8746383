"""Detector ``yolo``: YOLOX / YOLOv5 / YOLOv8 (YOLO11) ONNX models on onnxruntime.

The model's family is read from its input and output shapes (see
:mod:`.yolo_decoding`), its input size from its input. Each camera image is
letterboxed the way the family was trained (YOLOX: BGR, top-left, pad 114, raw
0-255; Ultralytics: RGB, centred, pad 114, 0-1), decoded, filtered by score and
class, NMS'd, and returned in the original image's pixels, clipped to the image.
With ``tiles`` the model also runs on overlapping tiles, merged by :mod:`.tiling`.
"""

from __future__ import annotations

import ast
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dynfilter.api import Detection, Frame, InputError, Provider, UserError, did_you_mean, hookimpl, option

from .model_store import dynamic_model, resolve_model
from .tiling import TiledBoxes, band_tiles, merge_tiled, parse_tiles, tile_rects, tiles_problem
from .yolo_decoding import COCO_CLASSES, FAMILIES, Layout, LayoutError, decode, nms, resolve_layout

__all__ = ["YoloDetector", "YoloParams", "InferenceParams", "letterbox", "dynfilter_providers"]

PAD_VALUE = 114
#: Input size used for a model whose input height/width are dynamic (Ultralytics' default).
DEFAULT_DYNAMIC_SIZE = 640
#: Most images one inference call gets on a model with a dynamic batch dimension.
MAX_BATCH = 8


@dataclass(frozen=True)
class Letterbox:
    """Where an image went in the model input: ``input = image * (scale_x, scale_y) + (dx, dy)``."""

    scale_x: float
    scale_y: float
    dx: int
    dy: int


def letterbox(
    image: np.ndarray, height: int, width: int, *, centred: bool, pad_value: int = PAD_VALUE
) -> tuple[np.ndarray, Letterbox]:
    """Resize ``image`` (H x W x 3) to fit ``height`` x ``width``, keeping its aspect, padded."""
    h, w = image.shape[:2]
    scale = min(height / h, width / w)
    new_w, new_h = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    # Bilinear, as the models were trained (YOLOX's and Ultralytics' pre-processing).
    resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    canvas = np.full((height, width, 3), pad_value, dtype=np.uint8)
    dx = (width - new_w) // 2 if centred else 0
    dy = (height - new_h) // 2 if centred else 0
    canvas[dy : dy + new_h, dx : dx + new_w] = resized
    # Boxes map back through the scale actually applied on each axis (rounding).
    return canvas, Letterbox(new_w / w, new_h / h, dx, dy)


def model_tensor(canvas: np.ndarray, layout: Layout) -> np.ndarray:
    """The 3 x H x W float32 model input of a letterboxed H x W x 3 uint8 RGB ``canvas``: channels in the
    layout's order, scaled. The channel swap is OpenCV's (a contiguous copy): NumPy's reversed-channel
    view makes the float conversion ~10x slower (docs/speed.md)."""
    if layout.bgr:
        canvas = cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR)
    tensor = canvas.transpose(2, 0, 1).astype(np.float32)
    if layout.scale != 1.0:
        tensor *= np.float32(layout.scale)
    return tensor


@dataclass
class _View:
    """One model input: a camera image or a tile of it, and where its boxes go."""

    camera_index: int
    rect: tuple[int, int, int, int]  # x0 y0 x1 y1 in the camera image
    tensor: np.ndarray  # 3 x H x W float32
    box: Letterbox


@dataclass(frozen=True)
class InferenceParams:
    """What every YOLO detector here filters its boxes with and runs onnxruntime with
    (a base of :class:`YoloParams` and of the ``lidar-guided`` detector's params)."""

    intra_op_threads: int = option(0, "onnxruntime intra-op threads (0: onnxruntime decides)", min=0)
    score_threshold: float = option(0.3, "least score (objectness x class) of a kept box", min=0.0, max=1.0)
    nms_iou: float = option(0.45, "IoU above which NMS drops the lower-scoring box", min=0.0, max=1.0)
    classes: list[str] = option(["person"], "COCO class names to keep")


@dataclass(frozen=True)
class YoloParams(InferenceParams):
    model: str = option(
        "yolox-nano", "a known model name (yolox-nano: cached, downloaded once) or the path of an .onnx file"
    )
    family: str = option(
        "auto",
        "output layout: auto (from the model's shapes and a probe), "
        "yolox (raw grid), yolov5 (decoded, objectness), yolov8 (decoded, 1x(4+C)xN)",
        choices=FAMILIES,
    )
    providers: list[str] = option(
        ["CPUExecutionProvider"],
        "onnxruntime execution providers in order of preference (e.g. CUDAExecutionProvider); "
        "unavailable ones fall back to the CPU with a warning",
    )
    tiles: str = option(
        "none",
        "also run on overlapping tiles: none, band (square tiles along the "
        "horizon band, batched, sized by tile_budget), or COLSxROWS such as 2x2, 3x2",
        check=tiles_problem,
    )
    band_top: float = option(
        0.25, "tiles = band: the band starts this share of the height from the top", min=0.0, max=1.0
    )
    band_bottom: float = option(0.85, "tiles = band: ... and ends at this share", min=0.0, max=1.0)
    tile_budget: float = option(
        1.5,
        "tiles = band: the tiles cost at most this many full-image inferences (their input size follows)",
        min=0.1,
    )
    tile_overlap: float = option(0.2, "overlap of neighbouring tiles, fraction of a tile", min=0.0, max=0.9)
    input_size: int = option(
        0,
        f"model input size for models with a dynamic input (0: from the model; {DEFAULT_DYNAMIC_SIZE} if dynamic)",
        min=0,
    )
    max_detections: int = option(100, "most detections kept per image", min=1)


class YoloDetector:
    """YOLO detector on onnxruntime; ``detect(frame)`` runs on every camera of the frame."""

    def __init__(self, params: YoloParams | None = None):
        p = params or YoloParams()
        import onnxruntime as ort

        self.model_path = resolve_model(p.model)
        self.source_model = self.model_path
        self.score_threshold = float(p.score_threshold)
        self.nms_iou = float(p.nms_iou)
        self.max_detections = int(p.max_detections)
        try:
            grid = parse_tiles(p.tiles)
        except ValueError as error:
            raise UserError(f"detector yolo: {error}") from None
        self.band = grid == "band"
        self.tile_overlap, self.tile_budget = float(p.tile_overlap), float(p.tile_budget)
        self.tile_band = (float(p.band_top), float(p.band_bottom))
        if self.band and not self.tile_band[0] < self.tile_band[1]:
            raise UserError(f"detector yolo: band_top ({p.band_top}) must be above band_bottom ({p.band_bottom})")
        self.tile_grid = None if grid is None or self.band else type(grid)(grid.cols, grid.rows, self.tile_overlap)
        input_size = p.input_size
        if self.band:  # band tiles run batched at their own size: a dynamic copy of the model (cached)
            self.model_path = dynamic_model(self.model_path)
            input_size = input_size or _fixed_size(self.source_model)
        self.providers = _usable_providers(list(p.providers), ort)

        options = ort.SessionOptions()
        if p.intra_op_threads:
            options.intra_op_num_threads = int(p.intra_op_threads)
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.model_path), options, providers=self.providers)
        except Exception as error:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
            raise InputError(
                f"model {self.model_path}: onnxruntime cannot load it as an ONNX model "
                f"({type(error).__name__}: {str(error).strip()[:300]})"
            ) from None

        model_input = self.session.get_inputs()[0]
        self.input_name = model_input.name
        self.input_height, self.input_width, self.batch_size = _input_geometry(
            self.model_path, model_input.shape, int(input_size), _metadata_image_size(self.session)
        )
        output = _detection_output(self.session, self.model_path)
        self.output_name = output.name
        names = _metadata_class_names(self.session)
        try:
            self.layout: Layout = resolve_layout(
                (1, 3, self.input_height, self.input_width),
                output.shape,
                p.family,
                num_classes=len(names) if names else None,
                probe=self._probe,
            )
        except LayoutError as error:
            raise InputError(f"model {self.model_path}: {error}") from None
        self.class_names = _class_names(names, self.layout.num_classes)
        self.class_ids = _class_ids(list(p.classes), self.class_names)
        self.last_timings_ms: dict[str, float] = {}

    # -- public API ---------------------------------------------------------------
    def detect(self, frame: Frame) -> list[Detection]:
        """Detections in every camera image of ``frame`` (``Detection.camera`` = the view's name)."""
        names = [view.name for view in frame.cameras]
        per_image = self.detect_images([view.image for view in frame.cameras], names)
        return [detection for detections in per_image for detection in detections]

    def detect_images(self, images: list[np.ndarray], names: list[str] | None = None) -> list[list[Detection]]:
        """Detections per image (H x W x 3 uint8 RGB each); ``names`` label ``Detection.camera``."""
        names = names or [f"image{i}" for i in range(len(images))]
        started = time.perf_counter()
        views = []
        for index, (image, name) in enumerate(zip(images, names)):
            _check_image(image, name)
            views.extend(self._views(index, image))
        prepared = time.perf_counter()
        outputs = self._infer_views(views)
        inferred = time.perf_counter()
        found: list[list] = [[] for _ in images]
        for view, output in zip(views, outputs):
            found[view.camera_index].append((view, *self._candidates(output, view)))
        results = [self._finish(images[i], names[i], found[i]) for i in range(len(images))]
        self.last_timings_ms = {
            "preprocess": (prepared - started) * 1e3,
            "inference": (inferred - prepared) * 1e3,
            "postprocess": (time.perf_counter() - inferred) * 1e3,
            "views": float(len(views)),
        }
        return results

    def describe(self) -> str:
        tiles = "none" if self.tile_grid is None else f"{self.tile_grid.cols}x{self.tile_grid.rows}"
        tiles = "band" if self.band else tiles
        return (
            f"{self.model_path.name}: {self.layout.describe()}, input {self.input_height}x"
            f"{self.input_width}, providers {self.providers}, tiles {tiles}"
        )

    # -- steps ----------------------------------------------------------------------
    def _views(self, camera_index: int, image: np.ndarray, tiled: bool = True) -> list[_View]:
        """The model inputs of one image: the whole of it and, when ``tiled``, the configured tiles."""
        height, width = image.shape[:2]
        rects = [(0, 0, width, height)]
        sizes = [(self.input_height, self.input_width)]
        if tiled and self.tile_grid is not None:
            rects += tile_rects(width, height, self.tile_grid)
            sizes += [sizes[0]] * (len(rects) - 1)
        elif tiled and self.band:
            tiles = band_tiles(
                width,
                height,
                min(self.input_height, self.input_width),
                band=self.tile_band,
                overlap=self.tile_overlap,
                budget=self.tile_budget,
            )
            rects += tiles.rects
            sizes += [(tiles.input_size, tiles.input_size)] * len(tiles.rects)
        views = []
        for rect, (input_height, input_width) in zip(rects, sizes):
            x0, y0, x1, y1 = rect
            canvas, box = letterbox(image[y0:y1, x0:x1], input_height, input_width, centred=self.layout.centred)
            views.append(_View(camera_index, rect, model_tensor(canvas, self.layout), box))
        return views

    def _infer_views(self, views: list[_View]) -> list[np.ndarray]:
        """Outputs of every view: one batched call per input size (full image, band tiles)."""
        outputs: list = [None] * len(views)
        for shape in dict.fromkeys(view.tensor.shape for view in views):
            chosen = [i for i, view in enumerate(views) if view.tensor.shape == shape]
            for i, output in zip(chosen, self._infer(np.stack([views[i].tensor for i in chosen]))):
                outputs[i] = output
        return outputs

    def _infer(self, batch: np.ndarray | None) -> list[np.ndarray]:
        """Per-view outputs; batched when the model's batch dim allows, else one by one."""
        if batch is None:
            return []
        step = self.batch_size or MAX_BATCH
        outputs = []
        for start in range(0, len(batch), step):
            chunk = batch[start : start + step]
            count = len(chunk)
            if self.batch_size and count < self.batch_size:  # fixed batch > 1: pad
                chunk = np.concatenate(
                    [chunk, np.zeros((self.batch_size - count, *chunk.shape[1:]), dtype=chunk.dtype)]
                )
            result = self.session.run([self.output_name], {self.input_name: chunk})[0]
            outputs.extend(result[:count])
        return outputs

    def _candidates(self, output: np.ndarray, view: _View, threshold: float | None = None):
        """Boxes (image pixels, clipped to the view), scores and class ids above ``threshold``
        (None: the detector's ``score_threshold``)."""
        # The view's own input size: crops may run smaller than the full image (dynamic-size models).
        boxes, class_scores = decode(output, self.layout, view.tensor.shape[1], view.tensor.shape[2])
        class_ids = np.argmax(class_scores, axis=1)
        scores = class_scores[np.arange(len(class_ids)), class_ids]
        threshold = self.score_threshold if threshold is None else threshold
        keep = (scores >= threshold) & np.isin(class_ids, self.class_ids)
        boxes, scores, class_ids = boxes[keep], scores[keep], class_ids[keep]
        box = view.box
        boxes = (boxes - np.array([box.dx, box.dy, box.dx, box.dy], dtype=np.float32)) / np.array(
            [box.scale_x, box.scale_y, box.scale_x, box.scale_y], dtype=np.float32
        )
        x0, y0, x1, y1 = view.rect
        boxes += np.array([x0, y0, x0, y0], dtype=np.float32)
        boxes = np.clip(boxes, [x0, y0, x0, y0], [x1, y1, x1, y1]).astype(np.float32)
        valid = (boxes[:, 2] - boxes[:, 0] >= 1.0) & (boxes[:, 3] - boxes[:, 1] >= 1.0)
        return boxes[valid], scores[valid], class_ids[valid]

    def _finish(self, image: np.ndarray, name: str, found: list) -> list[Detection]:
        height, width = image.shape[:2]
        if not found:
            return []
        boxes = np.concatenate([f[1] for f in found])
        scores = np.concatenate([f[2] for f in found])
        class_ids = np.concatenate([f[3] for f in found])
        if len(found) == 1:
            keep = nms(boxes, scores, self.nms_iou, class_ids)
            boxes, scores, class_ids = boxes[keep], scores[keep], class_ids[keep]
        else:
            # Per-view NMS first, so each tile's own duplicates are gone before merging.
            parts = []
            for view, b, s, c in found:
                k = nms(b, s, self.nms_iou, c)
                parts.append(TiledBoxes(b[k], s[k], c[k], np.tile(np.array(view.rect), (len(k), 1))))
            merged = merge_tiled(
                TiledBoxes(
                    *(np.concatenate([getattr(p, f) for p in parts]) for f in ("boxes", "scores", "class_ids", "rects"))
                ),
                width,
                height,
                self.nms_iou,
                tiles=np.array([view.rect for view, *_ in found[1:]]),
            )
            boxes, scores, class_ids = merged.boxes, merged.scores, merged.class_ids
        order = np.argsort(-scores, kind="stable")[: self.max_detections]
        return [
            Detection(
                camera=name,
                class_name=self.class_names[int(class_ids[i])],
                score=float(scores[i]),
                box=tuple(float(v) for v in boxes[i]),
            )
            for i in order
        ]

    def _probe(self) -> np.ndarray:
        """One inference on a plain grey input (also a warm-up); the first image's output rows."""
        shape = (self.batch_size or 1, 3, self.input_height, self.input_width)
        grey = np.full(shape, PAD_VALUE, dtype=np.float32)
        output = self.session.run([self.output_name], {self.input_name: grey})[0]
        return output[0]


# -- helpers ---------------------------------------------------------------------------
def _usable_providers(requested: list[str], ort) -> list[str]:
    available = ort.get_available_providers()
    known = ort.get_all_providers()
    usable = []
    for name in requested:
        if name not in known:
            raise UserError(
                f"detector yolo: unknown onnxruntime execution provider {name!r}"
                f"{did_you_mean(name, known)}; available here: {', '.join(available)}"
            )
        if name in available:
            usable.append(name)
        else:
            warnings.warn(
                f"onnxruntime execution provider {name} is not available here "
                f"(available: {', '.join(available)}); using the CPU instead",
                stacklevel=3,
            )
    if "CPUExecutionProvider" not in usable:
        usable.append("CPUExecutionProvider")
    return usable


def _input_geometry(path: Path, shape, input_size: int, trained_size: int = 0) -> tuple[int, int, int | None]:
    """Model input height, width and batch size (None: dynamic batch).

    A dynamic input gets ``input_size``, else the size the model was trained at
    (``trained_size``, from metadata), else :data:`DEFAULT_DYNAMIC_SIZE`.
    """
    if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
        raise InputError(f"model {path}: expected an image input of shape 1x3xHxW, found {list(shape)}")

    def fixed(dim):
        return dim if isinstance(dim, int) and dim > 0 else None

    batch, height, width = fixed(shape[0]), fixed(shape[2]), fixed(shape[3])
    if height and width:
        if input_size and (input_size, input_size) != (height, width):
            raise UserError(
                f"detector yolo: model {path} has a fixed {height}x{width} input; "
                f"input_size = {input_size} cannot be used (set it to 0)"
            )
    else:
        height = width = input_size or trained_size or DEFAULT_DYNAMIC_SIZE
    return height, width, batch


def _fixed_size(path: Path) -> int:
    """The input size a model was exported at (the source of a dynamic copy), else 0."""
    import onnx

    dims = onnx.load(str(path), load_external_data=False).graph.input[0].type.tensor_type.shape.dim
    return int(dims[2].dim_value) if len(dims) == 4 and dims[2].dim_value else 0


def _detection_output(session, path: Path):
    for output in session.get_outputs():
        if len(output.shape) == 3:
            return output
    shapes = {o.name: list(o.shape) for o in session.get_outputs()}
    raise InputError(
        f"model {path}: no output of rank 3 (found {shapes}); known layouts are "
        f"1xNx(5+C) (YOLOX, YOLOv5) and 1x(4+C)xN (YOLOv8/YOLO11)"
    )


def _metadata_class_names(session) -> list[str] | None:
    """Class names from Ultralytics' ``names`` metadata ({0: 'person', ...}), if present."""
    text = session.get_modelmeta().custom_metadata_map.get("names")
    if not text:
        return None
    try:
        names = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return None
    if isinstance(names, dict):
        return [str(names[k]) for k in sorted(names)]
    return [str(n) for n in names] if isinstance(names, (list, tuple)) else None


def _metadata_image_size(session) -> int:
    """The training size of an Ultralytics export (``imgsz`` metadata, e.g. ``[640, 640]``), else 0."""
    text = session.get_modelmeta().custom_metadata_map.get("imgsz")
    try:
        size = ast.literal_eval(text) if text else 0
    except (ValueError, SyntaxError):
        return 0
    if isinstance(size, (list, tuple)) and size:
        size = size[0]
    return int(size) if isinstance(size, int) and size > 0 else 0


def _class_names(names: list[str] | None, num_classes: int) -> list[str]:
    if names and len(names) == num_classes:
        return names
    if num_classes == len(COCO_CLASSES):
        return list(COCO_CLASSES)
    return [f"class_{i}" for i in range(num_classes)]


def _class_ids(wanted: list[str], names: list[str]) -> np.ndarray:
    ids = []
    for name in wanted:
        if name not in names:
            shown = ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else "")
            raise UserError(
                f"detector yolo: unknown class {name!r}{did_you_mean(name, names)}; the model's classes are {shown}"
            )
        ids.append(names.index(name))
    return np.asarray(ids, dtype=np.int64)


def _check_image(image, name: str) -> None:
    if not isinstance(image, np.ndarray):
        raise InputError(f"camera {name!r}: image is a {type(image).__name__}, expected an H x W x 3 uint8 RGB array")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 2 or image.shape[1] < 2:
        raise InputError(f"camera {name!r}: image has shape {image.shape}, expected H x W x 3 (RGB)")
    if image.dtype != np.uint8:
        raise InputError(f"camera {name!r}: image has dtype {image.dtype}, expected uint8 (RGB 0-255)")


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "YOLOX / YOLOv5 / YOLOv8 (YOLO11) ONNX detector on onnxruntime, optional tiling for small people"


@hookimpl
def dynfilter_providers() -> list[Provider]:
    """The detector ``yolo``: its factory, description and options."""
    return [Provider("detector", "yolo", YoloDetector, DESCRIPTION, YoloParams)]
