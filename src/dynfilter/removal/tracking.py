"""People outside the camera's view: LiDAR tracks seeded by the camera's removals.

The camera-based strategy only removes a person while a camera sees them; on a
robot with one forward camera most of the LiDAR points on people come from people
beside or behind it. :class:`DetectionSeededTracker` runs after the camera
strategy and extends its removal in time and space. Per scan:

1. **Clusters.** The scan is cut into clusters (:mod:`.lidar_clusters`: ground
   removal, Euclidean clustering in the ground plane). Person-sized ones (point
   count, footprint, height, not a flat wall piece) are the candidates -- except
   those a camera sees (within ``camera_veto_range``) and the camera strategy did
   not touch: while it sees something, the camera is the authority on what is a
   person.
2. **Association.** Tracks are constant-velocity Kalman filters on the ground plane
   of the odometry frame (x, y, vx, vy); candidates are assigned to them by the
   Hungarian method (:func:`scipy.optimize.linear_sum_assignment`), gated by
   distance (3 sigma of the prediction), footprint and point density (points x
   range^2). Standing people are tracks with zero velocity.
3. **Local measurement.** A track left without a candidate -- its person merged with
   a cabinet, a pillar or another person into one larger cluster -- takes the
   clustered points within ``local_radius`` of its prediction, minus the flat
   structure fitted just outside that radius (walls, cabinet fronts: a small RANSAC
   of vertical planes) and minus cells the cameras saw as static
   (:class:`StaticEvidence`), if what is left still looks like their person.
4. **Seeds.** The cluster holding most of a detection's removed points starts a track
   when the camera strategy removed most of it (``seed_min_overlap``), or -- in a
   larger cluster -- the detection's own points do; seeds must repeat in two
   consecutive scans (a one-off removal of a wall behind a person starts nothing).
5. **Removal.** Every point of a held track is removed, in view or not, until the
   track is lost: ``max_missed`` scans without a measurement, or its position leaves
   the clustered range. Points in camera-known static cells never are.

Ego-motion comes from ``frame.odometry`` (``T_odom_lidar``, wheel odometry) when the
frame has it. Without it, :class:`EgoMotion` aligns the scan's ground-plane cells
to the previous scan's with a small 2-D point-to-point ICP (cKDTree) and chains the
increments into a pseudo-odometry -- a few milliseconds per scan, and only then.
The stages never read the SLAM backend's state: data flows one way.

:class:`ClusterTracker` (association, Kalman filter, track bookkeeping) is shared
with :mod:`.moving_objects`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from ..geometry import invert, transform_points
from ..projection import in_view_mask
from ..providers import Option
from ..types import Detection, Frame, RemovalResult
from .lidar_clusters import CLUSTER_OPTIONS, ClusterParams, ScanClusters, cluster_scan

__all__ = [
    "TRACKING_OPTIONS",
    "PERSON_SIZE_OPTIONS",
    "DetectionSeededTracker",
    "ClusterTracker",
    "Track",
    "EgoMotion",
    "StaticEvidence",
    "person_sized",
    "merge_removed",
]

#: The smallest association gate, m (see ClusterTracker.associate).
MIN_GATE = 0.35

#: Width of the ring around a local measurement's cylinder whose points model the
#: structure a person stands against, m; points within PLANE_TOLERANCE of it are not theirs.
STRUCTURE_RING = 0.5
PLANE_TOLERANCE = 0.07

#: A local measurement (a person inside a larger cluster) may show at most this many
#: times more (or fewer) points than the track's person did on their own (log ratio).
LOCAL_LOG_DENSITY_RATIO = float(np.log(2.5))

#: Options that say which clusters can be a person (shared with the moving-object filter).
PERSON_SIZE_OPTIONS: tuple[Option, ...] = (
    Option("min_cluster_points", int, 8, "clusters with fewer points are never tracked", min=1),
    Option("max_cluster_points", int, 4000, "clusters with more points are never tracked", min=1),
    Option(
        "max_footprint", float, 1.0, "clusters wider than this (larger horizontal side) are not people, m", min=0.05
    ),
    Option("min_top", float, 0.5, "clusters whose top is lower than this above the floor are not people, m", min=0.0),
    Option(
        "min_thickness",
        float,
        0.025,
        "clusters thinner than this across (std. dev. along their narrow horizontal axis) are wall "
        "pieces, not people, m",
        min=0.0,
    ),
)

#: Options of the Kalman filter and the association (shared with the moving-object filter).
KALMAN_OPTIONS: tuple[Option, ...] = (
    Option(
        "gate_distance",
        float,
        1.0,
        "a cluster farther than this from a track's predicted position is never its person (the gate is "
        "3 std. dev. of the prediction, at least 0.35 m, at most this), m",
        min=0.01,
    ),
    Option(
        "size_gate",
        float,
        0.6,
        "a cluster whose footprint differs from the track's by more than this is not its person, m",
        min=0.0,
    ),
    Option("max_missed", int, 10, "a track is dropped after this many scans without a cluster", min=0),
    Option("process_noise", float, 1.5, "acceleration noise of the constant-velocity model (std), m/s^2", min=0.0),
    Option("measurement_noise", float, 0.12, "noise of a cluster's centroid (std), m", min=0.001),
    Option(
        "max_speed", float, 3.0, "speeds above this are clamped (people do not run through corridors), m/s", min=0.0
    ),
)

#: Options of :class:`DetectionSeededTracker` (config table ``[removal.tracking]``).
TRACKING_OPTIONS: tuple[Option, ...] = (
    Option("enabled", bool, False, "follow people the camera removed with LiDAR tracks (also out of view)"),
    Option(
        "seed_min_overlap",
        float,
        0.5,
        "a person-sized cluster with at least this fraction of its points removed by the camera "
        "strategy starts a track",
        min=0.0,
        max=1.0,
    ),
    Option(
        "local_radius",
        float,
        0.25,
        "a track whose person merged into a larger cluster takes that cluster's points within this "
        "distance of its prediction, m",
        min=0.05,
    ),
    Option(
        "camera_veto_range",
        float,
        15.0,
        "a cluster a camera sees within this range and the camera strategy did not remove is never "
        "taken by a track, m (0: off)",
        min=0.0,
    ),
    Option(
        "static_evidence_range",
        float,
        8.0,
        "cells the cameras saw within this range and the camera strategy kept are known static and "
        "never removed by a track, m",
        min=0.0,
    ),
    *KALMAN_OPTIONS,
    *PERSON_SIZE_OPTIONS,
    *CLUSTER_OPTIONS,
)


def merge_removed(removed: np.ndarray, *more: np.ndarray) -> np.ndarray:
    """Sorted unique int64 union of index arrays."""
    arrays = [np.asarray(removed, dtype=np.int64)] + [np.asarray(m, dtype=np.int64) for m in more if len(m)]
    return np.unique(np.concatenate(arrays)) if len(arrays) > 1 else arrays[0].copy()


def person_sized(
    clusters: ScanClusters,
    points: np.ndarray,
    *,
    min_cluster_points: int,
    max_cluster_points: int,
    max_footprint: float,
    min_top: float,
    min_thickness: float,
) -> np.ndarray:
    """Indices of the clusters that can be a person (point count, footprint, height, thickness).

    Kept on the clusters object per set of limits: the tracker and the moving-object
    filter ask the same question of the same scan.
    """
    key = ("person_sized", min_cluster_points, max_cluster_points, max_footprint, min_top, min_thickness)
    if key in clusters.memo:
        return clusters.memo[key]
    if len(clusters) == 0:
        return np.empty(0, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        ok = (
            (clusters.counts >= min_cluster_points)
            & (clusters.counts <= max_cluster_points)
            & (clusters.footprint <= max_footprint)
            & (clusters.top >= min_top)
        )
    chosen = np.flatnonzero(ok)
    if min_thickness > 0 and len(chosen):
        chosen = chosen[cluster_thickness(clusters, points, chosen) >= min_thickness]
    clusters.memo[key] = chosen
    return chosen


def cluster_thickness(clusters: ScanClusters, points: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Per chosen cluster: the spread of its points across their narrow horizontal axis (m)."""
    local = np.full(len(clusters), -1, dtype=np.int64)
    local[chosen] = np.arange(len(chosen))
    point_local = local[np.maximum(clusters.labels, 0)]
    point_local[clusters.labels < 0] = -1
    members = np.flatnonzero(point_local >= 0)
    group = point_local[members]
    x = points[members, 0].astype(np.float64)
    y = points[members, 1].astype(np.float64)
    count = np.maximum(np.bincount(group, minlength=len(chosen)), 1)
    mean_x, mean_y = np.bincount(group, x, len(chosen)) / count, np.bincount(group, y, len(chosen)) / count
    dx, dy = x - mean_x[group], y - mean_y[group]
    xx = np.bincount(group, dx * dx, len(chosen)) / count
    yy = np.bincount(group, dy * dy, len(chosen)) / count
    xy = np.bincount(group, dx * dy, len(chosen)) / count
    smallest = 0.5 * (xx + yy) - np.sqrt((0.5 * (xx - yy)) ** 2 + xy**2)
    return np.sqrt(np.maximum(smallest, 0.0))


