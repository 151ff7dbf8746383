"""Strategy ``rgbd-cluster-nn``: the paper's method (Akiba et al., section 3).

For each detection:

1. **RGB-D points in the box**: the depth image inside the box (or instance
   mask) is read with a pixel stride giving about ``depth_samples`` pixels (at
   most ``depth_stride``; small far boxes are read densely) and back-projected with
   :func:`dynfilter.projection.depth_to_points` (a cropped, strided image with
   matching intrinsics, so only the box is touched), then moved into the LiDAR
   frame through ``inv(T_camera_lidar)`` (motion-compensated, see below) and
   voxel-downsampled to ``camera_voxel_size`` (dense).
2. **Floor out**: points less than ``floor_clearance`` above the local floor
   (estimated from the LiDAR around the object) are dropped -- otherwise the floor
   links the person's feet to the wall behind.
3. **Clustering** (``clustering``): by default connected components of a voxel
   grid of ``cluster_eps / 2`` cells (``scipy.ndimage.label``, 26-neighbourhood:
   single linkage at about ``cluster_eps``), or Open3D's DBSCAN (``cluster_eps``,
   ``cluster_min_points``) -- the same clusters here at ~8x the cost; ``eps`` is
   widened for sparsely sampled far objects. **Rule for the person's cluster**: the torso's
   depth group -- the nearest dominant group of depths in the box's central region
   (:mod:`.depth_range`, with the size prior when the box is not cut by the image
   edge) -- says where the object is; the cluster holding most of that group's
   points is the object. Without a torso group: the nearest cluster not smaller
   than ``min_cluster_fraction`` of the largest (smaller ones are crumbs; the
   background is behind the object). Points more than the class's extent in front
   of or behind the torso group are dropped before clustering.
4. **Motion**: the cluster is moved by the tracked object's ``v * (t_lidar - t_camera)``.
5. **Matching** (:func:`match_clusters`): the LiDAR points near any detection's
   cluster (its bounding box widened by the radius) are voxel-downsampled once per
   frame to ``lidar_voxel_size`` (sparse; represented by their voxels' centroids, so
   the result does not depend on the points' order); a LiDAR voxel is matched when
   its nearest cluster point (cKDTree radius search) is within ``match_radius``,
   and **every input point of a matched voxel** is reported. The indices are
   therefore always into the full input scan, and a voxel size below the point
   spacing gives exactly the undownsampled result.

Per frame, not per box: steps 1-2 run for all boxes of a camera at once
(:meth:`RgbdClusterRemoval.camera_points_all`: one back-projection of every box's strided depth
pixels, the torso groups of all boxes from one sort keyed by box (:mod:`.box_groups`), one
downsampling keyed by (box, voxel), one transform, the floors of all neighbourhoods in one pass);
the clustering of step 3 runs for all boxes in one labelling pass
(:func:`batched_voxel_grid_clusters`; each box's labels are exactly those of clustering it
alone), then each box's object is chosen (:meth:`RgbdClusterRemoval.object_clusters`); the
matching of step 5 (:mod:`.cluster_matching`) looks at one union of candidate points and one
KD-tree of all clusters. Every batched step computes what the per-box one did, with the same
float operations (tests/test_removal_batching.py, tests/test_removal_batched.py).

A camera without a depth image (a colour-only camera) cannot give RGB-D points:
its detections fall back to the ``frustum`` method with its LiDAR-derived depth
range (logged once per camera). So do boxes with (almost) no valid depth, e.g. a
person beyond the depth camera's range (``max_depth``; the L515 sees ~9 m).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dynfilter.open3d_loader import o3d

from ..geometry import invert, transform_points
from ..pointcloud import _BITS, cell_keys, column_max, column_min, voxel_cells  # (_BITS: a key's field)
from ..providers import option
from .box_groups import box_object_groups
from .camera_inputs import sample_box_depths
from .cluster_matching import bounding_boxes, match_clusters
from .detection_removal import DetectionItem, DetectionRemoval, DetectionRemovalParams
from .frustum import FrustumParams, frustum_seeds, separate_crowds
from .region_growing import slab_components, stacked_components
from .small_stats import column_medians, segment_row_medians

__all__ = ["RgbdClusterParams", "RgbdClusterRemovalParams", "RgbdClusterRemoval", "match_clusters"]

log = logging.getLogger(__name__)

#: Fewer valid depth pixels than this fraction of the box: no RGB-D evidence, use the LiDAR alone.
MIN_VALID_DEPTH_FRACTION = 0.05


@dataclass(frozen=True)
class RgbdClusterParams:
    """The paper's method's own options (see the module docstring)."""

    camera_voxel_size: float = option(0.05, "voxel size of the (dense) camera point cloud, m", min=0.0)
    lidar_voxel_size: float = option(0.1, "voxel size of the (sparse) LiDAR cloud matched against, m", min=0.0)
    match_radius: float = option(0.15, "LiDAR points within this of the camera cluster are matched, m", min=0.0)
    depth_samples: int = option(
        500,
        "about this many depth pixels of a box are back-projected (a pixel "
        "stride, so small far boxes are read densely)",
        min=16,
    )
    depth_stride: int = option(6, "the pixel stride is at most this", min=1)
    max_depth: float = option(
        10.0, "depth pixels farther than this are ignored (beyond the sensor's range), m", min=0.1
    )
    clustering: Literal["voxel-grid", "dbscan"] = option(
        "voxel-grid",
        "clustering of the camera points: connected components of a "
        "voxel grid (scipy.ndimage.label, fast) or Open3D's DBSCAN",
    )
    cluster_eps: float = option(
        0.12, "clustering distance (DBSCAN eps; the voxel grid uses eps / 2 voxels), m", min=0.01
    )
    cluster_min_points: int = option(
        4, "DBSCAN minimum neighbours of a core point; the voxel grid's smallest cluster", min=1
    )
    min_cluster_fraction: float = option(
        0.3,
        "clusters smaller than this fraction of the largest are "
        "background crumbs; the nearest other cluster is the object",
        min=0.0,
        max=1.0,
    )


@dataclass(frozen=True)
class RgbdClusterRemovalParams(DetectionRemovalParams, RgbdClusterParams):
    """Options of the ``rgbd-cluster-nn`` strategy: :class:`RgbdClusterParams`, then the common ones."""


class RgbdClusterRemoval(DetectionRemoval):
    """Cluster the RGB-D points in each box, keep the object's cluster, match it to the LiDAR by NN search."""

    def __init__(self, params: RgbdClusterRemovalParams | None = None):
        params = params or RgbdClusterRemovalParams()
        super().__init__(params)
        self.camera_voxel_size, self.lidar_voxel_size = float(params.camera_voxel_size), float(params.lidar_voxel_size)
        self.match_radius, self.depth_stride = float(params.match_radius), int(params.depth_stride)
        self.max_depth = params.max_depth
        self.cluster_eps, self.cluster_min_points = float(params.cluster_eps), int(params.cluster_min_points)
        self.min_cluster_fraction = float(params.min_cluster_fraction)
        self.depth_samples = int(params.depth_samples)
        self.clustering = params.clustering
        self.fallback = FrustumParams(depth_stride=params.depth_stride)
        self._warned_no_depth: set[str] = set()
        self._inverted_for, self._inverted = None, {}  # per frame (its CameraProjections): inverted extrinsics

    def seeds(self, items: list[DetectionItem]) -> dict[int, np.ndarray]:
        seeds: dict[int, np.ndarray] = {}
        clusters: dict[int, np.ndarray] = {}
        jobs: list[ClusterJob] = []
        with_depth: list[DetectionItem] = []
        lidar_only: list[DetectionItem] = []  # removed by the frustum method: its crowds are separated as there
        for item in items:
            if item.view.depth is None:
                if item.view.name not in self._warned_no_depth:
                    self._warned_no_depth.add(item.view.name)
                    log.warning(
                        "camera %r has no depth image: its detections are removed by the frustum "
                        "method (depth range from the LiDAR points in the box)",
                        item.view.name,
                    )
                seeds[item.index] = frustum_seeds(self, item, self.fallback)
                lidar_only.append(item)
                continue
            with_depth.append(item)
        for item, job in zip(with_depth, self.camera_points_all(with_depth)):
            if job is None:  # no depth in the box (beyond the depth camera's range): LiDAR only
                seeds[item.index] = frustum_seeds(self, item, self.fallback)
                lidar_only.append(item)
            elif job.points is not None:
                jobs.append(job)
        separate_crowds(self, lidar_only, seeds, self.fallback)
        # The clustering of every box of the frame in one labelling pass (voxel grid), then each box's object.
        for job, cluster in zip(jobs, self.object_clusters(jobs, self.cluster_all(jobs))):
            if len(cluster):
                clusters[job.item.index] = cluster
        # Every LiDAR point a cluster can match is inside its bounding box widened by the radius (and a
        # voxel, so that whole voxels are seen).
        pad = self.match_radius + self.lidar_voxel_size
        candidates = None
        if clusters:
            low, high = bounding_boxes(list(clusters.values()))
            candidates = self.points_in_boxes(low - pad, high + pad)
        seeds.update(
            match_clusters(
                self.frame.points,
                clusters,
                radius=self.match_radius,
                voxel_size=self.lidar_voxel_size,
                candidates=candidates,
                bounded=True,
            )
        )
        return seeds

    def cluster_all(self, jobs: list[ClusterJob]) -> list[np.ndarray]:
        """Cluster labels of every job's points: the voxel grids of all in one labelling pass."""
        if self.clustering == "dbscan":
            return [self.cluster(job.points, job.eps) for job in jobs]
        return batched_voxel_grid_clusters([(job.points, job.eps / 2.0) for job in jobs], self.cluster_min_points)

    def cluster(self, points: np.ndarray, eps: float) -> np.ndarray:
        """Cluster labels of the camera points (-1: noise), by the configured method."""
        if self.clustering == "dbscan":
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
            return np.asarray(cloud.cluster_dbscan(eps, self.cluster_min_points, False))
        return voxel_grid_clusters(points, eps / 2.0, self.cluster_min_points)

    def lidar_from_camera(self, view) -> np.ndarray:
        """``inv(T_camera_lidar)`` of the view (motion-compensated when set), once per frame and camera."""
        if self._inverted_for is not self.cameras:
            self._inverted_for, self._inverted = self.cameras, {}
        if view.name not in self._inverted:
            self._inverted[view.name] = invert(self.cameras.extrinsic(view))
        return self._inverted[view.name]

    def stride_for(self, region) -> int:
        """Pixel stride reading about ``depth_samples`` pixels of the box (between 1 and ``depth_stride``)."""
        area = region.width * region.height
        return max(1, min(self.depth_stride, math.floor(math.sqrt(area / self.depth_samples))))

    def camera_cluster(self, item: DetectionItem) -> np.ndarray | None:
        """The object's RGB-D points in the LiDAR frame (motion-compensated), M x 3 float32.

        None when the box holds (almost) no valid depth, e.g. an object beyond the
        depth camera's range: the caller falls back to the LiDAR-only frustum.
        (:meth:`seeds` runs its two halves for all boxes at once.)
        """
        job = self.camera_points(item)
        if job is None or job.points is None:
            return None if job is None else np.empty((0, 3), dtype=np.float32)
        return self.object_clusters([job], self.cluster_all([job]))[0]

    def camera_points(self, item: DetectionItem) -> ClusterJob | None:
        """The first half of :meth:`camera_cluster`: the box's RGB-D points to cluster, and the eps.

        None: no depth in the box; a job without points: nothing left to cluster.
        """
        return self.camera_points_all([item])[0]

    def camera_points_all(self, items: list[DetectionItem]) -> list[ClusterJob | None]:
        """:meth:`camera_points` of every box (with a depth image), the boxes of one camera at once."""
        jobs: list[ClusterJob | None] = [None] * len(items)
        by_view: dict[str, list[int]] = {}
        for position, item in enumerate(items):
            by_view.setdefault(item.view.name, []).append(position)
        for positions in by_view.values():
            batch = [items[k] for k in positions]
            for k, job in zip(positions, self._camera_points_of_view(batch)):
                jobs[k] = job
        return jobs

    def _camera_points_of_view(self, items: list[DetectionItem]) -> list[ClusterJob | None]:
        view, count = items[0].view, len(items)
        strides = [self.stride_for(item.region) for item in items]
        samples = sample_box_depths(view.depth, view.intrinsics, [i.region for i in items], strides, self.max_depth)
        found = np.diff(samples.offsets)
        enough = found >= np.maximum(self.cluster_min_points, MIN_VALID_DEPTH_FRACTION * samples.readable)
        # The torso's depth group is found on every sample (a close person would shrink to a few
        # voxels), the cloud is voxel-downsampled afterwards.
        torsos = box_object_groups(samples, items)
        T_lidar_camera = self.lidar_from_camera(view)
        box, points_camera = samples.box, samples.points
        points = transform_points(T_lidar_camera, points_camera)
        no_torso = (np.nan, np.nan)
        near, far = np.array([no_torso if t is None else (t.near, t.far) for t in torsos], dtype=np.float32).T
        depth = points_camera[:, 2]
        on_torso = (depth >= np.repeat(near, found)) & (depth <= np.repeat(far, found))  # (samples in box order)
        torso_rows = on_torso.nonzero()[0]
        # (the torso samples' x, y and z rows gathered at once: a D x N take of the transposed points)
        rough = segment_row_medians(points.T.take(torso_rows, axis=1), box.take(torso_rows), count)
        keep = segment_voxel_downsample(points_camera, box, self.camera_voxel_size)
        points, points_camera = points.take(keep, axis=0), points_camera.take(keep, axis=0)
        box, on_torso = box[keep], on_torso[keep]

        # The torso's depth group says where the object is: the floor under it must go before clustering
        # (it links the feet to the wall behind), and nothing beyond the class's extent from it can be it.
        low = np.full(count, -np.inf, dtype=np.float32)
        high = np.full(count, np.inf, dtype=np.float32)
        above = np.full(count, -np.inf, dtype=np.float32)
        placed = [b for b, torso in enumerate(torsos) if torso is not None and enough[b]]
        rough_xy, rough_z = rough[:, :2].astype(np.float64), rough[:, 2].tolist()  # (all boxes' at once)
        neighbours, floors = self.neighbourhoods_and_floors(
            rough[placed, :2], [items[b].size for b in placed], [rough_z[b] for b in placed]
        )
        for b, near, floor in zip(placed, neighbours, floors):
            item, torso = items[b], torsos[b]
            self.floor_hints[item.index] = (rough_xy[b], near, floor)
            reach = 2.0 * item.size.horizontal_radius + 2.0 * self.cluster_eps
            low[b], high[b] = torso.near - reach, torso.far + reach
            if floor is not None:
                above[b] = floor + self.floor_clearance
        depth = points_camera[:, 2]
        kept = ((depth >= low[box]) & (depth <= high[box]) & (points[:, 2] >= above[box])).nonzero()[0]
        points, points_camera = points.take(kept, axis=0), points_camera.take(kept, axis=0)
        on_torso = on_torso[kept]
        offsets = np.concatenate(([0], np.cumsum(np.bincount(box[kept], minlength=count)))).tolist()
        jobs: list[ClusterJob | None] = []
        for b, (item, torso, s) in enumerate(zip(items, torsos, strides)):
            if not enough[b]:
                jobs.append(None)
                continue
            at = slice(offsets[b], offsets[b + 1])
            if offsets[b + 1] - offsets[b] < self.cluster_min_points:
                jobs.append(ClusterJob(item))
                continue
            # distance of neighbouring samples on the object
            spacing = 0.0 if torso is None else s * torso.median / view.intrinsics.fx
            # Far objects are sampled sparsely: the neighbourhood must span a few samples.
            eps = max(self.cluster_eps, 2.5 * spacing, 1.5 * self.camera_voxel_size)
            jobs.append(ClusterJob(item, points[at], points_camera[at], on_torso[at], eps))
        return jobs

    def object_clusters(self, jobs: list[ClusterJob], labels: list[np.ndarray]) -> list[np.ndarray]:
        """The second half of :meth:`camera_cluster` for several boxes: each job's object cluster among its
        points, labelled ``labels[j]``. The torso's hits of every job's clusters are counted together."""
        if not jobs:
            return []
        sizes = [len(job_labels) for job_labels in labels]
        starts = np.cumsum(sizes) - sizes
        every = np.concatenate(labels) if len(labels) > 1 else labels[0]
        # Each job's bins: its noise (-1), then its clusters; the cluster holding most of the torso's depth
        # group is the object (the first of equal counts: np.argmax's), none when no cluster holds any.
        widths = np.maximum.reduceat(every, starts) + 2
        bins = np.cumsum(widths) - widths
        binned = every + np.repeat(bins + 1, sizes)
        on_torso = np.concatenate([job.on_torso for job in jobs]) if len(jobs) > 1 else jobs[0].on_torso
        hits = np.bincount(binned[on_torso], minlength=int(bins[-1] + widths[-1]))
        hits[bins] = 0
        most = np.maximum.reduceat(hits, bins)
        ties = (hits == np.repeat(most, widths)).nonzero()[0]
        best = ties.take(np.searchsorted(ties, bins)) - bins - 1
        clusters = []
        for job, job_labels, label, held in zip(jobs, labels, best.tolist(), (most > 0).tolist()):
            label = label if held else self._nearest_cluster(job, job_labels)
            if label is None:
                clusters.append(job.points[:0])
                continue
            cluster = job.points.take((job_labels == label).nonzero()[0], axis=0)
            if self.compensate_motion:
                view, class_name = job.item.view, job.item.detection.class_name
                displacement = self.object_displacement(view, class_name, column_medians(cluster))
                cluster = (cluster + displacement.astype(np.float32)) if np.any(displacement) else cluster
            clusters.append(cluster)
        return clusters

    def _nearest_cluster(self, job: ClusterJob, labels: np.ndarray) -> int | None:
        """The label of the nearest cluster that is not a crumb (background is behind the object), for a
        box whose torso no cluster holds; None when every point is noise."""
        if labels.max(initial=-1) < 0:
            return None
        clustered = labels >= 0
        sizes = np.bincount(labels[clustered])
        depth_sum = np.bincount(labels[clustered], weights=job.points_camera[clustered, 2], minlength=len(sizes))
        mean_depth = np.where(sizes > 0, depth_sum / np.maximum(sizes, 1), np.inf)
        mean_depth[sizes < self.min_cluster_fraction * sizes.max()] = np.inf
        return int(np.argmin(mean_depth))


