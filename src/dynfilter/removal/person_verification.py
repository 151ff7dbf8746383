"""LiDAR verification of every detection: removed only if its LiDAR cluster has the class's shape.

A camera detector scores a truck's red side or a parked bicycle as a person now
and then; the strategy (``frustum``) then removes the points in the box's depth
range, bounded by the class's size but never questioned. This step, run after
the strategy, looks at the LiDAR object the strategy's points belong to:

1. **the object**: the scan's points within ``NEIGHBOURHOOD_RADIUS`` (x/y) of the
   strategy's points, above the local floor (:mod:`.floor`) by ``ground_band``,
   are clustered in the ground plane (single linkage over ``voxel_size`` cells
   ``cluster_tolerance`` apart, as :mod:`.lidar_clusters` does for the whole scan);
   the cluster holding most of the strategy's points is the object. Only points
   at the object's range from the sensor take part (a wall behind, a car in front
   are left out). When that cluster is wider or taller than the class (two people
   side by side, a person at a car door or by a wall), it is split once more at
   ``split_tolerance``, and the part holding most seeds is kept, within one
   vertical run (no gap over ``VERTICAL_GAP``: an awning above is not the person);
2. **its shape** against the class's size prior (:mod:`.class_sizes`): the
   height of its top above the floor (right above the strategy's points) (``min_height_share``..``max_height_share``
   of the class's height), its footprint (largest horizontal extent along its
   principal axis, at most ``footprint_tolerance`` x the class's larger side), its
   point spread (RMS horizontal distance from its centre, at most the class's
   radius) and, when it is wider than the class, its thickness (spread across its
   narrow horizontal axis, at most ``thickness_tolerance`` x the class's radius:
   people side by side are a thin row, as the LiDAR sees one side of each; a car's
   corner seen through the box of a person hidden behind the car is thicker).

The objects of all of a frame's detections are found at once, with the same arithmetic as one by
one (:mod:`.verification_clusters`); their shapes are then judged one by one.

A detection that fails is *rejected*: its points are not removed (unless another,
verified detection removes them) and it is recorded in ``RemovalResult.rejected``
with the reason. One exception: an object wider than its class but no taller,
under a detection scoring at least ``confident_score`` (a person stepping out of
a car, the door in their cluster), keeps the strategy's points, ungrown. A verified
detection hands its cluster to :mod:`.person_extent`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..providers import option
from ..types import Detection, Frame, Rejection, RemovalResult
from .class_sizes import ClassSizes, ObjectSize
from .verification_clusters import (  # noqa: F401 (NEIGHBOURHOOD_RADIUS, FAR_FLOOR_RADIUS: public here too)
    FAR_FLOOR_RADIUS,
    NEIGHBOURHOOD_RADIUS,
    ObjectCluster,
    object_clusters,
)

__all__ = ["VerifyParams", "ObjectCluster", "object_cluster", "shape_problem", "PersonVerifier"]


@dataclass(frozen=True)
class VerifyParams:
    """Options of the LiDAR verification (config table ``[removal.verify]``)."""

    enabled: bool = option(
        True,
        "remove a detection's points only if its LiDAR cluster has the class's "
        "shape (height above the floor, footprint, spread); rejected detections are recorded with the reason",
    )
    whole_object: bool = option(
        False,
        "grow each verified detection to its whole LiDAR cluster (feet to "
        "head, arms beyond the box, points outside the image), bounded by the class's size",
    )
    voxel_size: float = option(0.1, "cell size of the ground-plane grid the object is clustered on, m", min=0.01)
    cluster_tolerance: float = option(0.25, "cells closer than this belong to one object, m", min=0.01)
    split_tolerance: float = option(0.12, "an object wider than its class is split again at this, m", min=0.01)
    ground_band: float = option(
        0.15,
        "points less than this above the local floor are left out of the object (the ground band of a street), m",
        min=0.0,
    )
    floor_clearance: float = option(
        0.04, "points of a verified object less than this above its local floor are left in the scan, m", min=0.0
    )
    min_height_share: float = option(
        0.25,
        "the object's top must be at least this share of the class's height above the floor",
        min=0.0,
        max=1.0,
    )
    max_height_share: float = option(1.2, "... and at most this share", min=0.5)
    footprint_tolerance: float = option(
        1.75, "the object's footprint may be at most this many times the class's larger horizontal side", min=0.5
    )
    spread_tolerance: float = option(
        1.25,
        "the RMS horizontal distance of its points from its centre may be at most this many times the class's radius",
        min=0.1,
    )
    thickness_tolerance: float = option(
        0.0,
        "an object wider than the class may be at most this many times the class's radius thick (std. dev. "
        "of its points across its narrow horizontal axis; 0: not tested; the street profile sets 0.3)",
        min=0.0,
    )
    confident_score: float = option(
        0.5,
        "a detection this confident whose object is wider than its class "
        "but not taller (a person at a car door) keeps the strategy's points, without growth",
        min=0.0,
        max=1.0,
    )
    class_sizes: list[str] = option(
        ["person=0.8x0.8x2.0", "cart=1.2x0.8x1.2"],
        "size priors CLASS=WIDTHxLENGTHxHEIGHT (m) of the verified classes, for a strategy without its own; "
        "every built-in strategy has them ([removal] class_sizes, used here too: a change here is an error)",
    )
    default_size: str = option(
        "1.0x1.0x2.0", "size prior of classes not in class_sizes (as class_sizes: for a strategy without its own)"
    )


def object_cluster(
    points: np.ndarray,
    seeds: np.ndarray,
    size: ObjectSize,
    params: VerifyParams,
    columns: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> ObjectCluster | None:
    """The object (see the module docstring) holding most of ``seeds``; None when none is above the floor."""
    if len(seeds) == 0:
        return None
    return object_clusters(points, [seeds], [size], params, columns)[0]


def shape_problem(cluster: ObjectCluster | None, size: ObjectSize, params: VerifyParams) -> tuple[str, str] | None:
    """Why ``cluster`` is not an object of ``size``: ``(kind, message)``, kind one of "empty", "tall",
    "low", "wide", "spread", "thick"; None when it has the class's shape."""
    if cluster is None:
        return "empty", "no LiDAR points above the floor"
    if cluster.top > params.max_height_share * size.height:
        return "tall", (
            f"top {cluster.top:.2f} m above the floor, taller than {params.max_height_share * size.height:.2f}"
        )
    if cluster.top < params.min_height_share * size.height:
        return "low", (
            f"top {cluster.top:.2f} m above the floor, lower than {params.min_height_share * size.height:.2f}"
        )
    limit = params.footprint_tolerance * max(size.width, size.length)
    if cluster.footprint > limit:
        return "wide", f"footprint {cluster.footprint:.2f} m, wider than {limit:.2f}"
    if cluster.spread > params.spread_tolerance * size.horizontal_radius:
        return "spread", (
            f"point spread {cluster.spread:.2f} m, more than {params.spread_tolerance * size.horizontal_radius:.2f}"
        )
    # Wider than one of the class, an object of the class is several side by side -- a thin row, as
    # the LiDAR sees one side of each -- not a car's corner (one person seen all round is not wide).
    thickest = params.thickness_tolerance * size.horizontal_radius
    if thickest > 0 and cluster.footprint > max(size.width, size.length) and cluster.thickness > thickest:
        return (
            "thick",
            f"{cluster.thickness:.2f} m thick across at {cluster.footprint:.2f} m wide, more than {thickest:.2f}",
        )
    return None


