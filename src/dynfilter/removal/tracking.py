"""People outside the camera's view: LiDAR tracks seeded by the camera's removals.

The camera-based strategy only removes a person while a camera sees them; on a
robot with one forward camera most of the LiDAR points on people come from people
beside or behind it. :class:`DetectionSeededTracker` runs after the camera
strategy and extends its removal in time and space:

* Every scan is cut into clusters (:mod:`.lidar_clusters`: ground removal and
  Euclidean clustering in the ground plane). A person-sized cluster most of whose
  points the camera strategy removed (``seed_min_overlap``) starts a track.
* Tracks are followed by a constant-velocity Kalman filter on the ground plane of
  the odometry frame (x, y, vx, vy), associated to the person-sized clusters of
  each later scan by Hungarian assignment (:func:`scipy.optimize.linear_sum_assignment`)
  gated by distance and by size. Standing people are tracks with zero velocity.
* Every point of an associated cluster is removed, in view or not, until the track
  is lost: ``max_missed`` scans without association, or its predicted position
  leaves the clustered range.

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
    "person_sized",
    "merge_removed",
]

#: Options that say which clusters can be a person (shared with the moving-object filter).
PERSON_SIZE_OPTIONS: tuple[Option, ...] = (
    Option("min_cluster_points", int, 8, "clusters with fewer points are never tracked", min=1),
    Option("max_cluster_points", int, 4000, "clusters with more points are never tracked", min=1),
    Option("max_footprint", float, 1.3, "clusters wider than this (larger horizontal side) are not people, m",
           min=0.05),
    Option("min_top", float, 0.5, "clusters whose top is lower than this above the floor are not people, m",
           min=0.0),
)

#: Options of the Kalman filter and the association (shared with the moving-object filter).
KALMAN_OPTIONS: tuple[Option, ...] = (
    Option("gate_distance", float, 0.8,
           "a cluster farther than this from a track's predicted position is not its person, m", min=0.01),
    Option("size_gate", float, 0.6,
           "a cluster whose footprint differs from the track's by more than this is not its person, m",
           min=0.0),
    Option("max_missed", int, 10, "a track is dropped after this many scans without a cluster", min=0),
    Option("process_noise", float, 1.5, "acceleration noise of the constant-velocity model (std), m/s^2",
           min=0.0),
    Option("measurement_noise", float, 0.12, "noise of a cluster's centroid (std), m", min=0.001),
    Option("max_speed", float, 3.0, "speeds above this are clamped (people do not run through corridors), m/s",
           min=0.0),
)

#: Options of :class:`DetectionSeededTracker` (config table ``[removal.tracking]``).
TRACKING_OPTIONS: tuple[Option, ...] = (
    Option("enabled", bool, False, "follow people the camera removed with LiDAR tracks (also out of view)"),
    Option("seed_min_overlap", float, 0.5,
           "a person-sized cluster with at least this fraction of its points removed by the camera "
           "strategy starts a track", min=0.0, max=1.0),
    *KALMAN_OPTIONS,
    *PERSON_SIZE_OPTIONS,
    *CLUSTER_OPTIONS,
)


def merge_removed(removed: np.ndarray, *more: np.ndarray) -> np.ndarray:
    """Sorted unique int64 union of index arrays."""
    arrays = [np.asarray(removed, dtype=np.int64)] + [np.asarray(m, dtype=np.int64) for m in more if len(m)]
    return np.unique(np.concatenate(arrays)) if len(arrays) > 1 else arrays[0]


def person_sized(clusters: ScanClusters, *, min_cluster_points: int, max_cluster_points: int,
                 max_footprint: float, min_top: float) -> np.ndarray:
    """Indices of the clusters that can be a person (point count, footprint, height)."""
    if len(clusters) == 0:
        return np.empty(0, dtype=np.int64)
    ok = ((clusters.counts >= min_cluster_points) & (clusters.counts <= max_cluster_points)
          & (clusters.footprint <= max_footprint) & (clusters.top >= min_top))
    return np.flatnonzero(ok)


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
        """One x/y point per occupied ``icp_cell`` cell of the clustered (non-ground) points."""
        xy = points[clusters.labels >= 0, :2]
        if len(xy) == 0:
            return np.empty((0, 2))
        cells = np.unique(np.floor(xy / self.icp_cell).astype(np.int64), axis=0)
        return (cells + 0.5) * self.icp_cell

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

    def __init__(self, *, gate_distance: float, size_gate: float, max_missed: int, process_noise: float,
                 measurement_noise: float, max_speed: float, max_range: float):
        self.gate_distance = gate_distance
        self.size_gate = size_gate
        self.max_missed = max_missed
        self.process_noise = process_noise
        self.measurement_noise = measurement_noise
        self.max_speed = max_speed
        self.max_range = max_range
        self.tracks: list[Track] = []
        self._next_id = 1

    # -- Kalman filter -------------------------------------------------------
    def predict(self, dt: float) -> None:
        """Move every track ``dt`` seconds ahead (constant velocity, white acceleration noise)."""
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q = self.process_noise ** 2
        # Discrete white-noise acceleration model, per axis.
        q_block = q * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        noise = np.zeros((4, 4))
        noise[np.ix_([0, 2], [0, 2])] = q_block
        noise[np.ix_([1, 3], [1, 3])] = q_block
        for track in self.tracks:
            track.state = f @ track.state
            track.covariance = f @ track.covariance @ f.T + noise
            track.age += 1
            track.cluster = -1

    def _update(self, track: Track, measurement: np.ndarray) -> None:
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1.0
        innovation = measurement - h @ track.state
        s = h @ track.covariance @ h.T + np.eye(2) * self.measurement_noise ** 2
        gain = track.covariance @ h.T @ np.linalg.inv(s)
        track.state = track.state + gain @ innovation
        track.covariance = (np.eye(4) - gain @ h) @ track.covariance
        speed = np.hypot(*track.state[2:])
        if speed > self.max_speed > 0:
            track.state[2:] *= self.max_speed / speed

    # -- one scan ------------------------------------------------------------
    def associate(self, centroids_odom: np.ndarray, footprints: np.ndarray) -> dict[int, int]:
        """Hungarian assignment of clusters to tracks, gated by distance and size: {track index: cluster}."""
        if not self.tracks or len(centroids_odom) == 0:
            return {}
        predicted = np.array([track.position for track in self.tracks])
        distance = np.linalg.norm(predicted[:, None, :] - centroids_odom[None, :, :2], axis=2)
        # The gate widens with the track's position uncertainty (missed scans), up to twice the base gate.
        sigma = np.sqrt(np.array([max(track.covariance[0, 0], track.covariance[1, 1]) for track in self.tracks]))
        gate = np.minimum(self.gate_distance + 2.0 * sigma, 2.0 * self.gate_distance)
        size_difference = np.abs(np.array([track.footprint for track in self.tracks])[:, None] - footprints[None, :])
        allowed = (distance <= gate[:, None]) & (size_difference <= self.size_gate)
        if not allowed.any():
            return {}
        cost = np.where(allowed, distance, 1e6)
        rows, cols = linear_sum_assignment(cost)
        return {int(r): int(c) for r, c in zip(rows, cols) if allowed[r, c]}

    def apply(self, matches: dict[int, int], centroids_odom: np.ndarray, extents: np.ndarray) -> None:
        """Kalman-update the matched tracks, count misses for the others."""
        for index, track in enumerate(self.tracks):
            cluster = matches.get(index)
            if cluster is None:
                track.missed += 1
                continue
            self._update(track, centroids_odom[cluster, :2])
            track.height = 0.7 * track.height + 0.3 * float(centroids_odom[cluster, 2])
            track.extent = 0.7 * track.extent + 0.3 * extents[cluster]
            track.missed = 0
            track.hits += 1
            track.cluster = cluster
            track.max_displacement = max(track.max_displacement,
                                         float(np.linalg.norm(track.position - track.first_position)))

    def start(self, centroid_odom: np.ndarray, extent: np.ndarray, cluster: int, **attributes) -> Track:
        """A new track at a cluster, at rest, with an uncertain velocity."""
        covariance = np.diag([self.measurement_noise ** 2] * 2 + [1.0, 1.0])
        track = Track(self._next_id, np.r_[centroid_odom[:2], 0.0, 0.0], covariance, float(centroid_odom[2]),
                      np.asarray(extent, dtype=np.float64).copy(), cluster=cluster,
                      first_position=np.asarray(centroid_odom[:2], dtype=np.float64).copy(), **attributes)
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
            if track.cluster < 0 and any(np.linalg.norm(track.position - other.position)
                                         < 0.5 * self.gate_distance for other in unique):
                continue
            unique.append(track)
        self.tracks = unique


def track_record(track: Track, T_lidar_odom: np.ndarray, clusters: ScanClusters) -> dict:
    """What observers log of a track: centroid, extent and velocity in the current LiDAR frame."""
    centroid = transform_points(T_lidar_odom, np.array([[*track.position, track.height]]))[0]
    velocity = T_lidar_odom[:3, :3] @ np.array([*track.velocity, 0.0])
    points = clusters.members(track.cluster) if track.cluster >= 0 else np.empty(0, dtype=np.int64)
    return {
        "id": track.id,
        "class_name": track.class_name,
        "centroid": centroid.astype(np.float64),
        "extent": np.asarray(track.extent, dtype=np.float64).copy(),
        "velocity": velocity.astype(np.float64),
        "points": points,
        "age": track.age,
        "missed": track.missed,
        "seeded_by_camera": track.seeded_by_camera,
    }


# ------------------------------------------------------------------ the stage

class DetectionSeededTracker:
    """Keep removing the people the camera strategy removed, after they left the camera's view.

    ``update(frame, detections, result)`` takes the camera strategy's
    :class:`~dynfilter.types.RemovalResult` and returns a new one whose ``removed``
    adds every point of the clusters held by a track; ``extra["tracks"]`` lists the
    tracks (id, class_name, centroid, extent, velocity -- current LiDAR frame --,
    points, age, missed, seeded_by_camera). Options: :data:`TRACKING_OPTIONS`
    (every one but ``enabled``).
    """

    def __init__(self, *, seed_min_overlap: float = 0.5, gate_distance: float = 0.8, size_gate: float = 0.6,
                 max_missed: int = 10, process_noise: float = 1.5, measurement_noise: float = 0.12,
                 max_speed: float = 3.0, min_cluster_points: int = 8, max_cluster_points: int = 4000,
                 max_footprint: float = 1.3, min_top: float = 0.5, **cluster_options):
        self.seed_min_overlap = seed_min_overlap
        self.size = dict(min_cluster_points=min_cluster_points, max_cluster_points=max_cluster_points,
                         max_footprint=max_footprint, min_top=min_top)
        defaults = {option.name: option.default for option in CLUSTER_OPTIONS}
        unknown = set(cluster_options) - set(defaults)
        if unknown:
            raise TypeError(f"unknown tracking options: {sorted(unknown)}")
        self.params = ClusterParams.from_options({**defaults, **cluster_options})
        self.tracker = ClusterTracker(gate_distance=gate_distance, size_gate=size_gate, max_missed=max_missed,
                                      process_noise=process_noise, measurement_noise=measurement_noise,
                                      max_speed=max_speed, max_range=self.params.max_range)
        self.ego_motion = EgoMotion()
        self._last_time: float | None = None

    @property
    def tracks(self) -> list[Track]:
        return self.tracker.tracks

    def update(self, frame: Frame, detections: list[Detection], result: RemovalResult) -> RemovalResult:
        """Extend ``result`` (the camera strategy's) with the points of every tracked person."""
        clusters = cluster_scan(frame.points, self.params)
        T_odom_lidar = self.ego_motion.pose(frame, clusters)
        dt = 0.1 if self._last_time is None else float(np.clip(frame.timestamp - self._last_time, 1e-3, 2.0))
        self._last_time = frame.timestamp

        candidates = person_sized(clusters, **self.size)
        centroids = transform_points(T_odom_lidar, clusters.centroid[candidates]).astype(np.float64)
        extents = clusters.extent[candidates]
        footprints = clusters.footprint[candidates]

        self.tracker.predict(dt)
        matches = self.tracker.associate(centroids, footprints)
        self.tracker.apply(matches, centroids, extents)
        matched_candidates = set(matches.values())

        # The camera's share of each candidate cluster; clusters mostly removed by it are people.
        overlap = self._camera_overlap(clusters, result.removed)[candidates] if len(candidates) else np.empty(0)
        for track in self.tracker.tracks:
            if track.cluster >= 0 and overlap[track.cluster] >= self.seed_min_overlap:
                track.seeded_by_camera = True
        positions = np.array([track.position for track in self.tracker.tracks]).reshape(-1, 2)
        for local in np.flatnonzero(overlap >= self.seed_min_overlap):
            if int(local) in matched_candidates:
                continue
            # A piece of a person already tracked (their cluster split for a scan) starts nothing.
            if len(positions) and np.min(np.linalg.norm(positions - centroids[local, :2], axis=1)) \
                    < 0.75 * self.tracker.gate_distance:
                continue
            class_name = self._class_of(clusters.members(candidates[local]), result, detections)
            self.tracker.start(centroids[local], extents[local], int(local), class_name=class_name,
                               seeded_by_camera=True)

        self.tracker.drop_lost(T_odom_lidar[:2, 3])
        # Track clusters are candidate-local indices until here; report scan cluster ids.
        for track in self.tracker.tracks:
            if track.cluster >= 0:
                track.cluster = int(candidates[track.cluster])
        held = [track.cluster for track in self.tracker.tracks if track.cluster >= 0]
        removed = merge_removed(result.removed, clusters.members_of(held))
        T_lidar_odom = invert(T_odom_lidar)
        records = [track_record(track, T_lidar_odom, clusters) for track in self.tracker.tracks]
        return RemovalResult(removed, dict(result.per_detection), {**result.extra, "tracks": records})

    @staticmethod
    def _camera_overlap(clusters: ScanClusters, removed: np.ndarray) -> np.ndarray:
        """Per cluster: the fraction of its points in ``removed``."""
        k = len(clusters)
        labelled = clusters.labels[clusters.labels >= 0]
        total = np.bincount(labelled, minlength=k)
        if len(removed) == 0:
            return np.zeros(k)
        hit = clusters.labels[np.asarray(removed, dtype=np.int64)]
        hit = hit[hit >= 0]
        return np.bincount(hit, minlength=k) / np.maximum(total, 1)

    @staticmethod
    def _class_of(members: np.ndarray, result: RemovalResult, detections: list[Detection]) -> str:
        """The class of the detection that removed most of a cluster's points ("person" if unknown)."""
        best, best_count = "person", 0
        for index, indices in result.per_detection.items():
            count = int(np.isin(members, indices, assume_unique=False).sum())
            if count > best_count and 0 <= index < len(detections):
                best, best_count = detections[index].class_name, count
        return best
