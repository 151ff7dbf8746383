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
from scipy import ndimage

from ..providers import option
from ..types import Detection, Frame, Rejection, RemovalResult
from .class_sizes import ClassSizes, ObjectSize
from .floor import local_floor_height
from .person_shape import thickness

__all__ = ["VerifyParams", "ObjectCluster", "object_cluster", "shape_problem", "PersonVerifier"]

#: Radius (x/y, m) around a detection's points where its object is looked for.
NEIGHBOURHOOD_RADIUS = 2.5
#: Radius (x/y, m) searched for the floor when the neighbourhood holds none (far, sparse rings).
FAR_FLOOR_RADIUS = 5.0
#: Points of one object are never more than this apart in height (LiDAR rings at 40 m: ~0.3 m), m.
VERTICAL_GAP = 0.6
#: Points farther from the sensor than the seeds' median range plus the class's radius and this are
#: behind the object; points nearer than its nearest seed by this are in front of it, m.
BEHIND_GAP, FRONT_GAP = 0.1, 0.3
#: The object's top is measured within this share of the class's radius around the seeds' centre.
TOP_RADIUS_SHARE = 0.5
#: Nothing this far above the floor is part of an object anyone removes (canopies, ceilings), m.
OBJECT_CEILING = 4.0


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
        "size priors CLASS=WIDTHxLENGTHxHEIGHT (m) of the verified classes (the strategy's when it has them)",
    )
    default_size: str = option("1.0x1.0x2.0", "size prior of classes not in class_sizes")


@dataclass
class ObjectCluster:
    """The LiDAR object a detection's points belong to.

    ``indices``: sorted int64 scan indices of its points (above the ground band);
    ``floor``: local floor height (LiDAR z); ``top``: its highest point above the
    floor; ``footprint``: its extent along its principal horizontal axis;
    ``spread``: RMS horizontal distance of its points from its centre; ``thickness``: their spread across
    their narrow horizontal axis (all m).
    ``neighbourhood``: the scan indices it was cut from.
    """

    indices: np.ndarray
    floor: float
    centre: np.ndarray
    top: float
    footprint: float
    spread: float
    neighbourhood: np.ndarray
    thickness: float = 0.0


def _components(xy: np.ndarray, voxel: float, tolerance: float) -> np.ndarray:
    """Single-linkage clusters of points in the ground plane; a label per point.

    On an occupancy grid of ``voxel`` cells dilated by half the tolerance (cells up
    to ``tolerance`` apart then touch), labelled by ``scipy.ndimage.label``: for the
    few thousand points around one object far cheaper than KD-tree pairs.
    """
    cells = np.floor((xy - xy.min(axis=0)) / voxel).astype(np.int64)
    shape = tuple(cells.max(axis=0) + 3)
    grid = np.zeros(shape, dtype=bool)
    grid[cells[:, 0] + 1, cells[:, 1] + 1] = True
    reach = max(1, int(round(0.5 * tolerance / voxel)))
    structure = np.ones((2 * reach + 1, 2 * reach + 1), dtype=bool)
    labels, _ = ndimage.label(ndimage.binary_dilation(grid, structure), structure=np.ones((3, 3), dtype=bool))
    return labels[cells[:, 0] + 1, cells[:, 1] + 1]


