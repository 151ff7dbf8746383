"""Detector ``hi-vis``: people in high-visibility vests, by colour (example third-party plugin).

Factories and airports often require hi-vis clothing; fluorescent yellow and
orange are rare elsewhere, so a colour threshold in HSV finds vests without a
model. Each vest blob becomes a person box, extended to a person's proportions
(a vest covers the torso: about 0.3 of a standing person's height, starting at
about 0.2 of it below the top of the head).

How a plugin declares its options: once, as the fields of a frozen dataclass made
with ``option(default, help, min=..., max=..., check=...)``. dynfilter reads type,
default, range and help from it (``dynfilter plugins``, config validation, the
docs) and calls the factory with one validated instance of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dynfilter.api import Detection, Frame, Provider, hookimpl, option


def _hue_pairs(hue_ranges: list[float]) -> str | None:
    """None when ``hue_ranges`` is fine, else what was expected (the config error names file and key)."""
    if len(hue_ranges) % 2 or not all(0 <= hue <= 180 for hue in hue_ranges):
        return "expected pairs of (low, high) OpenCV hues, each 0-180"
    return None


@dataclass(frozen=True)
class HiVisParams:
    hue_ranges: list[float] = option(
        [20.0, 40.0, 5.0, 15.0], "pairs of OpenCV hue bounds (0-180): fluorescent yellow, orange", check=_hue_pairs
    )
    min_saturation: int = option(150, "least saturation (0-255)", min=0, max=255)
    min_value: int = option(150, "least brightness (0-255)", min=0, max=255)
    min_pixels: int = option(80, "least blob area, pixels", min=1)


class HiVisDetector:
    def __init__(self, params: HiVisParams):
        self.hue_ranges = list(zip(params.hue_ranges[::2], params.hue_ranges[1::2]))
        self.min_saturation, self.min_value = params.min_saturation, params.min_value
        self.min_pixels = params.min_pixels

    def detect(self, frame: Frame) -> list[Detection]:
        detections = []
        for view in frame.cameras:
            hsv = cv2.cvtColor(np.ascontiguousarray(view.image), cv2.COLOR_RGB2HSV)
            mask = np.zeros(hsv.shape[:2], dtype=np.uint8)
            for low, high in self.hue_ranges:
                mask |= cv2.inRange(hsv, (int(low), self.min_saturation, self.min_value), (int(high), 255, 255))
            count, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            height, width = mask.shape
            for x, y, w, h, area in stats[1:count]:
                if area < self.min_pixels:
                    continue
                person_height = h / 0.3
                top = max(0.0, y - 0.2 * person_height)
                bottom = min(float(height), top + person_height)
                box = (max(0.0, x - 0.2 * w), top, min(float(width), x + 1.2 * w), bottom)
                detections.append(Detection(view.name, "person", float(min(1.0, area / (w * h))), box))
        return detections


@hookimpl
def dynfilter_providers():
    return [
        Provider(
            "detector",
            "hi-vis",
            HiVisDetector,
            "people in high-visibility vests, by colour (example third-party plugin)",
            HiVisParams,  # the options: dynfilter builds one HiVisParams and calls HiVisDetector(it)
        )
    ]
