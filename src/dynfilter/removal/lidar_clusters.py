"""Ground removal and Euclidean clustering of one LiDAR scan, shared by the tracking stages.

A scan is cut into objects in four vectorised steps:

1. **Crop** to ``min_range < r_xy < max_range`` (drops the robot's own body and far,
   sparse returns that cost time and are never tracked reliably).
2. **Ground**: a plane ``z = a x + b y + c`` fitted to the lowest surface within
   ``ground_radius`` (:func:`fit_ground_plane`, trimmed least squares). Points less
   than ``ground_tolerance`` above it are ground;
   points more than ``max_height`` above it (ceiling, lamps) are left out as well.
3. **Clustering in the ground plane**: the remaining points are binned into
   ``voxel_size`` cells in x/y, and cells closer than ``cluster_tolerance`` are linked
   (cKDTree pairs + connected components), i.e. single-linkage Euclidean clustering
   of the voxel-downsampled scan in the ground plane. Clustering in x/y rather than
   3-D is deliberate: a VLP-16's rings are 2 degrees apart (35 cm at 10 m), so a
   3-D tolerance small enough to keep a person apart from a wall would cut the
   person into one piece per ring; in the ground plane all rings of a person fall
   onto one footprint.
4. **Labels back to every input point**: each point takes its cell's cluster; points
   of the ground band that are close above the floor (feet, shoes: between
   ``floor_clearance`` and ``ground_tolerance``) join the cluster whose cells they
   are within one voxel of, so a removed person keeps their feet.

The result, :class:`ScanClusters`, carries per-point labels and per-cluster
statistics (centroid, axis-aligned extent in the LiDAR frame, point counts).
:func:`cluster_scan` keeps the last result, so the tracker and the moving-object
filter cluster each scan only once when they share parameters.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..providers import option

__all__ = ["ClusterParams", "ScanClusters", "cluster_scan", "clear_cache", "fit_ground_plane"]


@dataclass(frozen=True)
class ClusterParams:
    """Parameters of :func:`cluster_scan`; options of the tracker and the moving-object filter,
    whose params inherit them (:meth:`of` takes them back out)."""

    voxel_size: float = option(0.1, "cell size of the ground-plane grid the scan is clustered on, m", min=0.01)
    cluster_tolerance: float = option(
        0.25, "cells closer than this belong to one cluster (single linkage), m", min=0.01
    )
    min_range: float = option(0.4, "points closer than this (x/y) to the sensor are ignored (robot body), m", min=0.0)
    max_range: float = option(25.0, "points farther than this (x/y) are not clustered, m", min=0.5)
    fit_ground: bool = option(True, "fit the floor plane to every scan (false: a flat floor at ground_height)")
    ground_height: float = option(-0.5, "height of the floor in the LiDAR frame when fit_ground is false, m")
    ground_radius: float = option(10.0, "the floor plane is fitted to the points within this radius, m", min=1.0)
    ground_tolerance: float = option(0.15, "points less than this above the floor are ground, m", min=0.0)
    floor_clearance: float = option(0.04, "low points (feet) above this join the cluster right above them, m", min=0.0)
    max_height: float = option(2.3, "points more than this above the floor (ceiling) are left out, m", min=0.1)

    @classmethod
    def of(cls, params: ClusterParams) -> ClusterParams:
        """The clustering parameters alone, out of a params object that inherits them (a cache key
        shared by the stages that cluster the same scan alike)."""
        return cls(**{item.name: getattr(params, item.name) for item in fields(cls)})


@dataclass
class ScanClusters:
    """The clusters of one scan.

    ``labels`` is one int32 per input point: the cluster index, or -1 (ground, out of
    range, above ``max_height``). Per cluster k: ``centroid[k]`` (mean of its points,
    LiDAR frame), ``minimum[k]``/``maximum[k]`` (axis-aligned bounds; for clusters
    wider than :data:`EXACT_BOUNDS_BELOW` x/y at cell resolution and z nan),
    ``counts[k]`` (points). ``height_above_ground`` is N float32 (nan outside the crop).
    ``ground`` is the fitted plane ``(a, b, c)`` with ``z = a x + b y + c``.
    The ground-plane grid: ``cell_xy`` (C x 2, cell centres), ``cell_label`` (C, the
    cluster of each cell) and ``cell_of_point`` (N int32, -1 for points not in a cell:
    ground, feet, out of range).
    """

    labels: np.ndarray
    centroid: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray
    counts: np.ndarray
    height_above_ground: np.ndarray
    ground: tuple[float, float, float]
    cell_of_point: np.ndarray | None = None
    cell_xy: np.ndarray | None = None
    cell_label: np.ndarray | None = None
    memo: dict = field(default_factory=dict)  # derived per-scan results shared by the stages
    _order: np.ndarray | None = None
    _starts: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.counts)

    @property
    def extent(self) -> np.ndarray:
        """K x 3 size of each cluster's axis-aligned box, m."""
        return self.maximum - self.minimum

    @property
    def footprint(self) -> np.ndarray:
        """K: the larger horizontal side of each cluster's box, m."""
        extent = self.extent
        return np.maximum(extent[:, 0], extent[:, 1])

    @property
    def top(self) -> np.ndarray:
        """K: height of each cluster's highest point above the floor, m."""
        a, b, c = self.ground
        return self.maximum[:, 2] - (a * self.centroid[:, 0] + b * self.centroid[:, 1] + c)

    def members(self, cluster: int) -> np.ndarray:
        """Sorted int64 indices (into the full scan) of the points of one cluster (feet included)."""
        if self._order is None:
            # One sort over the points of the small clusters (the ones anyone asks about);
            # walls and other big clusters are found by a scan of the labels when asked.
            small = np.flatnonzero(self.counts <= SMALL_CLUSTER_POINTS)
            is_small = np.zeros(len(self) + 1, dtype=bool)
            is_small[small] = True
            chosen = np.flatnonzero(is_small[self.labels])  # labels of -1 index the False sentinel
            order = chosen[np.argsort(self.labels[chosen], kind="stable")]
            starts = np.searchsorted(self.labels[order], np.arange(len(self) + 1))
            self._order, self._starts = order.astype(np.int64), starts
        if self.counts[cluster] > SMALL_CLUSTER_POINTS:
            return np.flatnonzero(self.labels == cluster).astype(np.int64)
        return self._order[self._starts[cluster] : self._starts[cluster + 1]]

    def labelled_counts(self) -> np.ndarray:
        """K: points per cluster including the feet joined below it (``counts`` has the band only)."""
        if "labelled_counts" not in self.memo:
            self.memo["labelled_counts"] = np.bincount(self.labels[self.labels >= 0], minlength=len(self))
        return self.memo["labelled_counts"]

    def members_of(self, clusters) -> np.ndarray:
        """Sorted unique int64 indices of the points of several clusters."""
        clusters = list(clusters)
        if not clusters:
            return np.empty(0, dtype=np.int64)
        return np.sort(np.concatenate([self.members(k) for k in clusters]))


