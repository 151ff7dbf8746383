"""``dynfilter detect``: run any detector on image files, outside a pipeline.

Each image becomes a one-camera :class:`~dynfilter.types.Frame` (camera ``"image"``,
no LiDAR points, nominal intrinsics from the image size), so every detector plugin
works unchanged. Results are rows ``{file, camera, class, score, box: [x1, y1, x2, y2]}``
(box in the image's pixels), optionally written as JSON and drawn on PNG copies.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .providers import Detector
from .text_files import read_text_lines
from .types import CameraIntrinsics, CameraView, Detection, Frame

__all__ = [
    "IMAGE_CAMERA",
    "NOMINAL_FOV_DEG",
    "IMAGE_SUFFIXES",
    "detect_images",
    "image_frame",
    "load_image",
    "format_table",
    "draw_detections",
    "load_coco_boxes",
    "load_kitti_tracking_boxes",
    "match_boxes",
    "BoxScores",
    "recall_at_precision",
]

#: The camera name of a frame made from an image file.
IMAGE_CAMERA = "image"
#: Horizontal field of view assumed for an image without calibration (a typical phone/webcam lens).
NOMINAL_FOV_DEG = 60.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def load_image(path: str | Path) -> np.ndarray:
    """An image file as H x W x 3 uint8 RGB; :class:`InputError` naming the file if unreadable."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"image {path} does not exist")
    # IMREAD_COLOR converts grey, 16-bit and alpha images to 8-bit BGR.
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"image {path} cannot be read as an image (OpenCV could not decode it)")
    return np.ascontiguousarray(image[:, :, ::-1])


def image_frame(image: np.ndarray, index: int = 0) -> Frame:
    """A one-camera frame around an RGB image: camera ``"image"``, no LiDAR points."""
    height, width = image.shape[:2]
    view = CameraView(
        name=IMAGE_CAMERA,
        image=image,
        intrinsics=CameraIntrinsics.from_fov(width, height, NOMINAL_FOV_DEG),
        T_camera_lidar=np.eye(4),
        timestamp=0.0,
    )
    return Frame(index=index, timestamp=0.0, points=np.empty((0, 3), dtype=np.float32), cameras=[view])


def _expand(image_paths: Iterable[str | Path]) -> list[Path]:
    """Files as given; a folder stands for its image files (sorted)."""
    paths = []
    for item in image_paths:
        path = Path(item)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise InputError(f"folder {path} holds no images ({', '.join(IMAGE_SUFFIXES)})")
            paths.extend(found)
        else:
            paths.append(path)
    if not paths:
        raise InputError("no images given")
    return paths


def _row(path: Path, detection: Detection) -> dict:
    return {
        "file": str(path),
        "camera": detection.camera,
        "class": detection.class_name,
        "score": round(float(detection.score), 4),
        "box": [round(float(v), 2) for v in detection.box],
    }


def detect_images(
    detector: Detector,
    image_paths: Iterable[str | Path],
    json_out: str | Path | None = None,
    draw_dir: str | Path | None = None,
) -> list[dict]:
    """Run ``detector`` on image files; one row ``{file, camera, class, score, box}`` per detection.

    ``box`` is ``[x1, y1, x2, y2]`` in the image's pixels.

    ``json_out`` gets ``{"images": [{file, width, height, detections}], "detections": rows}``;
    ``draw_dir`` gets one PNG per image with the boxes drawn (``<name>.png``).
    """
    paths = _expand(image_paths)
    rows: list[dict] = []
    images_info = []
    used_names: set[str] = set()
    for index, path in enumerate(paths):
        image = load_image(path)
        detections = detector.detect(image_frame(image, index))
        image_rows = [_row(path, d) for d in detections]
        rows.extend(image_rows)
        images_info.append(
            {
                "file": str(path),
                "width": int(image.shape[1]),
                "height": int(image.shape[0]),
                "detections": len(image_rows),
            }
        )
        if draw_dir is not None:
            name = _unique_name(path, used_names)
            draw_detections(image, detections, Path(draw_dir) / name)
    if json_out is not None:
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps({"images": images_info, "detections": rows}, indent=2))
    return rows


