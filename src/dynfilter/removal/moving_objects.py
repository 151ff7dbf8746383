"""Moving clusters no camera saw: people walking beside or behind the robot.

:class:`MovingObjectFilter` runs after the camera strategy (and the tracker) and
removes person-sized LiDAR clusters that *move*, whether or not a detector ever
saw them. Two independent pieces of evidence must agree, so that parked, static
things (a cabinet, a pillar, a person standing still) are never removed:

* **Motion of the cluster.** Every person-sized cluster is tracked
  (:class:`~.lidar_tracks.ClusterTracker`: constant-velocity Kalman filter in the
  odometry frame, Hungarian association); a track counts as moving once it has
  been followed for ``min_track_scans`` scans, has moved at least
  ``min_displacement`` from where it started and its speed is between
  ``min_speed`` and ``max_speed``. A static object's centroid wanders a little as
  the robot's viewpoint changes, never by half a metre in a consistent direction.
* **Points in free space.** The previous scan is kept as a range image
  (azimuth x ring -- or elevation -- bins, nearest return per bin, then a 3 x 3
  minimum filter so that only bins whose whole neighbourhood was seen farther
  count). A point of the current scan, moved into the previous scan's frame by the
  odometry increment, lies in free space when the previous scan saw *past* it there
  (by ``free_margin`` plus 2 % of the range). A walking person keeps putting points
  where the scan before saw floor or wall behind; a static object never does. A
  track needs ``min_free_scans`` scans with at least ``min_free_fraction`` of its
  cluster in free space. Wall fragments that slide along a wall with the robot (far
  rings at grazing angles) do move in the odometry frame -- and fail this test.

A person *following* the robot only ever shows surfaces moving away from it, so
never enters free space; a long, straight, solid track is enough there:
``sustained_scans`` scans, ``sustained_displacement`` metres net (at least 80 % of
the farthest it got from its start) and ``sustained_points`` points -- the wall
fragments above are small.

A moving track stays flagged while its speed is above half of ``min_speed``
(hysteresis); a walker who stops is static in the scene again.
``RemovalResult.moving_clusters`` lists the flagged tracks like the tracker's
``RemovalResult.tracks`` (:class:`~dynfilter.types.TrackRecord`, with ``free_fraction``).
Ego-motion is ``frame.odometry``; without it the filter does nothing
(``require_odometry``), or -- if asked -- uses the tracker's scan-to-scan
alignment (:class:`~.ego_motion.ScanEgoMotion`), which in a corridor is weak along it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import invert, transform_points
from ..providers import option
from ..types import Frame, RemovalResult
from .ego_motion import ScanEgoMotion
from .lidar_clusters import ClusterParams, ScanClusters, cluster_scan
from .lidar_tracks import ClusterTracker, merge_removed, track_record
from .person_shape import PersonSizeParams, person_sized

__all__ = ["MovingParams", "MovingObjectFilter", "RangeImage"]


@dataclass(frozen=True)
class _MovingOwnParams:
    """The filter's own options (first in ``[removal.moving]``; see :class:`MovingParams`)."""

    enabled: bool = option(False, "remove person-sized clusters that move, also ones no camera saw")
    min_speed: float = option(0.3, "slower tracks are not moving, m/s", min=0.0)
    max_speed: float = option(3.0, "faster tracks are not people (association errors), m/s", min=0.0)
    min_displacement: float = option(0.5, "a track must have moved this far from where it started, m", min=0.0)
    min_track_scans: int = option(3, "a track must have been followed for this many scans", min=1)
    min_free_fraction: float = option(
        0.08,
        "fraction of a cluster's points in the previous scan's free space that counts as evidence",
        min=0.0,
        max=1.0,
    )
    min_free_scans: int = option(2, "scans with free-space evidence a track needs before it counts as moving", min=0)
    sustained_scans: int = option(
        10,
        "without free-space evidence (a person following the robot), a track must have been followed "
        "for this many scans ...",
        min=1,
    )
    sustained_displacement: float = option(0.8, "... and have moved this far, m", min=0.0)
    sustained_points: int = option(30, "... with at least this many points in its cluster", min=1)
    require_odometry: bool = option(
        True,
        "without wheel odometry do nothing (true) or align scans instead (false: in a corridor the "
        "alignment is weak along it, and walls start to look like walkers)",
    )
    free_margin: float = option(0.3, "a point is in free space if the previous scan saw this much past it, m", min=0.0)
    azimuth_resolution: float = option(0.4, "azimuth bin of the previous scan's range image, degrees", min=0.05)
    elevation_resolution: float = option(1.0, "elevation bin of the previous scan's range image, degrees", min=0.05)
    gate_distance: float = option(
        0.8, "a cluster farther than this from a track's predicted position is not its object, m", min=0.01
    )
    size_gate: float = option(
        0.6, "a cluster whose footprint differs from the track's by more than this is not its object, m", min=0.0
    )
    max_missed: int = option(5, "a track is dropped after this many scans without a cluster", min=0)
    process_noise: float = option(1.5, "acceleration noise of the constant-velocity model (std), m/s^2", min=0.0)
    measurement_noise: float = option(0.12, "noise of a cluster's centroid (std), m", min=0.001)