class PersonVerifier:
    """The step after the strategy: verify every detection's LiDAR object, optionally grow it whole."""

    def __init__(self, params: VerifyParams | None = None, sizes: ClassSizes | None = None):
        """``sizes``: the strategy's size priors when it has them (one table of sizes per run),
        else the params' ``class_sizes`` and ``default_size``."""
        self.params = params = params or VerifyParams()
        self.sizes = sizes or ClassSizes(list(params.class_sizes), params.default_size)

    def _above_floor(self, indices: np.ndarray, z: np.ndarray, cluster: ObjectCluster) -> np.ndarray:
        """The strategy's points of a detection clear of its object's floor (the road under the feet stays)."""
        return indices[z.take(indices) > cluster.floor + self.params.floor_clearance]

    def apply(self, frame: Frame, detections: list[Detection], result: RemovalResult) -> RemovalResult:
        """``result`` with the rejected detections' points taken out (and verified ones grown whole)."""
        from .person_extent import whole_object

        if not self.params.enabled or not result.per_detection:
            return result
        points = frame.points
        columns = tuple(np.ascontiguousarray(points[:, k]) for k in range(3))
        kept: dict[int, np.ndarray] = {}
        rejected: list[Rejection] = list(result.rejected)
        # Every detection's object at once (one labelling pass); then each one's shape decides.
        verified = [index for index, indices in result.per_detection.items() if len(indices)]
        sizes = [self.sizes[detections[index].class_name] for index in verified]
        seed_sets = [result.per_detection[index] for index in verified]
        clusters = dict(zip(verified, object_clusters(points, seed_sets, sizes, self.params, columns)))
        for index, indices in result.per_detection.items():
            if len(indices) == 0:
                kept[index] = indices
                continue
            detection = detections[index]
            size = self.sizes[detection.class_name]
            cluster = clusters[index]
            problem = shape_problem(cluster, size, self.params)
            if problem is not None and problem[0] == "wide" and detection.score >= self.params.confident_score:
                # Wider than the class yet no taller: a confident detection against a lower object (a
                # person at a car door) keeps what the strategy matched; growing would take the car.
                kept[index] = self._above_floor(indices, columns[2], cluster)
                continue
            if problem is not None:
                rejected.append(Rejection(index, detection, problem[1], len(indices)))
                kept[index] = np.empty(0, dtype=np.int64)
                continue
            if self.params.whole_object:
                kept[index] = whole_object(
                    points,
                    indices,
                    cluster,
                    size,
                    floor_clearance=self.params.floor_clearance,
                    ground_band=self.params.ground_band,
                )
            else:
                kept[index] = self._above_floor(indices, columns[2], cluster)
        # The union of what is kept, and the points the strategy removed without any detection (none
        # today) as they were: flags over the scan (np.unique / np.union1d sort; these are sorted already).
        removed_flags = np.zeros(len(points), dtype=bool)
        attributed = np.zeros(len(points), dtype=bool)
        for chosen in kept.values():
            removed_flags[chosen] = True
        for indices in result.per_detection.values():
            attributed[indices] = True
        removed_flags[result.removed[~attributed[result.removed]]] = True
        removed = removed_flags.nonzero()[0].astype(np.int64)
        return replace(result, removed=removed, per_detection=kept, rejected=rejected)