def _off_planes(inside: np.ndarray, ring: np.ndarray, points: np.ndarray, planes: int = 3) -> np.ndarray:
    """The ``inside`` indices not on the vertical planes (lines in x/y) that the ``ring`` points lie on.

    Each plane is found by a small deterministic RANSAC on the ring points (lines
    through 32 pairs of them, the one with most points within PLANE_TOLERANCE wins,
    refitted by total least squares) and must hold at least 10 points -- a wall, a
    cabinet front, a pillar face. Its points inside are dropped; the next plane is
    searched among the ring points left.
    """
    rng = np.random.default_rng(0)
    for _ in range(planes):
        if len(ring) < 10 or len(inside) == 0:
            break
        xy = points[ring, :2].astype(np.float64)
        pairs = rng.integers(0, len(xy), size=(32, 2))
        direction = xy[pairs[:, 1]] - xy[pairs[:, 0]]
        length = np.linalg.norm(direction, axis=1)
        valid = length > 0.05
        if not valid.any():
            break
        normal = np.stack([-direction[valid, 1], direction[valid, 0]], axis=1) / length[valid, None]
        origin = xy[pairs[valid, 0]]
        residual = np.abs(np.einsum("lnk,lk->ln", xy[None, :, :] - origin[:, None, :], normal))
        best = int(np.argmax((residual < PLANE_TOLERANCE).sum(axis=1)))
        on_plane = residual[best] < PLANE_TOLERANCE
        if on_plane.sum() < 10:
            break
        plane_xy = xy[on_plane]
        mean = plane_xy.mean(axis=0)
        _, _, vt = np.linalg.svd(plane_xy - mean, full_matrices=False)
        normal = vt[-1]
        inside = inside[np.abs((points[inside, :2] - mean) @ normal) >= PLANE_TOLERANCE]
        ring = ring[np.abs((xy - mean) @ normal) >= PLANE_TOLERANCE]
    return inside


