"""The robot's ground-truth path: a schedule of stand / drive / turn actions.

Drives and turns follow a trapezoidal velocity profile (constant acceleration,
cruise, constant deceleration), as a wheeled base does. The pose is a closed-form
function of time (vectorised over many times, e.g. one per LiDAR column), so
frames can be generated lazily in any number; with ``repeat`` the schedule runs
again and again (it must end where it started).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Stand", "Drive", "Turn", "RobotPath"]


@dataclass(frozen=True)
class Stand:
    """Stand still for ``duration`` seconds."""

    duration: float


@dataclass(frozen=True)
class Drive:
    """Drive ``distance`` metres straight ahead at up to ``speed`` m/s."""

    distance: float
    speed: float = 0.45
    accel: float = 0.4


@dataclass(frozen=True)
class Turn:
    """Turn on the spot by ``angle`` radians (positive = left) at up to ``rate`` rad/s."""

    angle: float
    rate: float = 0.5
    accel: float = 1.0


def _trapezoid(total: float, vmax: float, accel: float):
    """(duration, accel time, cruise time, peak speed) of a rest-to-rest move of ``total``."""
    total = abs(total)
    if total == 0:
        return 0.0, 0.0, 0.0, 0.0
    if total >= vmax * vmax / accel:
        ramp = vmax / accel
        cruise = (total - vmax * ramp) / vmax
        return 2 * ramp + cruise, ramp, cruise, vmax
    ramp = np.sqrt(total / accel)
    return 2 * ramp, ramp, 0.0, accel * ramp


def _progress(tau: np.ndarray, total: float, ramp: float, cruise: float, peak: float, accel: float) -> np.ndarray:
    """Signed distance covered ``tau`` seconds into a trapezoidal move of ``total``."""
    duration = 2 * ramp + cruise
    tau = np.clip(tau, 0.0, duration)
    covered = np.where(
        tau < ramp,
        0.5 * accel * tau**2,
        np.where(
            tau < ramp + cruise,
            0.5 * accel * ramp**2 + peak * (tau - ramp),
            abs(total) - 0.5 * accel * (duration - tau) ** 2,
        ),
    )
    return np.sign(total) * covered


class RobotPath:
    """The planar pose (x, y, yaw) of the LiDAR over time, from a schedule of actions."""

    def __init__(self, start: tuple[float, float, float], actions, repeat: bool = False):
        self.actions = list(actions)
        self.repeat = repeat
        x, y, yaw = start
        starts, poses, profiles = [], [], []
        time = 0.0
        for action in self.actions:
            starts.append(time)
            poses.append((x, y, yaw))
            if isinstance(action, Stand):
                profile = (action.duration, 0.0, 0.0, 0.0)
            elif isinstance(action, Drive):
                profile = _trapezoid(action.distance, action.speed, action.accel)
                x += action.distance * np.cos(yaw)
                y += action.distance * np.sin(yaw)
            elif isinstance(action, Turn):
                profile = _trapezoid(action.angle, action.rate, action.accel)
                yaw += action.angle
            else:
                raise TypeError(f"unknown robot action {action!r}")
            profiles.append(profile)
            time += profile[0]
        self.duration = time
        self.end_pose = (x, y, yaw)
        self._starts = np.array(starts)
        self._poses = np.array(poses)
        self._profiles = profiles
        if repeat and (
            np.hypot(x - start[0], y - start[1]) > 1e-6 or abs((yaw - start[2] + np.pi) % (2 * np.pi) - np.pi) > 1e-6
        ):
            raise ValueError("a repeating robot path must end where it starts")

    def stand_midpoints(self) -> np.ndarray:
        """The time in the middle of every Stand action (the stop-and-go measuring times)."""
        return np.array(
            [
                start + action.duration / 2
                for start, action in zip(self._starts, self.actions)
                if isinstance(action, Stand)
            ]
        )

    def pose(self, times) -> np.ndarray:
        """M x 3 (x, y, yaw) at ``times`` (scalar or M array, seconds)."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        if self.repeat and self.duration > 0:
            times = np.mod(times, self.duration)
        times = np.clip(times, 0.0, None)
        index = np.clip(np.searchsorted(self._starts, times, side="right") - 1, 0, len(self.actions) - 1)
        result = self._poses[index].copy()
        if not self.repeat:  # after the schedule the robot stays where it ended
            after = times >= self.duration
            result[after] = self.end_pose
            index = np.where(after, -1, index)
        for number, action in enumerate(self.actions):
            rows = np.flatnonzero(index == number)
            if len(rows) == 0 or isinstance(action, Stand):
                continue
            duration, ramp, cruise, peak = self._profiles[number]
            tau = times[rows] - self._starts[number]
            total = action.distance if isinstance(action, Drive) else action.angle
            covered = _progress(tau, total, ramp, cruise, peak, action.accel)
            if isinstance(action, Drive):
                yaw = result[rows, 2]
                result[rows, 0] += covered * np.cos(yaw)
                result[rows, 1] += covered * np.sin(yaw)
            else:
                result[rows, 2] += covered
        return result