@dataclass
class ClusterJob:
    """One box's RGB-D points (LiDAR frame, and camera frame), which are on the torso, and the eps."""

    item: DetectionItem
    points: np.ndarray | None = None  # None: nothing left to cluster
    points_camera: np.ndarray | None = None
    on_torso: np.ndarray | None = None
    eps: float = 0.0


#: From this many points the camera voxels are grouped by one sort of packed keys, below by a lexsort (its
#: fixed cost is lower; measured: equal at ~3,200 points).
PACKED_MIN_POINTS = 3_500


def segment_voxel_downsample(points: np.ndarray, segments: np.ndarray, voxel_size: float) -> np.ndarray:
    """:func:`voxel_downsample_indices` of each segment's points (``segments`` ascending), all at once:
    the sorted indices of the first point of every (segment, voxel)."""
    if len(points) == 0 or voxel_size <= 0:
        return np.arange(len(points), dtype=np.int64)
    cells = voxel_cells(points, voxel_size)
    packed = _packed_groups(cells, segments) if len(points) >= PACKED_MIN_POINTS else None
    if packed is None:
        keys = cell_keys(cells)
        order = np.lexsort((keys, segments))  # stable: each run of equal (segment, key) starts at its first point
        keys, segments = keys[order], segments[order]
        starts = np.concatenate(([True], (keys[1:] != keys[:-1]) | (segments[1:] != segments[:-1])))
        firsts = order[starts]
    else:
        packed.sort()  # each run of one (segment, voxel) starts at its first point: positions are the low bits
        shift = len(points).bit_length()
        groups = packed >> shift
        starts = np.concatenate(([True], groups[1:] != groups[:-1]))
        firsts = packed[starts] & ((1 << shift) - 1)
    # (sorted by flags over the points: a fraction of the cost of a sort)
    first = np.zeros(len(points), dtype=bool)
    first[firsts] = True
    return first.nonzero()[0]