def _unique_name(path: Path, used: set[str]) -> str:
    name, counter = f"{path.stem}.png", 1
    while name in used:
        name, counter = f"{path.stem}_{counter}.png", counter + 1
    used.add(name)
    return name


def draw_detections(image: np.ndarray, detections: list[Detection], out_path: str | Path) -> Path:
    """Write ``image`` (RGB) with its detections' boxes and labels drawn, as a PNG."""
    import cv2

    canvas = np.ascontiguousarray(image[:, :, ::-1])  # OpenCV draws and writes BGR
    thickness = max(1, round(min(image.shape[:2]) / 300))
    for detection in detections:
        x1, y1, x2, y2 = (int(round(v)) for v in detection.box)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), (0, 0, 255), thickness)
        label = f"{detection.class_name} {detection.score:.2f}"
        cv2.putText(canvas, label, (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 255), 1, cv2.LINE_AA)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_path), canvas):
        raise InputError(f"cannot write the annotated image {out_path}")
    return out_path


def format_table(rows: list[dict]) -> str:
    """The rows as an aligned text table (for the CLI to print)."""
    header = ("file", "class", "score", "x1", "y1", "x2", "y2")
    lines = [[Path(r["file"]).name, r["class"], f"{r['score']:.3f}", *(f"{v:.1f}" for v in r["box"])] for r in rows]
    widths = [max(len(h), *(len(line[i]) for line in lines)) if lines else len(h) for i, h in enumerate(header)]
    out = ["  ".join(h.ljust(w) for h, w in zip(header, widths))]
    out += [
        "  ".join(v.ljust(w) if i < 2 else v.rjust(w) for i, (v, w) in enumerate(zip(line, widths))) for line in lines
    ]
    if not rows:
        out.append("(no detections)")
    return "\n".join(out)


# -- 2D box ground truth and scoring (for `dynfilter detect` checks and benchmarks) -----------
def load_coco_boxes(annotation_file: str | Path, category: str = "person") -> dict[str, np.ndarray]:
    """COCO-format JSON -> ``{file_name: K x 4 x1 y1 x2 y2}`` of one category (every image listed)."""
    annotation_file = Path(annotation_file)
    try:
        data = json.loads(annotation_file.read_text())
        category_ids = {c["id"] for c in data["categories"] if c["name"] == category}
        files = {image["id"]: image["file_name"] for image in data["images"]}
        boxes: dict[str, list] = {name: [] for name in files.values()}
        for annotation in data["annotations"]:
            if annotation["category_id"] in category_ids:
                x, y, w, h = annotation["bbox"]
                boxes[files[annotation["image_id"]]].append([x, y, x + w, y + h])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InputError(f"{annotation_file}: not a readable COCO annotation file ({error})") from error
    return {name: np.asarray(b, dtype=np.float64).reshape(-1, 4) for name, b in boxes.items()}


def load_kitti_tracking_boxes(
    label_file: str | Path, frames: Iterable[int], types: tuple[str, ...] = ("Pedestrian", "Person_sitting")
) -> dict[int, np.ndarray]:
    """KITTI tracking ``label_02`` rows -> ``{frame: K x 4 x1 y1 x2 y2}`` for the given frames and types."""
    wanted = {int(f): [] for f in frames}
    lines = read_text_lines(Path(label_file), "label file", "one KITTI tracking label per line")
    for line_number, line in enumerate(lines, 1):
        fields = line.split()
        if len(fields) < 10:
            continue
        try:
            frame = int(fields[0])
            if frame in wanted and fields[2] in types:
                wanted[frame].append([float(v) for v in fields[6:10]])
        except ValueError as error:
            raise InputError(f"{label_file}:{line_number}: not a KITTI tracking label row ({error})") from error
    return {frame: np.asarray(b, dtype=np.float64).reshape(-1, 4) for frame, b in wanted.items()}