def fit_ground_plane(
    points: np.ndarray, *, radius: float = 10.0, band: float = 0.3, tolerance: float = 0.06
) -> tuple[float, float, float]:
    """Fit the floor ``z = a x + b y + c`` (LiDAR frame) to the lowest surface near the sensor.

    The floor is the lowest large surface: among the points within ``radius`` that
    are less than ``band`` above the 2nd height percentile (robust to a few returns
    below the floor), the most populated 2 cm height bin is a first, flat guess; a
    least-squares plane is then fitted twice to the points within ``tolerance`` of the
    current plane (walls and people standing on the floor drop out). Falls back to a flat floor at the low
    percentile when there are too few points.
    """
    r2 = points[:, 0] ** 2 + points[:, 1] ** 2
    near = points.take(np.flatnonzero(r2 < radius**2), axis=0)  # (take: a fraction of boolean indexing's cost)
    if len(near) < 10:
        near = points
    if len(near) == 0:
        return 0.0, 0.0, 0.0
    z = near[:, 2]
    low = float(np.percentile(z, 2.0))
    # First guess: a flat floor at the most populated height among the lowest points
    # (the floor is a dense horizontal surface; walls spread over all heights).
    candidates = z[z < low + band]
    if len(candidates) < 10:
        return 0.0, 0.0, low
    counts, edges = np.histogram(candidates, bins=max(1, int(np.ceil(band / 0.02))), range=(low, low + band))
    peak = int(np.argmax(counts))
    plane = np.array([0.0, 0.0, 0.5 * (edges[peak] + edges[peak + 1])])
    for _ in range(2):
        residual = np.abs(near[:, 0] * plane[0] + near[:, 1] * plane[1] + plane[2] - z)
        inliers = near.take(np.flatnonzero(residual < tolerance), axis=0)
        if len(inliers) < 10:
            break
        plane = _lstsq_plane(inliers)
    return float(plane[0]), float(plane[1]), float(plane[2])


