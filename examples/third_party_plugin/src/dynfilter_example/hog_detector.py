"""Detector ``hog-person``: OpenCV's HOG + linear SVM people detector (Dalal & Triggs).

No model download: the SVM ships with OpenCV. Much weaker than YOLO, but a real
detector that shows how a third-party detector plugs in.
"""

from __future__ import annotations

import cv2
import numpy as np

from dynfilter import Option, Provider, hookimpl
from dynfilter.types import Detection, Frame


class HogPersonDetector:
    def __init__(self, *, score_threshold: float, scale: float, win_stride: int):
        self.score_threshold = score_threshold
        self.scale = scale
        self.win_stride = win_stride
        self.hog = cv2.HOGDescriptor()
        self.hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())

    def detect(self, frame: Frame) -> list[Detection]:
        detections = []
        for view in frame.cameras:
            grey = cv2.cvtColor(np.ascontiguousarray(view.image), cv2.COLOR_RGB2GRAY)
            boxes, weights = self.hog.detectMultiScale(grey, winStride=(self.win_stride, self.win_stride),
                                                       scale=self.scale)
            for (x, y, w, h), weight in zip(np.reshape(boxes, (-1, 4)), np.ravel(weights)):
                if weight >= self.score_threshold:
                    detections.append(Detection(view.name, "person", float(weight),
                                                (float(x), float(y), float(x + w), float(y + h))))
        return detections


@hookimpl
def dynfilter_providers():
    return [Provider("detector", "hog-person", HogPersonDetector,
                     "OpenCV HOG people detector (example third-party plugin)",
                     (Option("score_threshold", float, 0.5, "least SVM score of a kept box"),
                      Option("scale", float, 1.05, "image pyramid scale step", min=1.01),
                      Option("win_stride", int, 8, "window stride, pixels", min=1)))]