def _shape(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Centre (x/y), footprint along the principal axis, RMS horizontal spread of N x 3 points."""
    xy = points[:, :2].astype(np.float64)
    centre = xy.mean(axis=0)
    offset = xy - centre
    spread = float(np.sqrt(np.mean(np.einsum("ij,ij->i", offset, offset))))
    if len(xy) < 3:
        return centre, float(np.ptp(xy, axis=0).max()), spread
    _, vectors = np.linalg.eigh(offset.T @ offset)
    along = offset @ vectors
    return centre, float(np.ptp(along, axis=0).max()), spread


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
    x, y, z = columns if columns is not None else (points[:, 0], points[:, 1], points[:, 2])
    seed_points = points[seeds]
    centre = np.median(seed_points[:, :2], axis=0)
    reach = NEIGHBOURHOOD_RADIUS + float(np.max(np.linalg.norm(seed_points[:, :2] - centre, axis=1)))
    band = np.flatnonzero(np.abs(x - np.float32(centre[0])) <= reach)
    dx, dy = x[band] - np.float32(centre[0]), y[band] - np.float32(centre[1])
    near = band[dx * dx + dy * dy <= np.float32(reach * reach)]
    ceiling = float(seed_points[:, 2].min()) + 0.1
    floor = local_floor_height(
        points[near], centre, inner_radius=size.horizontal_radius, outer_radius=reach, ceiling=ceiling
    )
    if floor is None:
        floor = local_floor_height(
            points, centre, inner_radius=size.horizontal_radius, outer_radius=FAR_FLOOR_RADIUS + reach, ceiling=ceiling
        )
    if floor is None:  # no floor seen at all: the lowest of the object's own points stands on it
        floor = float(seed_points[:, 2].min()) - params.ground_band
    height = z[near] - np.float32(floor)
    # Only what lies at the object's range from the sensor: a wall behind a person or a car in front of
    # one joins them in the ground plane but not in range (a truck's side, at the seeds' range, stays).
    seed_range = np.hypot(seed_points[:, 0], seed_points[:, 1])
    near_range = np.hypot(x[near], y[near])
    at_range = (near_range <= float(np.median(seed_range)) + size.horizontal_radius + BEHIND_GAP) & (
        near_range >= seed_range.min() - FRONT_GAP
    )
    candidates = near[(height > params.ground_band) & (height < OBJECT_CEILING) & at_range]
    is_seed = np.isin(candidates, seeds)
    if not is_seed.any():
        return None
    chosen = _cluster_of_seeds(points[candidates, :2], is_seed, params.voxel_size, params.cluster_tolerance)
    limit = params.footprint_tolerance * max(size.width, size.length)
    members = candidates[chosen]
    _, footprint, _ = _shape(points[members])
    too_tall = float(points[members, 2].max()) - floor > params.max_height_share * size.height
    if footprint > limit or too_tall:  # a wall or a car beside the person may be joined to them: split
        split = _cluster_of_seeds(
            points[members, :2], np.isin(members, seeds), min(params.voxel_size, 0.05), params.split_tolerance
        )
        members = members[split]
    members = _vertically_connected(members, points[members, 2], float(np.median(seed_points[:, 2])))
    member_points = points[members]
    middle, footprint, spread = _shape(member_points)
    return ObjectCluster(
        np.sort(members).astype(np.int64),
        float(floor),
        middle,
        _column_top(member_points, centre, size) - floor,
        footprint,
        spread,
        near,
        thickness(member_points[:, :2]),
    )


def _column_top(points: np.ndarray, centre_xy, size: ObjectSize) -> float:
    """The highest point right above the seeds' centre (within ``TOP_RADIUS_SHARE`` of the class's radius):
    a truck's side rises above the box it was mistaken in; a pillar beside a person does not rise *over*
    them. The whole object's top when nothing is that close."""
    offset = points[:, :2] - np.asarray(centre_xy, dtype=np.float32)
    radius = TOP_RADIUS_SHARE * size.horizontal_radius
    above = np.einsum("ij,ij->i", offset, offset) <= radius * radius
    return float(points[above, 2].max() if above.any() else points[:, 2].max())


def _vertically_connected(members: np.ndarray, z: np.ndarray, seed_height: float) -> np.ndarray:
    """The members in the run of heights (no gap over ``VERTICAL_GAP``) around the seeds' median height:
    an awning or a branch above a person, a car bonnet below an arm, joins them in the ground plane only."""
    order = np.argsort(z)
    heights = z[order]
    breaks = np.flatnonzero(np.diff(heights) > VERTICAL_GAP)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks + 1, [len(heights)]])
    run = int(np.clip(np.searchsorted(heights[starts], seed_height, side="right") - 1, 0, len(starts) - 1))
    return members[order[starts[run] : ends[run]]]


def _cluster_of_seeds(xy: np.ndarray, is_seed: np.ndarray, voxel: float, tolerance: float) -> np.ndarray:
    """Bool mask of the points in the cluster holding most of the seed points."""
    labels = _components(xy, voxel, tolerance)
    best = int(np.argmax(np.bincount(labels[is_seed])))
    return labels == best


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

    def apply(self, frame: Frame, detections: list[Detection], result: RemovalResult) -> RemovalResult:
        """``result`` with the rejected detections' points taken out (and verified ones grown whole)."""
        from .person_extent import whole_object

        if not self.params.enabled or not result.per_detection:
            return result
        points = frame.points
        columns = tuple(np.ascontiguousarray(points[:, k]) for k in range(3))
        kept: dict[int, np.ndarray] = {}
        rejected: list[Rejection] = list(result.rejected)
        for index, indices in result.per_detection.items():
            if len(indices) == 0:
                kept[index] = indices
                continue
            detection = detections[index]
            size = self.sizes[detection.class_name]
            cluster = object_cluster(points, indices, size, self.params, columns)
            problem = shape_problem(cluster, size, self.params)
            if problem is not None and problem[0] == "wide" and detection.score >= self.params.confident_score:
                # Wider than the class yet no taller: a confident detection against a lower object (a
                # person at a car door) keeps what the strategy matched; growing would take the car.
                kept[index] = indices[points[indices, 2] > cluster.floor + self.params.floor_clearance]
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
                kept[index] = indices[points[indices, 2] > cluster.floor + self.params.floor_clearance]
        parts = [v for v in kept.values() if len(v)]
        removed = np.unique(np.concatenate(parts)).astype(np.int64) if parts else np.empty(0, dtype=np.int64)
        # Points the strategy removed without any detection (none today) are kept as they were.
        unattributed = np.setdiff1d(result.removed, np.concatenate(list(result.per_detection.values())))
        removed = np.union1d(removed, unattributed).astype(np.int64)
        return replace(result, removed=removed, per_detection=kept, rejected=rejected)
