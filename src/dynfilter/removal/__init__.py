"""Removal strategies: from detections in camera images to removed LiDAR points.

This package is a core plugin: its ``dynfilter_providers`` hook offers the
built-in strategies, the same way a third party would add one.
"""

from __future__ import annotations

import numpy as np

from ..hookspecs import hookimpl
from ..providers import Provider
from ..types import Detection, Frame, RemovalResult


class NoRemoval:
    """Removes nothing: the baseline (SLAM on the raw scans)."""

    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        return RemovalResult.nothing()


@hookimpl
def dynfilter_providers() -> list[Provider]:
    return [
        Provider("removal", "none", NoRemoval, "remove nothing (the baseline: SLAM on raw scans)"),
    ]