@dataclass(frozen=True)
class MovingParams(ClusterParams, PersonSizeParams, _MovingOwnParams):
    """Options of :class:`MovingObjectFilter` (config table ``[removal.moving]``): its own, then
    which clusters can be a person (:class:`~.person_shape.PersonSizeParams`), then the
    clustering (:class:`~.lidar_clusters.ClusterParams`), in that order."""


class RangeImage:
    """A scan as a spherical range image: nearest range per (elevation, azimuth) bin.

    Rows are the laser rings when the scan has them (``rings``), otherwise elevation
    bins of ``elevation_resolution`` degrees over the elevations the scan covers.
    ``free(points)`` tells, for points in this scan's LiDAR frame, whether this scan
    saw past them -- conservatively: the nearest return of the 3 x 3 bin neighbourhood
    must be farther than the point by the margin; bins without a return (and
    elevations the scan does not cover) are unknown, not free.
    """

    def __init__(
        self,
        points: np.ndarray,
        azimuth_resolution: float,
        elevation_resolution: float,
        rings: np.ndarray | None = None,
    ):
        self.azimuth_step = np.float32(np.radians(azimuth_resolution))
        self.elevation_step = np.float32(np.radians(elevation_resolution))
        self.columns = int(np.ceil(2 * np.pi / self.azimuth_step))
        self.by_ring = rings is not None and len(rings) == len(points)
        self.lowest, self.rows = np.float32(0.0), 0
        self.nearest = np.full(0, np.inf, dtype=np.float32)
        if len(points) == 0:
            return
        column, ranges = self._column_range(points)
        if self.by_ring:
            row = rings.astype(np.int64)
        else:
            elevation = self._elevation(points)
            self.lowest = np.float32(elevation.min())
            row = ((elevation - self.lowest) / self.elevation_step).astype(np.int64)
        self.rows = int(row.max()) + 1
        image = np.full(self.rows * self.columns, np.inf, dtype=np.float32)
        np.minimum.at(image, row * self.columns + column, ranges)
        self.nearest = _minimum_3x3(image.reshape(self.rows, self.columns)).ravel()

    def _column_range(self, points: np.ndarray):
        x, y, z = (np.asarray(points[:, axis], dtype=np.float32) for axis in range(3))
        ranges = np.sqrt(x * x + y * y + z * z)
        column = ((np.arctan2(y, x) + np.float32(np.pi)) / self.azimuth_step).astype(np.int64) % self.columns
        return column, ranges

    @staticmethod
    def _elevation(points: np.ndarray) -> np.ndarray:
        x, y, z = (np.asarray(points[:, axis], dtype=np.float32) for axis in range(3))
        return np.arctan2(z, np.sqrt(x * x + y * y))

    def free(self, points: np.ndarray, margin: float, rings: np.ndarray | None = None) -> np.ndarray:
        """N bool: this scan saw past each point (it lies in what was free space).

        ``rings`` (the points' laser rings) is needed when the image was built by ring.
        """
        if self.rows == 0 or len(points) == 0:
            return np.zeros(len(points), dtype=bool)
        column, ranges = self._column_range(points)
        if self.by_ring:
            if rings is None:
                raise ValueError("this range image is indexed by ring: pass the points' rings")
            row = rings.astype(np.int64)
        else:
            row = np.floor((self._elevation(points) - self.lowest) / self.elevation_step).astype(np.int64)
        inside = (row >= 0) & (row < self.rows)
        seen = np.full(len(points), np.inf, dtype=np.float32)
        seen[inside] = self.nearest[row[inside] * self.columns + column[inside]]
        return np.isfinite(seen) & (seen > ranges * np.float32(1.02) + np.float32(margin))


