"""The baseline providers: a detector that finds nothing (SLAM on raw scans).

A core plugin, registered directly by :mod:`dynfilter.plugins`.
"""

from __future__ import annotations

from .hookspecs import hookimpl
from .providers import Provider
from .types import Detection, Frame


class NoDetector:
    """Finds nothing: with it, no removal strategy removes anything."""

    def detect(self, frame: Frame) -> list[Detection]:
        return []


@hookimpl
def dynfilter_providers() -> list[Provider]:
    return [Provider("detector", "none", NoDetector, "detect nothing (the baseline: SLAM on raw scans)")]
