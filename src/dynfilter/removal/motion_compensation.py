"""Compensating the time between a camera image and the LiDAR scan.

A camera and the LiDAR are not triggered together: with an offset ``dt = t_lidar -
t_camera`` the camera-derived object is where it *was*, the LiDAR shows where it
*is*. Two motions happen in ``dt``:

* **the robot's** (ego-motion): from wheel odometry of consecutive frames at
  constant velocity, :class:`OdometryEgoMotion` gives the LiDAR's pose at the camera's
  time, so the camera is related to the scan through ``T_camera_lidar @
  T_lidar(t_cam)_lidar(t_lidar)`` instead of the bare extrinsic (exact for static
  points, whatever the robot does);
* **the object's**: :class:`ObjectTracker` follows each removed object's LiDAR
  centroid from frame to frame (in the odometry frame, associated by nearest
  centroid within a gate) and estimates its velocity ``v``; the camera-derived
  object is then moved by ``v * dt`` before it is matched to the scan.

Without odometry the LiDAR frame stands in for the odometry frame (correct for a
robot standing still; a moving robot then shows up in the objects' velocities,
which is still the right displacement to first order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import invert
from ..types import CameraTrackRecord, Frame

__all__ = ["OdometryEgoMotion", "CameraTrack", "ObjectTracker", "scaled_motion"]


def scaled_motion(T_prev_curr: np.ndarray, fraction: float) -> np.ndarray:
    """The motion ``T_prev_curr`` scaled to ``fraction`` of it (constant twist; rotation-vector scaling)."""
    scaled = np.eye(4)
    scaled[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(T_prev_curr[:3, :3]).as_rotvec() * fraction).as_matrix()
    scaled[:3, 3] = T_prev_curr[:3, 3] * fraction
    return scaled


class OdometryEgoMotion:
    """The robot's motion around the current frame, from the odometry of the previous one."""

    def __init__(self, max_gap: float = 1.0):
        self.max_gap = max_gap
        self._previous: tuple[float, np.ndarray] | None = None
        self._twist: tuple[np.ndarray, float] | None = None  # (T_prev_curr, seconds)
        self.odometry: np.ndarray | None = None

    def update(self, frame: Frame) -> None:
        """Call once per frame, in order, before :meth:`T_now_then`."""
        self._twist = None
        self.odometry = None if frame.odometry is None else np.asarray(frame.odometry, dtype=np.float64)
        if self.odometry is not None and self._previous is not None:
            t_prev, T_odom_prev = self._previous
            gap = frame.timestamp - t_prev
            if 0 < gap <= self.max_gap:
                self._twist = (invert(T_odom_prev) @ self.odometry, gap)
        self._previous = None if self.odometry is None else (frame.timestamp, self.odometry)

    def T_now_then(self, dt: float) -> np.ndarray:
        """The LiDAR's pose at ``t_frame + dt`` in the current LiDAR frame (``T_lidar(t)_lidar(t + dt)``).

        Constant velocity over the last frame interval; identity when the motion is
        unknown (first frame, no odometry, a gap longer than ``max_gap``).
        """
        if self._twist is None or dt == 0:
            return np.eye(4)
        T_prev_curr, gap = self._twist
        return scaled_motion(T_prev_curr, dt / gap)


@dataclass
class CameraTrack:
    """One object the camera strategy removed, followed: its last position (odometry frame, x/y),
    time and velocity (not a :class:`~.lidar_tracks.LidarTrack`: nearest-centroid, for motion
    compensation only)."""

    track_id: int
    class_name: str
    position: np.ndarray
    time: float
    velocity: np.ndarray
    hits: int = 1

    def predicted(self, time: float) -> np.ndarray:
        return self.position + self.velocity * (time - self.time)


class ObjectTracker:
    """Nearest-centroid tracks of removed objects, for their velocities.

    ``gate`` (m) is how far a centroid may be from a track's predicted position
    to continue it; velocities are smoothed exponentially (``smoothing`` = weight
    of the new measurement) and clipped to ``max_speed``; a track unseen for
    ``max_age`` seconds is dropped. Velocities are horizontal (people and carts
    move on the floor).
    """

    def __init__(self, *, gate: float, max_speed: float, max_age: float = 1.0, smoothing: float = 0.6):
        self.gate, self.max_speed, self.max_age, self.smoothing = gate, max_speed, max_age, smoothing
        self.tracks: list[CameraTrack] = []
        self._next_id = 1

    def velocity_near(self, class_name: str, position: np.ndarray, time: float) -> np.ndarray:
        """The velocity of the track nearest to ``position`` (x/y, odometry frame) at ``time``; zero if none."""
        best, best_distance = None, self.gate
        for track in self.tracks:
            if track.class_name != class_name or track.hits < 2:
                continue
            distance = float(np.linalg.norm(track.predicted(time) - position[:2]))
            if distance < best_distance:
                best, best_distance = track, distance
        return np.zeros(2) if best is None else best.velocity.copy()

    def update(self, time: float, observations: list[tuple[str, np.ndarray]]) -> None:
        """Continue or start tracks with this frame's object centroids (class, x/y in the odometry frame)."""
        self.tracks = [t for t in self.tracks if time - t.time <= self.max_age]
        pairs = []
        for o, (class_name, position) in enumerate(observations):
            for k, track in enumerate(self.tracks):
                if track.class_name == class_name and time > track.time:
                    distance = float(np.linalg.norm(track.predicted(time) - position[:2]))
                    if distance < self.gate:
                        pairs.append((distance, o, k))
        used_obs, used_tracks = set(), set()
        for _, o, k in sorted(pairs):
            if o in used_obs or k in used_tracks:
                continue
            used_obs.add(o)
            used_tracks.add(k)
            track, position = self.tracks[k], observations[o][1][:2]
            measured = (position - track.position) / (time - track.time)
            speed = float(np.linalg.norm(measured))
            if speed > self.max_speed:
                measured *= self.max_speed / speed
            weight = 1.0 if track.hits == 1 else self.smoothing
            track.velocity = weight * measured + (1.0 - weight) * track.velocity
            track.position, track.time = np.array(position, dtype=np.float64), time
            track.hits += 1
        for o, (class_name, position) in enumerate(observations):
            if o not in used_obs:
                self.tracks.append(
                    CameraTrack(self._next_id, class_name, np.array(position[:2], dtype=np.float64), time, np.zeros(2))
                )
                self._next_id += 1

    def records(self) -> list[CameraTrackRecord]:
        """What observers see of the tracks (:class:`~dynfilter.types.CameraTrackRecord`)."""
        return [CameraTrackRecord(t.track_id, t.class_name, t.position.copy(), t.velocity.copy()) for t in self.tracks]

    def reset(self) -> None:
        self.tracks = []