def _minimum_3x3(image: np.ndarray) -> np.ndarray:
    """3 x 3 minimum filter, wrapping around in azimuth (columns), clamped in elevation (rows)."""
    across = np.minimum(np.minimum(image, np.roll(image, 1, axis=1)), np.roll(image, -1, axis=1))
    result = across.copy()
    result[1:] = np.minimum(result[1:], across[:-1])
    result[:-1] = np.minimum(result[:-1], across[1:])
    return result


class MovingObjectFilter:
    """Remove person-sized clusters that move (free-space evidence and consistent motion).

    ``update(frame, result)`` returns a new :class:`~dynfilter.types.RemovalResult`
    whose ``removed`` adds the points of every moving cluster; its ``moving_clusters``
    lists them (:class:`~dynfilter.types.TrackRecord`: class_name "moving", current LiDAR
    frame, seeded_by_camera False, with free_fraction); the rest of ``result`` is carried over.
    Options: :class:`MovingParams` (``enabled`` is the stage's switch).
    """

    def __init__(self, params: MovingParams | None = None):
        self.params = params = params or MovingParams()
        self.clustering = ClusterParams.of(params)
        # Association must not clamp speeds: a fast "track" is an association error, not a walker.
        self.tracker = ClusterTracker.of(params, max_speed=0.0)
        self.ego_motion = ScanEgoMotion()
        self._previous_image: RangeImage | None = None
        self._previous_pose: np.ndarray | None = None
        self._last_time: float | None = None

    @property
    def tracks(self):
        return self.tracker.tracks

    def get_state(self) -> dict:
        """Everything carried between scans (picklable), for a resumed run to continue exactly."""
        return dict(self.__dict__)

    def set_state(self, state: dict) -> None:
        self.__dict__.update(state)

    def update(self, frame: Frame, result: RemovalResult) -> RemovalResult:
        """Extend ``result`` with the points of every moving person-sized cluster."""
        if frame.odometry is None and self.params.require_odometry:
            # Telling a walker from a wall needs the robot's own motion to a few centimetres.
            return replace(
                result,
                removed=np.asarray(result.removed, dtype=np.int64).copy(),
                per_detection=dict(result.per_detection),
                moving_clusters=[],
            )
        clusters = cluster_scan(frame.points, self.clustering)
        T_odom_lidar = self.ego_motion.pose(frame, clusters)
        dt = 0.1 if self._last_time is None else float(np.clip(frame.timestamp - self._last_time, 1e-3, 2.0))
        self._last_time = frame.timestamp

        candidates = person_sized(clusters, frame.points, self.params)
        centroids = transform_points(T_odom_lidar, clusters.centroid[candidates]).astype(np.float64)
        extents = clusters.extent[candidates]
        free_fraction = self._free_fractions(frame, clusters, candidates, T_odom_lidar)

        self.tracker.predict(dt)
        matches = self.tracker.associate(centroids, clusters.footprint[candidates])
        self.tracker.apply(matches, centroids, extents)
        matched = set(matches.values())
        for local in range(len(candidates)):
            if local not in matched:
                track = self.tracker.start(centroids[local], extents[local], local, class_name="moving")
                track.flags.update(free_scans=0, moving=False)

        flagged = []
        for track in self.tracker.tracks:
            if track.cluster < 0:
                continue
            fraction = float(free_fraction[track.cluster])
            track.flags["free_fraction"] = fraction
            track.flags["points"] = int(clusters.counts[candidates[track.cluster]])
            if fraction >= self.params.min_free_fraction:
                track.flags["free_scans"] = track.flags.get("free_scans", 0) + 1
            speed = float(np.hypot(*track.velocity))
            if track.flags.get("moving"):
                # Hysteresis: a walker slowing down stays flagged; one who stopped is static again.
                track.flags["moving"] = speed >= 0.5 * self.params.min_speed
            else:
                track.flags["moving"] = self._is_moving(track, speed)
            if track.flags["moving"]:
                flagged.append(track)

        self.tracker.drop_lost(T_odom_lidar[:2, 3])
        for track in self.tracker.tracks:
            if track.cluster >= 0:
                track.cluster = int(candidates[track.cluster])
        flagged = [track for track in flagged if track in self.tracker.tracks]
        for track in flagged:
            track.points = clusters.members(track.cluster)
        removed = merge_removed(result.removed, *(track.points for track in flagged))
        T_lidar_odom = invert(T_odom_lidar)
        records = [track_record(track, T_lidar_odom, track.flags.get("free_fraction", 0.0)) for track in flagged]

        self._previous_image = RangeImage(
            frame.points, self.params.azimuth_resolution, self.params.elevation_resolution, frame.ring
        )
        self._previous_pose = T_odom_lidar
        return replace(result, removed=removed, per_detection=dict(result.per_detection), moving_clusters=records)

    def _is_moving(self, track, speed: float) -> bool:
        """Moving at walking speed, consistently, with free-space evidence -- or for long without it."""
        if not self.params.min_speed <= speed <= self.params.max_speed:
            return False
        net = float(np.linalg.norm(track.position - track.first_position))
        if (
            track.hits >= self.params.min_track_scans
            and track.max_displacement >= self.params.min_displacement
            and track.flags.get("free_scans", 0) >= self.params.min_free_scans
        ):
            return True
        # A person following the robot never enters space the scan before saw free: only a long,
        # straight, solid track counts then (wall pieces sliding with the robot are small).
        return (
            track.hits >= self.params.sustained_scans
            and net >= self.params.sustained_displacement
            and net >= 0.8 * track.max_displacement
            and track.flags.get("points", 0) >= self.params.sustained_points
        )

    def _free_fractions(
        self, frame: Frame, clusters: ScanClusters, candidates: np.ndarray, T_odom_lidar: np.ndarray
    ) -> np.ndarray:
        """Per candidate cluster: the fraction of its points in the previous scan's free space."""
        fractions = np.zeros(len(candidates))
        if self._previous_image is None or len(candidates) == 0:
            return fractions
        if self._previous_image.by_ring and frame.ring is None:
            return fractions
        local_of_cluster = np.full(len(clusters), -1, dtype=np.int64)
        local_of_cluster[candidates] = np.arange(len(candidates))
        local = local_of_cluster[np.maximum(clusters.labels, 0)]
        local[clusters.labels < 0] = -1
        members = np.flatnonzero(local >= 0)
        T_previous_current = invert(self._previous_pose) @ T_odom_lidar
        moved = transform_points(T_previous_current, frame.points[members])
        rings = frame.ring[members] if self._previous_image.by_ring else None
        free = self._previous_image.free(moved, self.params.free_margin, rings)
        total = np.bincount(local[members], minlength=len(candidates))
        in_free_space = np.bincount(local[members], free.astype(np.float64), minlength=len(candidates))
        return in_free_space / np.maximum(total, 1)
