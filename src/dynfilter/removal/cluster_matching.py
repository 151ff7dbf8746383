"""Step 5 of ``rgbd-cluster-nn``: the LiDAR points within ``match_radius`` of each camera cluster.

The candidate LiDAR points (those in some cluster's widened bounding box) are voxel-downsampled once per
frame; each LiDAR voxel is matched to a cluster when its centroid's nearest cluster point (cKDTree) is
within the radius. Voxels inside exactly one cluster's widened box match when a cluster point shares a
small cell with them, else are searched in one KD-tree of all clusters' points (nearer points than the
radius can only be that cluster's); only voxels in several boxes are searched cluster by cluster.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from ..pointcloud import voxel_keys
from .small_stats import sorted_with_order

__all__ = ["match_clusters", "bounding_boxes"]

#: KD-trees of the clusters built by the sliding midpoint rule, without shrinking nodes to their points: half
#: the building time; leaves of 32 points (not 16): ~5% less building and querying on a frame's clusters
#: (a few thousand points); a nearest-neighbour query is exact whatever the tree's shape.
FAST_TREE = {"balanced_tree": False, "compact_nodes": False, "leafsize": 32}


def match_clusters(
    points: np.ndarray,
    clusters: dict[int, np.ndarray],
    *,
    radius: float,
    voxel_size: float,
    candidates: np.ndarray | None = None,
    bounded: bool = False,
) -> dict[int, np.ndarray]:
    """Scan indices within ``radius`` of each cluster (by key): nearest-neighbour radius search.

    The scan's points near some cluster (inside its bounding box widened by the
    radius and a voxel; ``candidates``, when given, are the only points looked at)
    are voxel-downsampled once per frame: with ``voxel_size > 0`` they are
    represented by their voxels' centroids and every point of a matched voxel is
    reported; with 0, by themselves. Each LiDAR voxel is matched when its nearest
    cluster point (cKDTree) is within ``radius``. ``bounded``: the candidates are
    already exactly the points in some cluster's widened bounding box (the caller
    found them per frame), so that test is not repeated.
    """
    if not clusters:
        return {}
    pool = np.arange(len(points)) if candidates is None else np.asarray(candidates, dtype=np.int64)
    if bounded:
        candidates = pool
    else:
        pool_points = points[pool]
        near = np.zeros(len(pool), dtype=bool)
        pad = radius + voxel_size
        for cluster in clusters.values():
            low, high = cluster.min(axis=0) - pad, cluster.max(axis=0) + pad
            near |= np.all((pool_points >= low) & (pool_points <= high), axis=1)
        candidates = pool[near]
    if len(candidates) == 0:
        return {key: candidates for key in clusters}
    candidate_points = points.take(candidates, axis=0).astype(np.float64)
    if voxel_size > 0:
        voxel_of, counts = _voxel_numbers(voxel_keys(candidate_points, voxel_size))
        centroids = np.empty((len(counts), 3))
        for axis in range(3):  # a bin's sum runs over its points in input order, however the bins are numbered
            centroids[:, axis] = (
                np.bincount(voxel_of, weights=candidate_points[:, axis], minlength=len(counts)) / counts
            )
    else:
        voxel_of, centroids = np.arange(len(candidates)), candidate_points
    keys = list(clusters)
    hit = _matched_voxels([clusters[key] for key in keys], centroids, radius).take(voxel_of, axis=1)  # per point
    return {key: candidates.take(hit[k].nonzero()[0]) for k, key in enumerate(keys)}


def _voxel_numbers(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each key's voxel number (0..V-1, in key order) and each voxel's count: ``np.unique``'s inverse and
    counts, by one sort (the order among equal keys changes no number)."""
    ordered, order = sorted_with_order(keys)
    first = np.empty(len(keys), dtype=bool)
    first[:1] = True
    np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
    numbers = np.empty(len(keys), dtype=np.int64)
    numbers[order] = np.cumsum(first) - 1
    return numbers, np.diff(np.append(first.nonzero()[0], len(keys)))