def _lstsq_plane(points: np.ndarray) -> np.ndarray:
    """Least-squares ``(a, b, c)`` of ``z = a x + b y + c`` through N x 3 points."""
    points = points.astype(np.float64)
    design = np.column_stack([points[:, :2], np.ones(len(points))])
    solution, *_ = np.linalg.lstsq(design, points[:, 2], rcond=None)
    return solution


#: Clusters whose ground-plane box is larger than this (m) get only cell-resolution x/y
#: bounds and no z bounds (nan): they are walls, not objects anyone tracks.
EXACT_BOUNDS_BELOW = 3.0

#: Clusters with at most this many points are indexed for :meth:`ScanClusters.members`.
SMALL_CLUSTER_POINTS = 5000

_CACHE_SIZE = 2
_cache: list[tuple[np.ndarray, ClusterParams, ScanClusters]] = []


def clear_cache() -> None:
    """Forget the kept clusterings (benchmarks timing each stage from scratch)."""
    _cache.clear()


def cluster_scan(points: np.ndarray, params: ClusterParams) -> ScanClusters:
    """Cluster one scan (N x 3, LiDAR frame); see the module docstring for the steps.

    The last results are kept: calling again with the same array object and the
    same parameters returns the result without recomputing (the tracker and the
    moving-object filter share one clustering per scan). The cache holds a
    reference to the array, so an identical object always means the identical scan.
    """
    for cached_points, cached_params, result in _cache:
        if cached_points is points and cached_params == params:
            return result
    result = _cluster(np.asarray(points, dtype=np.float32), params)
    _cache.insert(0, (points, params, result))
    del _cache[_CACHE_SIZE:]
    return result