def _clusters_near(clusters: ScanClusters, centre_xy: np.ndarray, radius: float) -> np.ndarray:
    """The clusters whose ground-plane box comes within ``radius`` of a point (box test)."""
    x, y = centre_xy[0], centre_xy[1]
    return np.flatnonzero(
        (clusters.minimum[:, 0] - radius <= x)
        & (x <= clusters.maximum[:, 0] + radius)
        & (clusters.minimum[:, 1] - radius <= y)
        & (y <= clusters.maximum[:, 1] + radius)
    )


def log_density(count, xy_lidar: np.ndarray) -> np.ndarray:
    """log(points x range^2): about constant for one object as the robot moves (a LiDAR's
    returns on an object fall off with the square of its range); ranges below 1.5 m
    count as 1.5 m, where the rings no longer cover a whole person."""
    ranges = np.maximum(np.hypot(xy_lidar[..., 0], xy_lidar[..., 1]), 1.5)
    return np.log(np.maximum(np.asarray(count, dtype=np.float64), 1.0) * ranges**2)


def thickness(xy: np.ndarray) -> float:
    """Spread of points across their narrow horizontal axis (std. dev., m): ~0 for a wall piece."""
    if len(xy) < 3:
        return 0.0
    centred = xy.astype(np.float64) - xy.mean(axis=0)
    covariance = centred.T @ centred / len(xy)
    return float(np.sqrt(max(np.linalg.eigvalsh(covariance)[0], 0.0)))


# ------------------------------------------------------------------ ego-motion