def _packed_groups(cells: np.ndarray, segments: np.ndarray) -> np.ndarray | None:
    """Per point, its (segment, voxel) group's code above its position, in one int64: codes are equal
    exactly where (segment, cell) pairs are, so one int64 sort (SIMD; a lexsort of the two costs 3-4x)
    groups them, each group's points in input order. None when the codes would not fit, or when the cells
    span more than a key's field on some axis (cells that far apart may share a key: grouped by keys, as
    :func:`voxel_keys` names them)."""
    # The segment and the three cell coordinates, each less its smallest: a dense code.
    low, high = column_min(cells), column_max(cells)
    ranges = [int(segments[-1]) - int(segments[0]) + 1] + (high - low + 1).tolist()
    if max(ranges[1:]) > 1 << _BITS or math.prod(ranges).bit_length() + len(cells).bit_length() > 62:
        return None
    code = segments - segments[0]
    for axis, size in enumerate(ranges[1:]):  # (column by column: an N x 3 array less a row costs several times more)
        code = code * size + (cells[:, axis] - int(low[axis]))
    return (code << len(cells).bit_length()) | np.arange(len(cells))


def batched_voxel_grid_clusters(
    problems: list[tuple[np.ndarray, float]], min_points: int, max_cells: int = 4_000_000
) -> list[np.ndarray]:
    """:func:`voxel_grid_clusters` of several point sets (each with its voxel size), one labelling pass.

    Each set's grid is a slab of one grid (see :func:`.region_growing.stacked_components`); a set's
    labels are exactly those of clustering it alone. The sets are handled as one concatenated array.
    """
    if not problems:
        return []
    sizes = np.array([len(points) for points, _ in problems])
    if not sizes.all():
        return [voxel_grid_clusters(points, voxel, min_points, max_cells) for points, voxel in problems]
    points = np.concatenate([points for points, _ in problems])
    starts = np.cumsum(sizes) - sizes
    low = np.minimum.reduceat(points, starts, axis=0)
    extent = np.maximum.reduceat(points, starts, axis=0) - low
    voxel = np.array([v for _, v in problems], dtype=np.float64)
    # The grid is coarsened while it would exceed max_cells (in the points' float32, as set by set).
    fits = np.prod(np.floor(extent / voxel.astype(points.dtype)[:, None]) + 1, axis=1) <= max_cells
    for k in (~fits).nonzero()[0].tolist():
        size = float(voxel[k])
        while np.prod(np.floor(extent[k] / size) + 1) > max_cells:
            size *= 1.5
        voxel[k] = size
    owner = np.repeat(np.arange(len(problems)), sizes)
    scale = np.repeat(voxel.astype(points.dtype), sizes)[:, None]
    cells = np.floor((points - np.repeat(low, sizes, axis=0)) / scale).astype(np.int64)
    stacked = stacked_components(cells, sizes)
    if stacked is None:
        ends = np.cumsum(sizes).tolist()
        raw = slab_components([cells[a:b] for a, b in zip(starts.tolist(), ends)])
        return [_kept_labels(labels, min_points) for labels in raw]
    labels, first = stacked
    # Renumber each set's components kept 0..k-1 in their order (so that bincounts stay short), noise -1.
    kept = np.bincount(labels) >= min_points
    kept_before = np.cumsum(kept)
    base = kept_before[first] - kept[first]  # the kept components of the sets before
    renumbered = np.where(kept[labels], kept_before[labels] - 1 - base[owner], -1)
    ends = np.cumsum(sizes).tolist()
    return [renumbered[a:b] for a, b in zip(starts.tolist(), ends)]


def _kept_labels(labels: np.ndarray, min_points: int) -> np.ndarray:
    counts = np.bincount(labels.astype(np.int64))
    kept = counts >= min_points
    return np.where(kept, np.cumsum(kept) - 1, -1)[labels]


def voxel_grid_clusters(
    points: np.ndarray, voxel_size: float, min_points: int, max_cells: int = 4_000_000
) -> np.ndarray:
    """Connected components of the occupied voxels (26-neighbourhood, ``scipy.ndimage.label``).

    Points in touching voxels are linked, i.e. single-linkage clustering at about
    one to two voxel sizes -- DBSCAN with ``eps = 2 * voxel_size`` and one core
    point, at a tenth of the cost. Components with fewer than ``min_points``
    points are noise (-1). The grid is coarsened if it would exceed ``max_cells``.
    """
    if len(points) == 0:
        return np.empty(0, dtype=np.int64)
    return batched_voxel_grid_clusters([(points, voxel_size)], min_points, max_cells)[0]