def _iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = np.asarray(a, dtype=np.float64).reshape(-1, 4), np.asarray(b, dtype=np.float64).reshape(-1, 4)
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def _area_inside(boxes: np.ndarray, regions: np.ndarray) -> np.ndarray:
    """Per box, the largest share of its area inside one of ``regions`` (0 when there are none)."""
    if len(boxes) == 0 or len(regions) == 0:
        return np.zeros(len(boxes))
    x1 = np.maximum(boxes[:, None, 0], regions[None, :, 0])
    y1 = np.maximum(boxes[:, None, 1], regions[None, :, 1])
    x2 = np.minimum(boxes[:, None, 2], regions[None, :, 2])
    y2 = np.minimum(boxes[:, None, 3], regions[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return (inter / np.maximum(area[:, None], 1e-9)).max(axis=1)


@dataclass
class BoxScores:
    """Detections of many images matched to ground truth: ``scores`` and ``true_positive`` per detection."""

    scores: np.ndarray
    true_positive: np.ndarray
    ground_truth: int

    def at(self, threshold: float) -> tuple[float, float, int]:
        """(recall, precision, detections) of the detections scoring at least ``threshold``."""
        kept = self.scores >= threshold
        hits = int(self.true_positive[kept].sum())
        count = int(kept.sum())
        return hits / max(self.ground_truth, 1), (hits / count if count else 1.0), count


def match_boxes(per_image: Iterable[tuple], iou: float = 0.5, ignore_overlap: float = 0.5) -> BoxScores:
    """Match ``(pred_boxes, pred_scores, gt_boxes[, ignore_boxes])`` per image, COCO-style.

    Predictions in score order each take the unmatched ground-truth box of highest
    IoU >= ``iou``; a prediction without one is a false positive -- unless at least
    ``ignore_overlap`` of its area lies in one of the image's ``ignore_boxes``
    (KITTI's DontCare regions, or a cyclist, who is a person to a COCO model),
    in which case it is not counted at all.
    """
    all_scores, all_hits, total = [], [], 0
    for item in per_image:
        boxes, scores, truth = item[:3]
        ignore = np.asarray(item[3] if len(item) > 3 else np.empty((0, 4))).reshape(-1, 4)
        boxes, scores = np.asarray(boxes).reshape(-1, 4), np.asarray(scores, dtype=np.float64)
        truth = np.asarray(truth, dtype=np.float64).reshape(-1, 4)
        ignored = _area_inside(boxes, ignore) >= ignore_overlap
        total += len(truth)
        overlap = _iou_matrix(boxes, truth)
        taken = np.zeros(len(truth), dtype=bool)
        for index in np.argsort(-scores, kind="stable"):
            hit = False
            if len(truth):
                candidates = np.where(taken, -1.0, overlap[index])
                best = int(np.argmax(candidates))
                if candidates[best] >= iou:
                    taken[best] = hit = True
            if not hit and ignored[index]:
                continue
            all_scores.append(scores[index])
            all_hits.append(hit)
    return BoxScores(np.asarray(all_scores, dtype=np.float64), np.asarray(all_hits, dtype=bool), total)


def recall_at_precision(matched: BoxScores, min_precision: float) -> dict:
    """The score threshold giving the highest recall with precision >= ``min_precision``."""
    best = {"threshold": None, "recall": 0.0, "precision": 1.0, "detections": 0}
    for threshold in np.unique(matched.scores):
        recall, precision, count = matched.at(float(threshold))
        if precision >= min_precision and recall > best["recall"]:
            best = {"threshold": float(threshold), "recall": recall, "precision": precision, "detections": count}
    return best
