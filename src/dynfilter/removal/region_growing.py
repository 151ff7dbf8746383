"""Completing a partly matched object: Euclidean region growing over the LiDAR scan.

Camera-to-LiDAR matching finds only part of a person when the two sensors see
them at different times (a walking person moves ~0.1 m in 100 ms) or from
different places. The rest of the person is whatever is *connected* to the
matched points in the LiDAR scan: points within about ``radius`` of each other
are linked (connected components of the occupancy grid of the bounded points,
``scipy.ndimage.label`` -- Euclidean clustering on a voxel grid, far cheaper than
KD-tree pairs plus a sparse graph), and every component holding matched (seed)
points is taken. Growth is bounded so that it cannot run along a wall or
the floor: only points inside a class-sized upright cylinder around the seeds'
centre and above the local floor (plus a clearance) can be added.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .class_sizes import ObjectSize
from .small_stats import column_medians

__all__ = ["growth_bound", "grow_region"]


def growth_bound(points: np.ndarray, seeds: np.ndarray, size: ObjectSize, *, margin: float,
                 floor_z: float | None, floor_clearance: float,
                 candidates: np.ndarray | None = None) -> np.ndarray:
    """Indices of the scan's points inside the class-sized cylinder around the seeds.

    The cylinder is centred on the seeds' median x/y, has radius
    ``size.horizontal_radius + margin`` and spans from ``floor_clearance`` above
    the floor (or the lowest seed when no floor is known) to ``size.height +
    margin`` above it.
    """
    seed_points = points[seeds]
    centre = column_medians(seed_points[:, :2])
    base = floor_z + floor_clearance if floor_z is not None else float(seed_points[:, 2].min())
    top = (floor_z if floor_z is not None else base) + size.height + margin
    radius = size.horizontal_radius + margin
    subset = points if candidates is None else points[candidates]
    dx = subset[:, 0] - np.float32(centre[0])
    dy = subset[:, 1] - np.float32(centre[1])
    inside = np.flatnonzero((dx * dx + dy * dy <= radius * radius) & (subset[:, 2] >= base) & (subset[:, 2] <= top))
    return inside if candidates is None else candidates[inside]


def grid_components(points: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """Connected components of points on a grid of ``cell`` (x, y, z) sized voxels, 26-neighbourhood.

    Points in touching voxels are linked: single linkage at one to two cells per
    axis (``scipy.ndimage.label`` on the occupancy grid of the bounded points).
    """
    cells = np.floor((points - points.min(axis=0)) / cell).astype(np.int64)
    grid = np.zeros(tuple(cells.max(axis=0) + 1), dtype=bool)
    grid[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    components, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    return components[cells[:, 0], cells[:, 1], cells[:, 2]] - 1


def grow_region(points: np.ndarray, seeds: np.ndarray, size: ObjectSize, *, radius: float, margin: float,
                floor_z: float | None, floor_clearance: float, ring_spacing_deg: float = 0.0,
                min_seed_fraction: float = 0.2, candidates: np.ndarray | None = None,
                barrier: np.ndarray | None = None) -> np.ndarray:
    """Seeds plus the points connected to them within the growth bound (sorted int64 indices).

    Linking runs on a grid of ``radius / 2`` cells (horizontally) over the bounded
    points: points in touching cells are linked. A spinning LiDAR's rings are
    ``ring_spacing_deg`` apart, i.e. ``range * tan(spacing)`` metres vertically on
    the object: vertical links may be that long (times 1.25) so that a person at
    10 m is not cut into one piece per ring. A component is taken when it holds at
    least ``min_seed_fraction`` of the seeds of the best-seeded component: a few
    stray seeds on a nearby wall do not pull that wall in. ``barrier`` points are
    known not to be the object (the camera saw past them or in front of them, see
    :meth:`DetectionRemoval.barrier`): growth neither takes nor crosses them.
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    if len(seeds) > 1 and not np.all(seeds[1:] > seeds[:-1]):  # the callers' seeds are sorted and unique
        seeds = np.unique(seeds)
    if len(seeds) == 0:
        return seeds
    bound = growth_bound(points, seeds, size, margin=margin, floor_z=floor_z, floor_clearance=floor_clearance,
                         candidates=candidates)
    if barrier is not None and len(barrier):
        bound = bound[~sorted_member(bound, np.sort(barrier))]
    nodes = sorted_union(bound, seeds)
    if len(nodes) == len(seeds):
        return seeds
    node_points = points[nodes]
    distance = float(np.linalg.norm(column_medians(node_points[:, :2])))
    vertical = max(2.0 * radius, 1.25 * distance * np.tan(np.radians(ring_spacing_deg)))
    labels = grid_components(node_points, np.array([radius / 2.0, radius / 2.0, vertical / 2.0]))
    is_seed = np.zeros(len(nodes), dtype=bool)
    is_seed[np.searchsorted(nodes, seeds)] = True  # the seeds are among the nodes
    seeds_per_component = np.bincount(labels[is_seed], minlength=labels.max() + 1)
    taken = seeds_per_component >= max(1.0, min_seed_fraction * seeds_per_component.max())
    return sorted_union(seeds, nodes[taken[labels]])


def sorted_member(values: np.ndarray, ascending: np.ndarray) -> np.ndarray:
    """``np.isin(values, ascending)`` for a sorted ``ascending``: a binary search per value."""
    if len(ascending) == 0:
        return np.zeros(len(values), dtype=bool)
    at = np.minimum(np.searchsorted(ascending, values), len(ascending) - 1)
    return ascending[at] == values


def sorted_union(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.union1d(a, b)`` of two integer index arrays: sorted, unique."""
    both = np.concatenate([a, b])
    both.sort()
    if len(both) < 2:
        return both
    keep = np.empty(len(both), dtype=bool)
    keep[0] = True
    np.not_equal(both[1:], both[:-1], out=keep[1:])
    return both[keep]