class EgoMotion:
    """The LiDAR's pose in an odometry frame, ``T_odom_lidar``, for every scan.

    ``frame.odometry`` when the frame has it. Otherwise a scan-to-scan alignment:
    the scan's occupied ground-plane cells (walls, furniture; from the clustering)
    are aligned to the previous scan's by 2-D point-to-point ICP (cKDTree nearest
    neighbours, closed-form rigid fit, the previous increment as initial guess),
    and the increments are chained.
    """

    def __init__(self, *, icp_cell: float = 0.25, icp_iterations: int = 12, max_correspondence: float = 0.6):
        self.icp_cell = icp_cell
        self.icp_iterations = icp_iterations
        self.max_correspondence = max_correspondence
        self._pose = np.eye(4)
        self._previous_cells: np.ndarray | None = None
        self._previous_tree: cKDTree | None = None
        self._increment = np.eye(3)  # last 2-D increment, the next initial guess

    def pose(self, frame: Frame, clusters: ScanClusters) -> np.ndarray:
        """``T_odom_lidar`` of this frame (4 x 4 float64)."""
        if frame.odometry is not None:
            return np.asarray(frame.odometry, dtype=np.float64)
        cells = self._cells(frame.points, clusters)
        if self._previous_tree is not None and len(cells) >= 10:
            self._increment = self._icp(cells, self._increment)
            increment = np.eye(4)
            increment[:2, :2] = self._increment[:2, :2]
            increment[:2, 3] = self._increment[:2, 2]
            self._pose = self._pose @ increment
        self._previous_cells = cells
        self._previous_tree = cKDTree(cells) if len(cells) else None
        return self._pose.copy()

    def _cells(self, points: np.ndarray, clusters: ScanClusters) -> np.ndarray:
        """One x/y point per occupied ``icp_cell`` cell of the clustering's ground-plane grid."""
        if clusters.cell_xy is None or len(clusters.cell_xy) == 0:
            return np.empty((0, 2))
        cells = np.floor(clusters.cell_xy / self.icp_cell).astype(np.int64)
        keys = (cells[:, 0] << 32) + cells[:, 1]
        _, first = np.unique(keys, return_index=True)
        return (cells[first] + 0.5) * self.icp_cell

    def _icp(self, cells: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """3 x 3 planar ``T_previous_current`` aligning ``cells`` onto the previous scan's."""
        transform = guess.copy()
        for _ in range(self.icp_iterations):
            moved = cells @ transform[:2, :2].T + transform[:2, 2]
            distance, nearest = self._previous_tree.query(moved, distance_upper_bound=self.max_correspondence)
            ok = np.isfinite(distance)
            if ok.sum() < 6:
                return np.eye(3)
            source, target = moved[ok], self._previous_cells[nearest[ok]]
            step = _rigid_2d(source, target)
            transform = step @ transform
            if np.hypot(*step[:2, 2]) < 1e-4 and abs(np.arctan2(step[1, 0], step[0, 0])) < 1e-5:
                break
        return transform


def _rigid_2d(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Closed-form (Kabsch) 2-D rigid transform mapping ``source`` onto ``target``."""
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    covariance = (source - mean_s).T @ (target - mean_t)
    u, _, vt = np.linalg.svd(covariance)
    rotation = vt.T @ u.T
    if np.linalg.det(rotation) < 0:
        vt[-1] *= -1
        rotation = vt.T @ u.T
    transform = np.eye(3)
    transform[:2, :2] = rotation
    transform[:2, 2] = mean_t - rotation @ mean_s
    return transform


# ------------------------------------------------------------------ tracks


@dataclass
class Track:
    """One followed object: a constant-velocity Kalman filter on the odometry frame's ground plane.

    ``state`` is (x, y, vx, vy) in the odometry frame, ``covariance`` 4 x 4.
    ``height`` is the centroid's z in the odometry frame and ``extent`` the
    cluster's box size (LiDAR axes), both smoothed. ``cluster`` is the index of
    the cluster associated in the current scan (-1 when missed).
    """

    id: int
    state: np.ndarray
    covariance: np.ndarray
    height: float
    extent: np.ndarray
    class_name: str = "person"
    seeded_by_camera: bool = False
    age: int = 1
    missed: int = 0
    hits: int = 1
    cluster: int = -1
    first_position: np.ndarray = field(default_factory=lambda: np.zeros(2))
    max_displacement: float = 0.0
    flags: dict = field(default_factory=dict)
    points: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    log_density: float = float("nan")

    @property
    def position(self) -> np.ndarray:
        return self.state[:2]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[2:]

    @property
    def footprint(self) -> float:
        return float(max(self.extent[0], self.extent[1]))


class ClusterTracker:
    """Multi-object tracking of clusters: predict, gate, assign (Hungarian), update, drop.

    Positions are in the odometry frame; callers give the clusters' centroids
    there (``centroids_odom``, K x 3) and their footprints.
    """

    def __init__(
        self,
        *,
        gate_distance: float,
        size_gate: float,
        max_missed: int,
        process_noise: float,
        measurement_noise: float,
        max_speed: float,
        max_range: float,
        max_density_ratio: float = 4.0,
    ):
        self.gate_distance = gate_distance
        self.size_gate = size_gate
        self.max_missed = max_missed
        self.process_noise = process_noise
        self.measurement_noise = measurement_noise
        self.max_speed = max_speed
        self.max_range = max_range
        self.max_log_density_ratio = float(np.log(max_density_ratio))
        self.tracks: list[Track] = []
        self._next_id = 1

    # -- Kalman filter -------------------------------------------------------
    def predict(self, dt: float) -> None:
        """Move every track ``dt`` seconds ahead (constant velocity, white acceleration noise)."""
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q = self.process_noise**2
        # Discrete white-noise acceleration model, per axis.
        q_block = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        noise = np.zeros((4, 4))
        noise[np.ix_([0, 2], [0, 2])] = q_block
        noise[np.ix_([1, 3], [1, 3])] = q_block
        for track in self.tracks:
            track.state = f @ track.state
            track.covariance = f @ track.covariance @ f.T + noise
            track.age += 1
            track.cluster = -1
            track.points = np.empty(0, dtype=np.int64)

    def _update(self, track: Track, measurement: np.ndarray, noise_scale: float = 1.0) -> None:
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1.0
        innovation = measurement - h @ track.state
        s = h @ track.covariance @ h.T + np.eye(2) * (noise_scale * self.measurement_noise) ** 2
        gain = track.covariance @ h.T @ np.linalg.inv(s)
        track.state = track.state + gain @ innovation
        track.covariance = (np.eye(4) - gain @ h) @ track.covariance
        speed = np.hypot(*track.state[2:])
        if speed > self.max_speed > 0:
            track.state[2:] *= self.max_speed / speed

    # -- one scan ------------------------------------------------------------
    def associate(
        self, centroids_odom: np.ndarray, footprints: np.ndarray, log_densities: np.ndarray | None = None
    ) -> dict[int, int]:
        """Hungarian assignment of clusters to tracks, gated by distance, size and point density.

        Returns {track index: cluster index}. ``log_densities`` (see :func:`log_density`)
        keeps a track from jumping onto a cluster with far more or fewer points than
        its object shows at that range (a cabinet face beside the robot).
        """
        if not self.tracks or len(centroids_odom) == 0:
            return {}
        predicted = np.array([track.position for track in self.tracks])
        distance = np.linalg.norm(predicted[:, None, :] - centroids_odom[None, :, :2], axis=2)
        # Three standard deviations of the innovation (the prediction's uncertainty plus the
        # centroid's noise), between MIN_GATE and gate_distance: a standing person cannot
        # jump to a pillar a metre away, a walker missed for a few scans can be far off.
        variance = np.array([max(track.covariance[0, 0], track.covariance[1, 1]) for track in self.tracks])
        gate = np.clip(3.0 * np.sqrt(variance + self.measurement_noise**2), MIN_GATE, self.gate_distance)
        track_footprints = np.array([track.footprint for track in self.tracks])
        size_difference = np.abs(track_footprints[:, None] - footprints[None, :])
        allowed = (distance <= gate[:, None]) & (size_difference <= self.size_gate)
        if log_densities is not None:
            track_density = np.array([track.log_density for track in self.tracks])
            difference = np.abs(track_density[:, None] - log_densities[None, :])
            allowed &= ~(difference > self.max_log_density_ratio)  # nan (unknown) passes
        if not allowed.any():
            return {}
        cost = np.where(allowed, distance, 1e6)
        rows, cols = linear_sum_assignment(cost)
        return {int(r): int(c) for r, c in zip(rows, cols) if allowed[r, c]}

    def apply(
        self,
        matches: dict[int, int],
        centroids_odom: np.ndarray,
        extents: np.ndarray,
        log_densities: np.ndarray | None = None,
    ) -> None:
        """Kalman-update the matched tracks, count misses for the others."""
        for index, track in enumerate(self.tracks):
            cluster = matches.get(index)
            if cluster is None:
                track.missed += 1
                continue
            density = None if log_densities is None else float(log_densities[cluster])
            self.correct(track, centroids_odom[cluster], extents[cluster], density)
            track.cluster = cluster

    def correct(
        self,
        track: Track,
        centroid_odom: np.ndarray,
        extent: np.ndarray,
        log_density_value: float | None = None,
        noise_scale: float = 1.0,
    ) -> None:
        """Kalman-update one track with a measured centroid (odometry frame), box size and density."""
        if log_density_value is not None:
            track.log_density = (
                log_density_value if np.isnan(track.log_density) else 0.8 * track.log_density + 0.2 * log_density_value
            )
        self._update(track, np.asarray(centroid_odom[:2], dtype=np.float64), noise_scale)
        track.height = 0.7 * track.height + 0.3 * float(centroid_odom[2])
        track.extent = 0.7 * track.extent + 0.3 * np.asarray(extent, dtype=np.float64)
        track.missed = 0
        track.hits += 1
        track.max_displacement = max(
            track.max_displacement, float(np.linalg.norm(track.position - track.first_position))
        )

    def start(self, centroid_odom: np.ndarray, extent: np.ndarray, cluster: int, **attributes) -> Track:
        """A new track at a cluster, at rest, with an uncertain velocity."""
        covariance = np.diag([self.measurement_noise**2] * 2 + [1.0, 1.0])
        track = Track(
            self._next_id,
            np.r_[centroid_odom[:2], 0.0, 0.0],
            covariance,
            float(centroid_odom[2]),
            np.asarray(extent, dtype=np.float64).copy(),
            cluster=cluster,
            first_position=np.asarray(centroid_odom[:2], dtype=np.float64).copy(),
            **attributes,
        )
        self._next_id += 1
        self.tracks.append(track)
        return track

    def drop_lost(self, sensor_xy_odom: np.ndarray) -> None:
        """Drop tracks missed too often, out of the clustered range, or duplicating an older track."""
        kept: list[Track] = []
        for track in self.tracks:
            if track.missed > self.max_missed:
                continue
            if np.linalg.norm(track.position - sensor_xy_odom) > self.max_range:
                continue
            kept.append(track)
        # Two tracks on one person (a cluster that split for a scan): keep the older one.
        kept.sort(key=lambda t: t.id)
        unique: list[Track] = []
        for track in kept:
            if track.cluster < 0 and any(
                np.linalg.norm(track.position - other.position) < 0.5 * self.gate_distance for other in unique
            ):
                continue
            unique.append(track)
        self.tracks = unique


def track_record(track: Track, T_lidar_odom: np.ndarray) -> dict:
    """What observers log of a track: centroid, extent and velocity in the current LiDAR frame."""
    centroid = transform_points(T_lidar_odom, np.array([[*track.position, track.height]]))[0]
    velocity = T_lidar_odom[:3, :3] @ np.array([*track.velocity, 0.0])
    return {
        "id": track.id,
        "class_name": track.class_name,
        "centroid": centroid.astype(np.float64),
        "extent": np.asarray(track.extent, dtype=np.float64).copy(),
        "velocity": velocity.astype(np.float64),
        "points": track.points,
        "age": track.age,
        "missed": track.missed,
        "seeded_by_camera": track.seeded_by_camera,
    }


# ------------------------------------------------------------------ camera evidence


class StaticEvidence:
    """Ground-plane cells (odometry frame) the cameras saw as static, and as people.

    Every scan, each occupied ground-plane cell of the clustering that projects into
    a camera image and lies within ``max_range`` gets a vote: *person* when most of
    its points were removed by the camera strategy, *static* when almost none were.
    A cell is known static once it has ``min_votes`` static votes and no more person
    votes than static ones (a cabinet right behind a person is often inside the
    person's removed frustum: ambiguous cells count as static). The tracker never removes points in known-static
    cells: a person standing against a cabinet merges with it into one LiDAR
    cluster, but the cabinet, seen by the camera and not removed, is kept.
    Cells farther than ``forget_radius`` from the robot are forgotten.
    """

    _OFFSET = 1 << 30

    def __init__(self, cell: float, *, max_range: float = 8.0, min_votes: int = 2, forget_radius: float = 40.0):
        self.cell = float(cell)
        self.max_range = float(max_range)
        self.min_votes = int(min_votes)
        self.forget_radius = float(forget_radius)
        self.keys = np.empty(0, dtype=np.int64)  # sorted
        self.static = np.empty(0, dtype=np.int32)
        self.person = np.empty(0, dtype=np.int32)
        self._scans = 0

    def _keys(self, xy_odom: np.ndarray) -> np.ndarray:
        cells = np.floor(np.asarray(xy_odom, dtype=np.float64) / self.cell).astype(np.int64) + self._OFFSET
        return (cells[:, 0] << 31) | cells[:, 1]

    def update(self, frame: Frame, clusters: ScanClusters, removed: np.ndarray, T_odom_lidar: np.ndarray) -> None:
        """Vote with this scan's cells in the cameras' view."""
        self._scans += 1
        if not frame.cameras or clusters.cell_xy is None or len(clusters.cell_xy) == 0:
            return
        cell_xy = clusters.cell_xy
        near = np.flatnonzero(np.hypot(cell_xy[:, 0], cell_xy[:, 1]) <= self.max_range)
        if len(near) == 0:
            return
        a, b, c = clusters.ground
        # A cell is in view if a point 1 m above the floor at its centre projects into an image.
        probe = np.column_stack([cell_xy[near], a * cell_xy[near, 0] + b * cell_xy[near, 1] + c + 1.0])
        in_view = in_view_mask(probe.astype(np.float32), frame.cameras)
        near = near[in_view]
        if len(near) == 0:
            return
        n_cells = len(cell_xy)
        band = clusters.cell_of_point >= 0
        total = np.bincount(clusters.cell_of_point[band], minlength=n_cells)
        removed_cells = clusters.cell_of_point[np.asarray(removed, dtype=np.int64)]
        hit = np.bincount(removed_cells[removed_cells >= 0], minlength=n_cells)
        fraction = hit[near] / np.maximum(total[near], 1)
        person_vote, static_vote = fraction >= 0.5, fraction <= 0.1
        voted = person_vote | static_vote
        xy_odom = transform_points(T_odom_lidar, np.column_stack([cell_xy[near[voted]], np.zeros(voted.sum())]))
        self._add(self._keys(xy_odom[:, :2]), static_vote[voted], person_vote[voted])
        if self._scans % 50 == 0:
            self._forget(T_odom_lidar[:2, 3])

    def _add(self, keys: np.ndarray, static_vote: np.ndarray, person_vote: np.ndarray) -> None:
        keys, inverse = np.unique(keys, return_inverse=True)
        static_new = np.bincount(inverse, static_vote, minlength=len(keys)) > 0
        person_new = np.bincount(inverse, person_vote, minlength=len(keys)) > 0
        merged = np.union1d(self.keys, keys)
        static = np.zeros(len(merged), dtype=np.int32)
        person = np.zeros(len(merged), dtype=np.int32)
        old = np.searchsorted(merged, self.keys)
        static[old], person[old] = self.static, self.person
        new = np.searchsorted(merged, keys)
        static[new] += static_new
        person[new] += person_new
        self.keys, self.static, self.person = merged, static, person

    def _forget(self, robot_xy: np.ndarray) -> None:
        cells = np.stack([(self.keys >> 31) - self._OFFSET, (self.keys & ((1 << 31) - 1)) - self._OFFSET], axis=1)
        keep = np.hypot(*((cells + 0.5) * self.cell - robot_xy).T) <= self.forget_radius
        self.keys, self.static, self.person = self.keys[keep], self.static[keep], self.person[keep]

    def is_static(self, xy_odom: np.ndarray) -> np.ndarray:
        """N bool: the point's cell is known static."""
        if len(self.keys) == 0 or len(xy_odom) == 0:
            return np.zeros(len(xy_odom), dtype=bool)
        keys = self._keys(xy_odom)
        index = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        found = self.keys[index] == keys
        static, person = self.static[index], self.person[index]
        return found & (static >= self.min_votes) & (person <= static)


# ------------------------------------------------------------------ the stage


class DetectionSeededTracker:
    """Keep removing the people the camera strategy removed, after they left the camera's view.

    ``update(frame, detections, result)`` takes the camera strategy's
    :class:`~dynfilter.types.RemovalResult` and returns a new one whose ``removed``
    adds the points of every tracked person; ``extra["tracks"]`` lists the tracks
    (id, class_name, centroid, extent, velocity -- current LiDAR frame --, points,
    age, missed, seeded_by_camera). The camera strategy's own ``extra["tracks"]``,
    if any, moves to ``extra["camera_tracks"]``. Options: :data:`TRACKING_OPTIONS`
    (every one but ``enabled``).

    Per scan: person-sized clusters are associated to the tracks (Hungarian);
    a track left without one (its person merged with a cabinet, a pillar or another
    person into a larger cluster) is measured locally -- the clustered points within
    ``local_radius`` of its prediction that are not in camera-known static cells
    (:class:`StaticEvidence`). New tracks start on person-sized clusters mostly
    removed by the camera strategy, or on the camera-removed part of a larger cluster.
    """

    def __init__(
        self,
        *,
        seed_min_overlap: float = 0.5,
        local_radius: float = 0.25,
        camera_veto_range: float = 15.0,
        static_evidence_range: float = 8.0,
        gate_distance: float = 1.0,
        size_gate: float = 0.6,
        max_missed: int = 10,
        process_noise: float = 1.5,
        measurement_noise: float = 0.12,
        max_speed: float = 3.0,
        min_cluster_points: int = 8,
        max_cluster_points: int = 4000,
        max_footprint: float = 1.0,
        min_top: float = 0.5,
        min_thickness: float = 0.025,
        **cluster_options,
    ):
        self.seed_min_overlap = seed_min_overlap
        self.local_radius = local_radius
        self.camera_veto_range = camera_veto_range
        self.size = dict(
            min_cluster_points=min_cluster_points,
            max_cluster_points=max_cluster_points,
            max_footprint=max_footprint,
            min_top=min_top,
            min_thickness=min_thickness,
        )
        defaults = {option.name: option.default for option in CLUSTER_OPTIONS}
        unknown = set(cluster_options) - set(defaults)
        if unknown:
            raise TypeError(f"unknown tracking options: {sorted(unknown)}")
        self.params = ClusterParams.from_options({**defaults, **cluster_options})
        self.tracker = ClusterTracker(
            gate_distance=gate_distance,
            size_gate=size_gate,
            max_missed=max_missed,
            process_noise=process_noise,
            measurement_noise=measurement_noise,
            max_speed=max_speed,
            max_range=self.params.max_range,
        )
        self.evidence = StaticEvidence(0.05, max_range=static_evidence_range)
        self.ego_motion = EgoMotion()
        self._last_time: float | None = None
        self._pending: list[np.ndarray] = []  # last scan's seed positions (odometry x/y)

    @property
    def tracks(self) -> list[Track]:
        return self.tracker.tracks

    def get_state(self) -> dict:
        """Everything carried between scans (picklable), for a resumed run to continue exactly."""
        return dict(self.__dict__)

    def set_state(self, state: dict) -> None:
        self.__dict__.update(state)

    def update(self, frame: Frame, detections: list[Detection], result: RemovalResult) -> RemovalResult:
        """Extend ``result`` (the camera strategy's) with the points of every tracked person."""
        points = frame.points
        clusters = cluster_scan(points, self.params)
        T_odom_lidar = self.ego_motion.pose(frame, clusters)
        T_lidar_odom = invert(T_odom_lidar)
        dt = 0.1 if self._last_time is None else float(np.clip(frame.timestamp - self._last_time, 1e-3, 2.0))
        self._last_time = frame.timestamp
        camera_removed = np.asarray(result.removed, dtype=np.int64)
        self.evidence.update(frame, clusters, camera_removed, T_odom_lidar)

        candidates = person_sized(clusters, points, **self.size)
        candidates = self._not_vetoed(frame, clusters, candidates, camera_removed)
        centroids = transform_points(T_odom_lidar, clusters.centroid[candidates]).astype(np.float64)
        extents = clusters.extent[candidates]
        densities = log_density(clusters.counts[candidates], clusters.centroid[candidates, :2])

        # 1. Person-sized clusters continue the tracks.
        self.tracker.predict(dt)
        matches = self.tracker.associate(centroids, clusters.footprint[candidates], densities)
        self.tracker.apply(matches, centroids, extents, densities)
        for track in self.tracker.tracks:
            if track.cluster >= 0:
                track.cluster = int(candidates[track.cluster])
                track.points = self._not_static(clusters.members(track.cluster), points, T_odom_lidar)

        # 2. Tracks without one: measured locally inside a larger cluster.
        claimed = {track.cluster for track in self.tracker.tracks if track.cluster >= 0}
        for track in self.tracker.tracks:
            if track.cluster < 0 and track.missed > 0:
                self._measure_locally(track, clusters, points, T_odom_lidar, T_lidar_odom, claimed)

        # 3. New tracks where the camera strategy removed a person.
        self._seed(clusters, candidates, centroids, extents, points, camera_removed, result, detections, T_odom_lidar)

        self.tracker.drop_lost(T_odom_lidar[:2, 3])
        held = [track.points for track in self.tracker.tracks if len(track.points)]
        removed = merge_removed(camera_removed, *held)
        records = [track_record(track, T_lidar_odom) for track in self.tracker.tracks]
        extra = dict(result.extra)
        if "tracks" in extra:
            # The camera strategy's own (motion-compensation) tracks stay available under another key.
            extra["camera_tracks"] = extra.pop("tracks")
        extra["tracks"] = records
        return RemovalResult(removed, dict(result.per_detection), extra)

    # -- pieces --------------------------------------------------------------
    def _not_vetoed(
        self, frame: Frame, clusters: ScanClusters, candidates: np.ndarray, camera_removed: np.ndarray
    ) -> np.ndarray:
        """Drop the candidates a camera sees (within ``camera_veto_range``) whose points it did not remove.

        The camera strategy is the authority on what is a person while it sees it: a
        cabinet corner next to a tracked person is not the person, whatever its size.
        """
        if not frame.cameras or len(candidates) == 0 or self.camera_veto_range <= 0:
            return candidates
        centroid = clusters.centroid[candidates]
        near = np.hypot(centroid[:, 0], centroid[:, 1]) <= self.camera_veto_range
        if not near.any():
            return candidates
        seen = np.zeros(len(candidates), dtype=bool)
        seen[near] = in_view_mask(centroid[near].astype(np.float32), frame.cameras)
        if not seen.any():
            return candidates
        removed_labels = clusters.labels[camera_removed]
        removed_count = np.bincount(removed_labels[removed_labels >= 0], minlength=len(clusters))[candidates]
        untouched = removed_count < 0.1 * clusters.counts[candidates]
        return candidates[~(seen & untouched)]

    def _not_static(self, indices: np.ndarray, points: np.ndarray, T_odom_lidar: np.ndarray) -> np.ndarray:
        """The indices whose points are not in camera-known static cells."""
        if len(indices) == 0:
            return indices
        xy = transform_points(T_odom_lidar, points[indices])[:, :2]
        return indices[~self.evidence.is_static(xy)]

    def _off_structure(
        self, indices: np.ndarray, centre_xy: np.ndarray, clusters: ScanClusters, points: np.ndarray
    ) -> np.ndarray:
        """A track's points without the flat structure it stands against.

        The wall, cabinet front or pillar face a person touches continues beyond
        them: up to two vertical planes are fitted to the clustered points in a ring
        just outside the track's ``local_radius`` and their points are dropped.
        """
        if len(indices) == 0:
            return indices
        outer = self.local_radius + STRUCTURE_RING
        near = _clusters_near(clusters, centre_xy, outer)
        if len(near) == 0:
            return indices
        around = clusters.members_of(near)
        offset = points[around, :2] - centre_xy
        distance2 = np.einsum("ij,ij->i", offset, offset)
        ring = around[(distance2 > self.local_radius**2) & (distance2 <= outer**2)]
        ring = ring[~np.isin(ring, indices, assume_unique=True)]
        return _off_planes(indices, ring, points)

    def _measure_locally(
        self,
        track: Track,
        clusters: ScanClusters,
        points: np.ndarray,
        T_odom_lidar: np.ndarray,
        T_lidar_odom: np.ndarray,
        claimed: set,
    ) -> None:
        """Find a missed track's person inside a larger cluster: non-static points near its prediction."""
        centre = transform_points(T_lidar_odom, np.array([[*track.position, track.height]]))[0]
        radius = self.local_radius
        near = [int(k) for k in _clusters_near(clusters, centre[:2], radius) if k not in claimed]
        if not near:
            return
        indices = clusters.members_of(near)
        offset = points[indices, :2] - centre[:2]
        indices = indices[np.einsum("ij,ij->i", offset, offset) <= radius * radius]
        indices = self._off_structure(indices, centre[:2], clusters, points)
        indices = self._not_static(indices, points, T_odom_lidar)
        if len(indices) < self.size["min_cluster_points"]:
            return
        if not self._person_like(indices, points, clusters):
            return
        selected = points[indices].astype(np.float64)
        centroid_lidar = selected.mean(axis=0)
        centroid = transform_points(T_odom_lidar, centroid_lidar[None])[0]
        if np.linalg.norm(centroid[:2] - track.position) > self.tracker.gate_distance:
            return
        # Far more points than the person showed on their own: a surface they stand against
        # is creeping in. Only person-sized clusters and camera seeds set the expected density.
        density = float(log_density(np.count_nonzero(clusters.cell_of_point[indices] >= 0), centroid_lidar[:2]))
        if not abs(density - track.log_density) <= LOCAL_LOG_DENSITY_RATIO:
            return
        # A local measurement is biased towards the surface behind the person: it moves
        # the track only as much as a noisy measurement may.
        self.tracker.correct(track, centroid, track.extent, None, noise_scale=3.0)
        track.points = indices

    def _seed(
        self,
        clusters: ScanClusters,
        candidates: np.ndarray,
        centroids: np.ndarray,
        extents: np.ndarray,
        points: np.ndarray,
        camera_removed: np.ndarray,
        result: RemovalResult,
        detections: list[Detection],
        T_odom_lidar: np.ndarray,
    ) -> None:
        """Start tracks on what the camera strategy removed and no track holds yet.

        Per detection (``result.per_detection``): the cluster holding most of its
        removed points is its object. A person-sized cluster mostly removed by the
        camera strategy becomes a track; in a larger cluster (a person against a
        cabinet) the detection's own points do. Without per-detection indices, every
        person-sized cluster mostly removed is a seed.
        """
        if len(camera_removed) == 0:
            self._pending = []
            return
        labels_removed = clusters.labels[camera_removed]
        removed_per_cluster = np.bincount(labels_removed[labels_removed >= 0], minlength=len(clusters))
        total = clusters.labelled_counts()
        overlap = removed_per_cluster / np.maximum(total, 1)
        local_of = {int(k): i for i, k in enumerate(candidates)}
        for track in self.tracker.tracks:
            if track.cluster >= 0 and overlap[track.cluster] >= self.seed_min_overlap:
                track.seeded_by_camera = True

        seeds: list[tuple[int, np.ndarray, str]] = []  # (cluster, the detection's points in it, class)
        if result.per_detection:
            for index, indices in result.per_detection.items():
                indices = np.asarray(indices, dtype=np.int64)
                labels = clusters.labels[indices]
                labelled = labels[labels >= 0]
                if len(labelled) < self.size["min_cluster_points"]:
                    continue
                k = int(np.bincount(labelled).argmax())
                if np.count_nonzero(labelled == k) < 0.5 * len(labelled):
                    continue  # the detection's points are spread over several clusters: no object
                class_name = detections[index].class_name if 0 <= index < len(detections) else "person"
                seeds.append((k, indices[labels == k], class_name))
        else:
            seeds = [
                (int(k), clusters.members(int(k)), "person") for k in candidates if overlap[k] >= self.seed_min_overlap
            ]

        held = {track.cluster for track in self.tracker.tracks if track.cluster >= 0}
        pending: list[np.ndarray] = []
        for k, own, class_name in seeds:
            if k in held:
                continue
            if k in local_of:
                if overlap[k] < self.seed_min_overlap:
                    continue
                centroid, extent, members = centroids[local_of[k]], extents[local_of[k]], clusters.members(k)
            else:
                # The detection's part of a larger cluster (a person against a cabinet).
                own = self._not_static(own, points, T_odom_lidar)
                if not self._person_like(own, points, clusters):
                    continue
                selected = points[own].astype(np.float64)
                extent = selected.max(axis=0) - selected.min(axis=0)
                centroid = transform_points(T_odom_lidar, selected.mean(axis=0, keepdims=True))[0]
                centroid = centroid.astype(np.float64)
                members = own
            if self._near_a_track(centroid):
                continue
            # Mostly where the cameras saw static things: the camera strategy overreached.
            if len(members) and len(self._not_static(members, points, T_odom_lidar)) < 0.5 * len(members):
                continue
            # A person is removed scan after scan; a one-off removal (a wall behind a person at the
            # image border) is not. Seeds must repeat in consecutive scans.
            pending.append(centroid[:2])
            if not any(
                np.linalg.norm(centroid[:2] - previous) < self.tracker.gate_distance for previous in self._pending
            ):
                continue
            track = self.tracker.start(centroid, extent, k, class_name=class_name, seeded_by_camera=True)
            track.points = self._not_static(members, points, T_odom_lidar)
            lidar_xy = points[track.points, :2].mean(axis=0) if len(track.points) else np.zeros(2)
            track.log_density = float(
                log_density(np.count_nonzero(clusters.cell_of_point[track.points] >= 0), lidar_xy)
            )
            held.add(k)
        self._pending = pending

    def _person_like(self, indices: np.ndarray, points: np.ndarray, clusters: ScanClusters) -> bool:
        """Points that can be a person on their own: enough of them, tall, narrow, not a flat wall piece."""
        if len(indices) < self.size["min_cluster_points"]:
            return False
        if np.nanmax(clusters.height_above_ground[indices]) < self.size["min_top"]:
            return False
        xy = points[indices, :2]
        extent = xy.max(axis=0) - xy.min(axis=0)
        if max(extent[0], extent[1]) > self.size["max_footprint"]:
            return False
        return thickness(xy) >= self.size["min_thickness"]

    def _near_a_track(self, centroid_odom: np.ndarray) -> bool:
        """A piece of a person already tracked (their cluster split for a scan) starts nothing."""
        return any(
            np.linalg.norm(track.position - centroid_odom[:2]) < 0.75 * self.tracker.gate_distance
            for track in self.tracker.tracks
        )
