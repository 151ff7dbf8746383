"""Removal strategies: from detections in camera images to removed LiDAR points.

This package is a core plugin: its ``dynfilter_providers`` hook offers the
built-in strategies, the same way a third party would add one.

``none``
    removes nothing (the baseline).
``frustum``
    the LiDAR points projecting into a detection's box or mask within the object's
    depth range (from the depth image, or from the LiDAR points themselves).
``rgbd-cluster-nn``
    the paper's method: cluster the RGB-D points in the box, keep the object's
    cluster, match it to the LiDAR by nearest-neighbour search.

Both camera-driven strategies can complete partly matched objects by region
growing and compensate the camera-to-LiDAR time offset (options ``grow``,
``compensate_motion``; see :mod:`.detection_removal`).

The removal stage around the strategy (:mod:`.stage`: LiDAR verification, tracks, moving
clusters, each a sub-table of ``[removal]``) is what the pipeline runs; ``config`` asks
:func:`substage_options` for the sub-tables' options.
"""

from __future__ import annotations

from ..hookspecs import hookimpl
from ..providers import Provider
from ..types import Detection, Frame, RemovalResult
from .frustum import FrustumRemoval, FrustumRemovalParams
from .rgbd_cluster import RgbdClusterRemoval, RgbdClusterRemovalParams
from .stage import SUBSTAGES, RemovalStage, substage_options

__all__ = ["NoRemoval", "FrustumRemoval", "RgbdClusterRemoval", "RemovalStage", "SUBSTAGES", "substage_options"]


class NoRemoval:
    """Removes nothing: the baseline (SLAM on the raw scans)."""

    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        return RemovalResult.nothing()


@hookimpl
def dynfilter_providers() -> list[Provider]:
    return [
        Provider("removal", "none", NoRemoval, "remove nothing (the baseline: SLAM on raw scans)"),
        Provider(
            "removal",
            "frustum",
            FrustumRemoval,
            "LiDAR points in each detection's box/mask and depth range (depth image or LiDAR-derived)",
            FrustumRemovalParams,
        ),
        Provider(
            "removal",
            "rgbd-cluster-nn",
            RgbdClusterRemoval,
            "the paper's method: cluster the RGB-D points in each box, match the object's cluster to "
            "the LiDAR by nearest-neighbour search",
            RgbdClusterRemovalParams,
        ),
    ]
