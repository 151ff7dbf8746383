"""Wheel odometry with drift: a per-metre scale error and a per-metre yaw drift, seeded.

The robot's true motion is integrated in small steps; each step's forward motion
is scaled by ``1 + scale_error`` and its heading change gets ``yaw_drift`` per metre
driven (plus a small random walk), which is how an uncalibrated differential-drive
base drifts: the error grows with distance, not with time, and not while standing.
"""

from __future__ import annotations

import numpy as np

from dynfilter.api import yaw_transform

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
        self._start = start_time
        self._step = 0  # integrated up to the grid time start + step * _STEP
        self._true = path.pose(start_time)[0]
        self._estimate = np.zeros(3)  # x, y, yaw in the odometry frame

    def advance(self, time: float) -> np.ndarray:
        """The odometry pose ``T_odom_lidar`` (4 x 4) at ``time`` (not before the previous call's grid step).

        Integration runs on a fixed time grid, so the result depends only on ``time``,
        not on which times were asked for before (frame(i) equals the i-th of frames()).
        """
        target = int(np.floor((time - self._start) / _STEP + 1e-9))
        if target > self._step:
            times = self._start + np.arange(self._step + 1, target + 1) * _STEP
            truth = self._path.pose(times)
            noise = self._rng.standard_normal(len(times))
            self._estimate = self._integrate(self._estimate, self._true, truth, noise)
            self._true = truth[-1]
            self._step = target
        grid_time = self._start + self._step * _STEP
        if time - grid_time > 1e-12:  # the part-step to `time`, without committing it
            estimate = self._integrate(self._estimate, self._true, self._path.pose(time), np.zeros(1))
        else:
            estimate = self._estimate
        return yaw_transform(*estimate)

    def _integrate(self, estimate: np.ndarray, start: np.ndarray, truth: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Dead-reckon the true poses ``truth`` (M x 3, after ``start``) with the odometry errors."""
        previous = np.vstack([start, truth[:-1]])
        # The true motion of each step in the robot's own frame.
        delta = truth[:, :2] - previous[:, :2]
        cos, sin = np.cos(previous[:, 2]), np.sin(previous[:, 2])
        forward = cos * delta[:, 0] + sin * delta[:, 1]
        lateral = -sin * delta[:, 0] + cos * delta[:, 1]
        turned = (truth[:, 2] - previous[:, 2] + np.pi) % (2 * np.pi) - np.pi
        distance = np.abs(forward)
        forward = forward * (1.0 + self.scale_error)
        turned = (
            turned * (1.0 + self.turn_scale_error)
            + self.yaw_drift_per_m * distance
            + noise * self._walk_sigma * np.sqrt(distance)
        )
        x, y, yaw = estimate
        for step in range(len(truth)):
            mid = yaw + turned[step] / 2
            x += forward[step] * np.cos(mid) - lateral[step] * np.sin(mid)
            y += forward[step] * np.sin(mid) + lateral[step] * np.cos(mid)
            yaw += turned[step]
        return np.array([x, y, yaw])
