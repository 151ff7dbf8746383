"""Wheel odometry with drift: a per-metre scale error and a per-metre yaw drift, seeded.

The robot's true motion is integrated in small steps; each step's forward motion
is scaled by ``1 + scale_error`` and its heading change gets ``yaw_drift`` per metre
driven (plus a small random walk), which is how an uncalibrated differential-drive
base drifts: the error grows with distance, not with time, and not while standing.
"""

from __future__ import annotations

import numpy as np

from dynfilter.geometry import yaw_transform

from .robot import RobotPath

__all__ = ["WheelOdometry"]

_STEP = 0.05  # s between integration steps


class WheelOdometry:
    """Integrates a :class:`RobotPath` into a drifting ``T_odom_lidar`` (identity at ``start_time``).

    ``drift`` scales the error: 1.0 gives a scale error of 1-2 % and a yaw drift of
    1-3 degrees per 10 m (sign and size drawn from ``seed``); 0 gives perfect odometry.
    Call :meth:`advance` with increasing times.
    """

    def __init__(self, path: RobotPath, start_time: float, seed: int, drift: float = 1.0):
        rng = np.random.default_rng([seed, 0x0D0])
        sign = rng.choice([-1.0, 1.0], size=2)
        self.scale_error = drift * sign[0] * rng.uniform(0.01, 0.02)
        self.yaw_drift_per_m = drift * sign[1] * np.radians(rng.uniform(1.0, 3.0)) / 10.0
        self.turn_scale_error = drift * rng.uniform(-0.01, 0.01)
        self._walk_sigma = drift * np.radians(0.05)  # rad per sqrt(m)
        self._rng = rng
        self._path = path
        self._time = start_time
        self._true = path.pose(start_time)[0]
        self._estimate = np.zeros(3)  # x, y, yaw in the odometry frame

    def advance(self, time: float) -> np.ndarray:
        """The odometry pose ``T_odom_lidar`` (4 x 4) at ``time`` (>= the previous call's)."""
        if time > self._time:
            steps = max(1, int(np.ceil((time - self._time) / _STEP)))
            times = np.linspace(self._time, time, steps + 1)[1:]
            truth = self._path.pose(times)
            previous = np.vstack([self._true, truth[:-1]])
            # The true motion of each step in the robot's own frame.
            delta = truth[:, :2] - previous[:, :2]
            cos, sin = np.cos(previous[:, 2]), np.sin(previous[:, 2])
            forward = cos * delta[:, 0] + sin * delta[:, 1]
            lateral = -sin * delta[:, 0] + cos * delta[:, 1]
            turned = (truth[:, 2] - previous[:, 2] + np.pi) % (2 * np.pi) - np.pi
            distance = np.abs(forward)
            noise = self._rng.standard_normal(steps) * self._walk_sigma * np.sqrt(distance)
            forward = forward * (1.0 + self.scale_error)
            turned = turned * (1.0 + self.turn_scale_error) + self.yaw_drift_per_m * distance + noise
            x, y, yaw = self._estimate
            for step in range(steps):
                mid = yaw + turned[step] / 2
                x += forward[step] * np.cos(mid) - lateral[step] * np.sin(mid)
                y += forward[step] * np.sin(mid) + lateral[step] * np.cos(mid)
                yaw += turned[step]
            self._estimate = np.array([x, y, yaw])
            self._true = truth[-1]
            self._time = time
        return yaw_transform(*self._estimate)
