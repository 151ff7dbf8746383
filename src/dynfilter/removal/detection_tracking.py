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
   (:class:`~.static_evidence.StaticEvidence`), if what is left still looks like their person.
4. **Seeds.** The cluster holding most of a detection's removed points starts a track
   when the camera strategy removed most of it (``seed_min_overlap``), or -- in a
   larger cluster -- the detection's own points do; seeds must repeat in two
   consecutive scans (a one-off removal of a wall behind a person starts nothing).
5. **Removal.** Every point of a held track is removed, in view or not, until the
   track is lost: ``max_missed`` scans without a measurement, or its position leaves
   the clustered range. Points in camera-known static cells never are.

Ego-motion comes from ``frame.odometry`` (``T_odom_lidar``, wheel odometry) when the
frame has it. Without it, :class:`~.ego_motion.ScanEgoMotion` aligns the scan's ground-plane cells
to the previous scan's with a small 2-D point-to-point ICP (cKDTree) and chains the
increments into a pseudo-odometry -- a few milliseconds per scan, and only then.
The stages never read the SLAM backend's state: data flows one way.

The pieces live beside this module: clusters (:mod:`.lidar_clusters`), the person
shape tests (:mod:`.person_shape`), the tracks (:mod:`.lidar_tracks`, shared with
:mod:`.moving_objects`), ego-motion (:mod:`.ego_motion`) and the camera's static
evidence (:mod:`.static_evidence`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import invert, transform_points
from ..projection import in_view_mask
from ..providers import option
from ..types import Detection, Frame, RemovalResult
from .ego_motion import ScanEgoMotion
from .lidar_clusters import ClusterParams, ScanClusters, cluster_scan
from .lidar_tracks import ClusterTracker, LidarTrack, merge_removed, track_record
from .person_shape import PersonSizeParams, log_density, person_sized, thickness
from .static_evidence import StaticEvidence

__all__ = ["TrackingParams", "DetectionSeededTracker"]

#: Width of the ring around a local measurement's cylinder whose points model the
#: structure a person stands against, m; points within PLANE_TOLERANCE of it are not theirs.
STRUCTURE_RING = 0.5
PLANE_TOLERANCE = 0.07

#: A local measurement (a person inside a larger cluster) may show at most this many
#: times more (or fewer) points than the track's person did on their own (log ratio).
LOCAL_LOG_DENSITY_RATIO = float(np.log(2.5))


@dataclass(frozen=True)
class _TrackerOwnParams:
    """The tracker's own options (first in ``[removal.tracking]``; see :class:`TrackingParams`)."""

    enabled: bool = option(False, "follow people the camera removed with LiDAR tracks (also out of view)")
    seed_min_overlap: float = option(
        0.5,
        "a person-sized cluster with at least this fraction of its points removed by the camera "
        "strategy starts a track",
        min=0.0,
        max=1.0,
    )
    local_radius: float = option(
        0.25,
        "a track whose person merged into a larger cluster takes that cluster's points within this "
        "distance of its prediction, m",
        min=0.05,
    )
    camera_veto_range: float = option(
        15.0,
        "a cluster a camera sees within this range and the camera strategy did not remove is never "
        "taken by a track, m (0: off)",
        min=0.0,
    )
    static_evidence_range: float = option(
        8.0,
        "cells the cameras saw within this range and the camera strategy kept are known static and "
        "never removed by a track, m",
        min=0.0,
    )
    gate_distance: float = option(
        1.0,
        "a cluster farther than this from a track's predicted position is never its person (the gate is "
        "3 std. dev. of the prediction, at least 0.35 m, at most this), m",
        min=0.01,
    )
    size_gate: float = option(
        0.6, "a cluster whose footprint differs from the track's by more than this is not its person, m", min=0.0
    )
    max_missed: int = option(10, "a track is dropped after this many scans without a cluster", min=0)
    process_noise: float = option(1.5, "acceleration noise of the constant-velocity model (std), m/s^2", min=0.0)
    measurement_noise: float = option(0.12, "noise of a cluster's centroid (std), m", min=0.001)
    max_speed: float = option(3.0, "speeds above this are clamped (people do not run through corridors), m/s", min=0.0)


@dataclass(frozen=True)
class TrackingParams(ClusterParams, PersonSizeParams, _TrackerOwnParams):
    """Options of :class:`DetectionSeededTracker` (config table ``[removal.tracking]``): its own,
    then which clusters can be a person (:class:`~.person_shape.PersonSizeParams`), then the
    clustering (:class:`~.lidar_clusters.ClusterParams`), in that order."""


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


class DetectionSeededTracker:
    """Keep removing the people the camera strategy removed, after they left the camera's view.

    ``update(frame, detections, result)`` takes the camera strategy's
    :class:`~dynfilter.types.RemovalResult` and returns a new one whose ``removed``
    adds the points of every tracked person; its ``tracks`` lists every track
    (:class:`~dynfilter.types.TrackRecord`, current LiDAR frame); the rest of the
    camera strategy's result (``per_detection``, ``rejected``, ``camera_tracks``) is
    carried over. Options: :class:`TrackingParams` (``enabled`` is the stage's switch).

    Per scan: person-sized clusters are associated to the tracks (Hungarian);
    a track left without one (its person merged with a cabinet, a pillar or another
    person into a larger cluster) is measured locally -- the clustered points within
    ``local_radius`` of its prediction that are not in camera-known static cells
    (:class:`StaticEvidence`). New tracks start on person-sized clusters mostly
    removed by the camera strategy, or on the camera-removed part of a larger cluster.
    """

    def __init__(self, params: TrackingParams | None = None):
        self.params = params = params or TrackingParams()
        self.clustering = ClusterParams.of(params)
        self.tracker = ClusterTracker.of(params, max_speed=params.max_speed)
        self.evidence = StaticEvidence(0.05, max_range=params.static_evidence_range)
        self.ego_motion = ScanEgoMotion()
        self._last_time: float | None = None
        self._pending: list[np.ndarray] = []  # last scan's seed positions (odometry x/y)

    @property
    def tracks(self) -> list[LidarTrack]:
        return self.tracker.tracks

    def get_state(self) -> dict:
        """Everything carried between scans (picklable), for a resumed run to continue exactly."""
        return dict(self.__dict__)

    def set_state(self, state: dict) -> None:
        self.__dict__.update(state)

    def update(self, frame: Frame, detections: list[Detection], result: RemovalResult) -> RemovalResult:
        """Extend ``result`` (the camera strategy's) with the points of every tracked person."""
        points = frame.points
        clusters = cluster_scan(points, self.clustering)
        T_odom_lidar = self.ego_motion.pose(frame, clusters)
        T_lidar_odom = invert(T_odom_lidar)
        dt = 0.1 if self._last_time is None else float(np.clip(frame.timestamp - self._last_time, 1e-3, 2.0))
        self._last_time = frame.timestamp
        camera_removed = np.asarray(result.removed, dtype=np.int64)
        self.evidence.update(frame, clusters, camera_removed, T_odom_lidar)

        candidates = person_sized(clusters, points, self.params)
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
        return replace(result, removed=removed, per_detection=dict(result.per_detection), tracks=records)

    # -- pieces --------------------------------------------------------------
    def _not_vetoed(
        self, frame: Frame, clusters: ScanClusters, candidates: np.ndarray, camera_removed: np.ndarray
    ) -> np.ndarray:
        """Drop the candidates a camera sees (within ``camera_veto_range``) whose points it did not remove.

        The camera strategy is the authority on what is a person while it sees it: a
        cabinet corner next to a tracked person is not the person, whatever its size.
        """
        if not frame.cameras or len(candidates) == 0 or self.params.camera_veto_range <= 0:
            return candidates
        centroid = clusters.centroid[candidates]
        near = np.hypot(centroid[:, 0], centroid[:, 1]) <= self.params.camera_veto_range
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
        outer = self.params.local_radius + STRUCTURE_RING
        near = _clusters_near(clusters, centre_xy, outer)
        if len(near) == 0:
            return indices
        around = clusters.members_of(near)
        offset = points[around, :2] - centre_xy
        distance2 = np.einsum("ij,ij->i", offset, offset)
        ring = around[(distance2 > self.params.local_radius**2) & (distance2 <= outer**2)]
        ring = ring[~np.isin(ring, indices, assume_unique=True)]
        return _off_planes(indices, ring, points)

    def _measure_locally(
        self,
        track: LidarTrack,
        clusters: ScanClusters,
        points: np.ndarray,
        T_odom_lidar: np.ndarray,
        T_lidar_odom: np.ndarray,
        claimed: set,
    ) -> None:
        """Find a missed track's person inside a larger cluster: non-static points near its prediction."""
        centre = transform_points(T_lidar_odom, np.array([[*track.position, track.height]]))[0]
        radius = self.params.local_radius
        near = [int(k) for k in _clusters_near(clusters, centre[:2], radius) if k not in claimed]
        if not near:
            return
        indices = clusters.members_of(near)
        offset = points[indices, :2] - centre[:2]
        indices = indices[np.einsum("ij,ij->i", offset, offset) <= radius * radius]
        indices = self._off_structure(indices, centre[:2], clusters, points)
        indices = self._not_static(indices, points, T_odom_lidar)
        if len(indices) < self.params.min_cluster_points:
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
            if track.cluster >= 0 and overlap[track.cluster] >= self.params.seed_min_overlap:
                track.seeded_by_camera = True

        seeds: list[tuple[int, np.ndarray, str]] = []  # (cluster, the detection's points in it, class)
        if result.per_detection:
            for index, indices in result.per_detection.items():
                indices = np.asarray(indices, dtype=np.int64)
                labels = clusters.labels[indices]
                labelled = labels[labels >= 0]
                if len(labelled) < self.params.min_cluster_points:
                    continue
                k = int(np.bincount(labelled).argmax())
                if np.count_nonzero(labelled == k) < 0.5 * len(labelled):
                    continue  # the detection's points are spread over several clusters: no object
                class_name = detections[index].class_name if 0 <= index < len(detections) else "person"
                seeds.append((k, indices[labels == k], class_name))
        else:
            seeds = [
                (int(k), clusters.members(int(k)), "person")
                for k in candidates
                if overlap[k] >= self.params.seed_min_overlap
            ]

        held = {track.cluster for track in self.tracker.tracks if track.cluster >= 0}
        pending: list[np.ndarray] = []
        for k, own, class_name in seeds:
            if k in held:
                continue
            if k in local_of:
                if overlap[k] < self.params.seed_min_overlap:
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
        if len(indices) < self.params.min_cluster_points:
            return False
        if np.nanmax(clusters.height_above_ground[indices]) < self.params.min_top:
            return False
        xy = points[indices, :2]
        extent = xy.max(axis=0) - xy.min(axis=0)
        if max(extent[0], extent[1]) > self.params.max_footprint:
            return False
        return thickness(xy) >= self.params.min_thickness

    def _near_a_track(self, centroid_odom: np.ndarray) -> bool:
        """A piece of a person already tracked (their cluster split for a scan) starts nothing."""
        return any(
            np.linalg.norm(track.position - centroid_odom[:2]) < 0.75 * self.tracker.gate_distance
            for track in self.tracker.tracks
        )