def _cluster(points: np.ndarray, p: ClusterParams) -> ScanClusters:
    # Column views and whole-scan element-wise arithmetic: cheaper than gathering
    # the cropped points into new arrays first.
    n = len(points)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r2 = x * x + y * y
    if not p.fit_ground:
        ground = (0.0, 0.0, float(p.ground_height))
    else:
        # Every eighth point is plenty for the floor fit and eight times cheaper.
        ground = fit_ground_plane(points[::8], radius=min(p.ground_radius, p.max_range))
    a, b, c = ground
    height = (z - (a * x + b * y + c)).astype(np.float32)
    crop = (r2 > p.min_range**2) & (r2 < p.max_range**2)  # NaN points fail both
    height[~crop] = np.nan
    labels = np.full(n, -1, dtype=np.int32)
    band_index = np.flatnonzero(crop & (height > p.ground_tolerance) & (height < p.max_height))
    if len(band_index) == 0:
        return ScanClusters(
            labels,
            np.empty((0, 3)),
            np.empty((0, 3)),
            np.empty((0, 3)),
            np.empty(0, dtype=np.int64),
            height,
            ground,
            np.full(n, -1, dtype=np.int32),
            np.empty((0, 2)),
            np.empty(0, dtype=np.int32),
        )

    # Ground-plane cells on a dense grid over the crop: a lookup table instead of a sort.
    inverse = 1.0 / p.voxel_size
    width = int(np.ceil(2.0 * p.max_range * inverse)) + 2
    bx, by, bz = x[band_index], y[band_index], z[band_index]
    column = ((bx + p.max_range) * inverse).astype(np.int64)
    keys = column * width + ((by + p.max_range) * inverse).astype(np.int64)
    occupied = np.zeros(width * width, dtype=bool)
    occupied[keys] = True
    cell_keys = np.flatnonzero(occupied)
    lookup = np.empty(width * width, dtype=np.int32)
    lookup[cell_keys] = np.arange(len(cell_keys), dtype=np.int32)
    cell_of_point = lookup[keys]

    # Cells closer than the tolerance are linked; clusters are the connected components.
    cell_xy = (np.stack([cell_keys // width, cell_keys % width], axis=1) + 0.5) * p.voxel_size - p.max_range
    tree = cKDTree(cell_xy)
    pairs = tree.query_pairs(p.cluster_tolerance, output_type="ndarray")
    n_cells = len(cell_keys)
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n_cells, n_cells))
    n_clusters, cell_label = connected_components(graph, directed=False)
    point_label = cell_label[cell_of_point].astype(np.int32)
    labels[band_index] = point_label
    cell_of_all = np.full(n, -1, dtype=np.int32)
    cell_of_all[band_index] = cell_of_point

    # Per-cluster statistics of the band points (feet joined below do not move boxes).
    counts = np.bincount(point_label, minlength=n_clusters).astype(np.int64)
    columns = (bx, by, bz)
    centroid = (
        np.stack([np.bincount(point_label, column, minlength=n_clusters) for column in columns], axis=1)
        / np.maximum(counts, 1)[:, None]
    )
    # Bounds: from the cells for every cluster (cheap: a few thousand cells), exact from
    # the points only for clusters small enough to be an object of interest -- walls
    # and floors-to-ceiling structures are most of the points and need no exact box.
    # (Sorting and reducing segments: np.minimum.at is erratic, up to 100x slower on
    # real scans than on random data.)
    half = 0.5 * p.voxel_size
    cell_order = np.argsort(cell_label, kind="stable")
    cell_starts = np.searchsorted(cell_label[cell_order], np.arange(n_clusters))
    minimum = np.full((n_clusters, 3), np.nan)
    maximum = np.full((n_clusters, 3), np.nan)
    minimum[:, :2] = np.minimum.reduceat(cell_xy[cell_order], cell_starts, axis=0) - half
    maximum[:, :2] = np.maximum.reduceat(cell_xy[cell_order], cell_starts, axis=0) + half
    small = np.flatnonzero(np.max(maximum[:, :2] - minimum[:, :2], axis=1) <= EXACT_BOUNDS_BELOW)
    if len(small):
        local = np.full(n_clusters, -1, dtype=np.int64)
        local[small] = np.arange(len(small))
        point_local = local[point_label]
        chosen = np.flatnonzero(point_local >= 0)
        order = chosen[np.argsort(point_local[chosen], kind="stable")]
        starts = np.searchsorted(point_local[order], np.arange(len(small)))
        ordered = points.take(band_index[order], axis=0)
        minimum[small] = np.minimum.reduceat(ordered, starts, axis=0)
        maximum[small] = np.maximum.reduceat(ordered, starts, axis=0)

    # Feet and shoes: low points right below a cluster's cells join it.
    low = np.flatnonzero(crop & (height > p.floor_clearance) & (height <= p.ground_tolerance))
    if len(low):
        distance, nearest = tree.query(points.take(low, axis=0)[:, :2], distance_upper_bound=p.voxel_size)
        near = np.isfinite(distance)
        labels[low[near]] = cell_label[nearest[near]]
    return ScanClusters(
        labels, centroid, minimum, maximum, counts, height, ground, cell_of_all, cell_xy, cell_label.astype(np.int32)
    )
