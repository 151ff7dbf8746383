"""Detector ``ground-truth``: boxes (and optional masks) from the sensor's ground truth.

With it, removal and mapping are measured apart from detection quality. For each
camera of a frame: labelled boxes from ``frame.ground_truth.detections`` when the
dataset has them; otherwise one tight box per instance visible in
``CameraView.gt_instance_ids`` (at least ``min_pixels`` pixels), score 1.0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import STATIC_ID, Detection, Frame, Provider, hookimpl, option

__all__ = ["GroundTruthDetector", "GroundTruthParams", "boxes_from_instance_image"]


Box = tuple[float, float, float, float]


def boxes_from_instance_image(ids: np.ndarray, min_pixels: int = 1) -> dict[int, tuple[Box, int]]:
    """``{instance: ((x1, y1, x2, y2), pixel count)}`` of every instance in an H x W id image.

    Boxes are in pixel-edge coordinates (pixel c spans [c, c + 1)), so the box of a
    single pixel (r, c) is (c, r, c + 1, r + 1).
    """
    ids = np.asarray(ids)
    rows, cols = np.nonzero(ids != STATIC_ID)
    if len(rows) == 0:
        return {}
    values = ids[rows, cols]
    order = np.argsort(values, kind="stable")
    values, rows, cols = values[order], rows[order], cols[order]
    instances, starts, counts = np.unique(values, return_index=True, return_counts=True)
    result = {}
    for instance, start, count in zip(instances, starts, counts):
        if count < min_pixels:
            continue
        r, c = rows[start : start + count], cols[start : start + count]
        result[int(instance)] = ((float(c.min()), float(r.min()), float(c.max() + 1), float(r.max() + 1)), int(count))
    return result


@dataclass(frozen=True)
class GroundTruthParams:
    classes: list[str] = option(["person"], "class names to report")
    min_pixels: int = option(50, "least visible pixels of an instance to report it", min=1)
    masks: bool = option(False, "attach each instance's pixel mask to its detection")


class GroundTruthDetector:
    """Detections from ground truth, for every camera of a frame."""

    def __init__(self, params: GroundTruthParams | None = None):
        params = params or GroundTruthParams()
        self.classes = set(params.classes)
        self.min_pixels = int(params.min_pixels)
        self.masks = bool(params.masks)

    def detect(self, frame: Frame) -> list[Detection]:
        truth = frame.ground_truth
        if truth is None:
            return []
        detections: list[Detection] = []
        labelled = truth.detections
        for view in frame.cameras:
            if labelled is not None:
                detections += [d for d in labelled if d.camera == view.name and d.class_name in self.classes]
                continue
            if view.gt_instance_ids is None:
                continue
            ids = view.gt_instance_ids
            for instance, (box, _) in boxes_from_instance_image(ids, self.min_pixels).items():
                class_name = truth.instance_classes.get(instance)
                if class_name not in self.classes:
                    continue
                mask = (ids == instance) if self.masks else None
                detections.append(Detection(view.name, class_name, 1.0, box, mask=mask, instance_id=instance))
        return detections


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "boxes (and masks) from the sensor's ground truth: removal measured apart from detection"


@hookimpl
def dynfilter_providers():
    """The detector ``ground-truth``: its factory, description and options."""
    return [Provider("detector", "ground-truth", GroundTruthDetector, DESCRIPTION, GroundTruthParams)]
