"""Walking paths of people and carts: a polyline walked at constant speed.

A path can be walked once (then the walker stands at its end), back and forth
("pingpong") or round and round ("loop"). Positions are computed from time alone,
so any frame can be generated without replaying the ones before it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["PolylinePath", "PathState"]


@dataclass(frozen=True)
class PathState:
    """Where a walker is at one time: position (x, y), heading (rad), distance walked, speed."""

    xy: np.ndarray
    heading: float
    walked: float
    speed: float


@dataclass(frozen=True)
class PolylinePath:
    """``waypoints`` (K x 2, world) walked at ``speed`` m/s from time ``start_time``.

    ``mode``: "once", "pingpong" or "loop" (loop closes the polyline back to its start).
    ``offset`` (m) starts the walk that far along the path at ``start_time``.
    """

    waypoints: tuple[tuple[float, float], ...]
    speed: float
    start_time: float = 0.0
    mode: str = "once"
    offset: float = 0.0
    _cumulative: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        points = np.asarray(self.waypoints, dtype=np.float64)
        if self.mode == "loop":
            points = np.vstack([points, points[:1]])
        if len(points) < 2:
            raise ValueError("a path needs at least two waypoints")
        object.__setattr__(self, "_points", points)
        lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
        object.__setattr__(self, "_cumulative", np.concatenate([[0.0], np.cumsum(lengths)]))

    @property
    def length(self) -> float:
        return float(self._cumulative[-1])

    def state(self, time: float) -> PathState:
        """Where the walker is at ``time`` (seconds)."""
        walked = max(0.0, (time - self.start_time) * self.speed) + self.offset
        length = self.length
        moving = self.speed > 0 and time >= self.start_time
        direction = 1.0
        if self.mode == "once":
            if walked >= length:
                walked, moving = length, False
            along = walked
        elif self.mode == "pingpong":
            phase = walked % (2 * length)
            along, direction = (phase, 1.0) if phase <= length else (2 * length - phase, -1.0)
        else:  # loop
            along = walked % length
        segment = int(np.clip(np.searchsorted(self._cumulative, along, side="right") - 1, 0, len(self._points) - 2))
        p0, p1 = self._points[segment], self._points[segment + 1]
        seg_len = self._cumulative[segment + 1] - self._cumulative[segment]
        fraction = 0.0 if seg_len == 0 else (along - self._cumulative[segment]) / seg_len
        xy = p0 + fraction * (p1 - p0)
        tangent = (p1 - p0) * direction
        heading = float(np.arctan2(tangent[1], tangent[0]))
        return PathState(xy, heading, float(walked), self.speed if moving else 0.0)
