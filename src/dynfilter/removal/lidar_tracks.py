"""LiDAR tracks of clusters: constant-velocity Kalman filters on the ground plane, Hungarian association.

:class:`ClusterTracker` (predict, gate, assign, update, drop) and its :class:`LidarTrack`
are shared by the detection-seeded tracker (:mod:`.detection_tracking`) and the
moving-object filter (:mod:`.moving_objects`); :func:`track_record` is what observers see
of a track (:class:`~dynfilter.types.TrackRecord`). Positions are in the odometry frame
(x, y, vx, vy); standing people are tracks with zero velocity.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry import transform_points
from ..types import TrackRecord

__all__ = ["LidarTrack", "ClusterTracker", "track_record", "merge_removed", "MIN_GATE"]

#: The smallest association gate, m (see ClusterTracker.associate).
MIN_GATE = 0.35


def merge_removed(removed: np.ndarray, *more: np.ndarray) -> np.ndarray:
    """Sorted unique int64 union of index arrays."""
    arrays = [np.asarray(removed, dtype=np.int64)] + [np.asarray(m, dtype=np.int64) for m in more if len(m)]
    return np.unique(np.concatenate(arrays)) if len(arrays) > 1 else arrays[0].copy()


@dataclass
class LidarTrack:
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
        self.tracks: list[LidarTrack] = []
        self._next_id = 1

    @classmethod
    def of(cls, params, *, max_speed: float) -> ClusterTracker:
        """The tracker of a stage's params (``gate_distance``, ``size_gate``, ``max_missed``,
        ``process_noise``, ``measurement_noise`` and the clustering's ``max_range``)."""
        return cls(
            gate_distance=params.gate_distance,
            size_gate=params.size_gate,
            max_missed=params.max_missed,
            process_noise=params.process_noise,
            measurement_noise=params.measurement_noise,
            max_speed=max_speed,
            max_range=params.max_range,
        )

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

    def _update(self, track: LidarTrack, measurement: np.ndarray, noise_scale: float = 1.0) -> None:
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

        Returns {track index: cluster index}. ``log_densities`` (see :func:`.person_shape.log_density`)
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
        track: LidarTrack,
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

    def start(self, centroid_odom: np.ndarray, extent: np.ndarray, cluster: int, **attributes) -> LidarTrack:
        """A new track at a cluster, at rest, with an uncertain velocity."""
        covariance = np.diag([self.measurement_noise**2] * 2 + [1.0, 1.0])
        track = LidarTrack(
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
        kept: list[LidarTrack] = []
        for track in self.tracks:
            if track.missed > self.max_missed:
                continue
            if np.linalg.norm(track.position - sensor_xy_odom) > self.max_range:
                continue
            kept.append(track)
        # Two tracks on one person (a cluster that split for a scan): keep the older one.
        kept.sort(key=lambda t: t.id)
        unique: list[LidarTrack] = []
        for track in kept:
            if track.cluster < 0 and any(
                np.linalg.norm(track.position - other.position) < 0.5 * self.gate_distance for other in unique
            ):
                continue
            unique.append(track)
        self.tracks = unique


def track_record(track: LidarTrack, T_lidar_odom: np.ndarray, free_fraction: float | None = None) -> TrackRecord:
    """What observers see of a track: centroid, extent and velocity in the current LiDAR frame."""
    centroid = transform_points(T_lidar_odom, np.array([[*track.position, track.height]]))[0]
    velocity = T_lidar_odom[:3, :3] @ np.array([*track.velocity, 0.0])
    return TrackRecord(
        id=track.id,
        class_name=track.class_name,
        centroid=centroid.astype(np.float64),
        extent=np.asarray(track.extent, dtype=np.float64).copy(),
        velocity=velocity.astype(np.float64),
        points=track.points,
        age=track.age,
        missed=track.missed,
        seeded_by_camera=track.seeded_by_camera,
        free_fraction=free_fraction,
    )