def bounding_boxes(clusters: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each (non-empty) cluster's lowest and highest coordinates, K x 3 each (one reduction for all)."""
    # (ufunc.reduceat: min(axis=0) of an N x 3 array takes ~20x longer here, the same values)
    sizes = np.array([len(c) for c in clusters])
    stacked, starts = (np.concatenate(clusters) if len(clusters) > 1 else clusters[0]), np.cumsum(sizes) - sizes
    return np.minimum.reduceat(stacked, starts, axis=0), np.maximum.reduceat(stacked, starts, axis=0)


def _matched_voxels(clusters: list[np.ndarray], centroids: np.ndarray, radius: float) -> np.ndarray:
    """Per cluster, per LiDAR voxel: its nearest cluster point is within ``radius`` (cKDTree's test).

    A voxel can only match a cluster whose bounding box widened by the radius holds it. Voxels in exactly
    one such box match it when they share a small cell with a cluster point (:func:`_surely_within`), else
    are searched in one KD-tree of all clusters' points (nearer points than the radius can only be that
    cluster's); only voxels in several boxes are searched in the trees of those clusters.
    """
    lows, highs = bounding_boxes(clusters)
    lows, highs = lows - radius, highs + radius
    # Per cluster and voxel: inside the box (axis by axis on K x V arrays; np.all over a K x V x 3 array
    # costs ~6x more).
    near = (centroids[:, 0] >= lows[:, :1]) & (centroids[:, 0] <= highs[:, :1])
    for axis in (1, 2):
        near &= (centroids[:, axis] >= lows[:, axis : axis + 1]) & (centroids[:, axis] <= highs[:, axis : axis + 1])
    hit = np.zeros_like(near)
    boxes_per_voxel = near.sum(axis=0)
    single = (boxes_per_voxel == 1).nonzero()[0]
    if len(single):
        stacked = np.concatenate(clusters) if len(clusters) > 1 else clusters[0]
        # Voxels sharing a small cell with a cluster point match without a search (their nearest point is
        # nearer still); the tree is searched for the others only.
        sure = _surely_within(stacked, centroids.take(single, axis=0), radius)
        hit[np.argmax(near[:, single[sure]], axis=0), single[sure]] = True
        single = single[~sure]
    if len(single):
        tree = cKDTree(stacked, **FAST_TREE)
        distance, _ = tree.query(centroids.take(single, axis=0), k=1, distance_upper_bound=radius)
        found = single[np.isfinite(distance)]
        hit[np.argmax(near[:, found], axis=0), found] = True
    shared = boxes_per_voxel > 1
    if shared.any():
        for k in near[:, shared].any(axis=1).nonzero()[0].tolist():
            queried = (shared & near[k]).nonzero()[0]
            distance, _ = cKDTree(clusters[k], **FAST_TREE).query(centroids[queried], k=1, distance_upper_bound=radius)
            hit[k, queried[np.isfinite(distance)]] = True
    return hit


#: Offsets (in cells) of the grids :func:`_surely_within` looks at: two, half a cell apart, find most matched
#: voxels (one grid: about half of them).
SURE_GRID_SHIFTS = (0.0, 0.5)
#: Cells (a flag each) of the grid over the points and queries beyond which :func:`_surely_within` gives up.
MAX_SURE_CELLS = 4_000_000


def _surely_within(points: np.ndarray, queries: np.ndarray, radius: float) -> np.ndarray:
    """Bool per query (float64 M x 3): some point (N x 3) shares its cell of side ``radius / 2`` in one of
    the grids ``SURE_GRID_SHIFTS``. Such a point is at most the cell's diagonal, ``0.87 * radius``, away (a
    margin far beyond any rounding): cKDTree's nearest-point test within ``radius`` holds for the query.
    (False: not known; the tree decides.)"""
    sure = np.zeros(len(queries), dtype=bool)
    if not radius > 0 or len(points) == 0:
        return sure
    # In cells from the lowest corner, one row per axis (contiguous rows: the cheapest arithmetic here);
    # the points, then the queries. (Rounding here moves a cell's bounds by far less than the margin.)
    scaled = np.empty((3, len(points) + len(queries)))
    scaled[:, : len(points)], scaled[:, len(points) :] = points.T, queries.T
    scaled -= scaled.min(axis=1)[:, None]
    scaled *= 2.0 / radius
    extent = scaled.max(axis=1).tolist()
    for shift in SURE_GRID_SHIFTS:
        # (numbered from 1 in grids of one more cell than needed: the same float sum as below, but no cell
        # can ever fall outside)
        sizes = [math.floor(e + (shift + 1.0)) + 2 for e in extent] if all(map(math.isfinite, extent)) else [0]
        if not 0 < math.prod(sizes) <= MAX_SURE_CELLS:  # no shortcut
            return np.zeros(len(queries), dtype=bool)
        rows = np.floor(scaled + (shift + 1.0))
        # Cell numbers: small integers, exact in float64.
        cells = ((rows[0] * sizes[1] + rows[1]) * sizes[2] + rows[2]).astype(np.int64)
        occupied = np.zeros(math.prod(sizes), dtype=bool)
        occupied[cells[: len(points)]] = True
        sure |= occupied.take(cells[len(points) :])
    return sure
