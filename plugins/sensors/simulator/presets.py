"""The simulated scenarios: corridor, robot schedule, people, frame timing.

``experiment-1`` and ``experiment-2`` follow §5.1 of the paper: the robot drives
~10 s at ~0.45 m/s, stands ~5 s and measures one frame per stop (7 stops);
four people stand in the camera's view along the corridor (Exp. I), or three
stand and one walks ahead of the robot along the corridor (Exp. II). The others
are 10 Hz continuous drives for longer and harder runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .paths import PolylinePath
from .robot import Drive, RobotPath, Stand, Turn
from .scene import CorridorLayout, l_corridor, straight_corridor

__all__ = ["PersonSpec", "Preset", "PRESETS", "preset_names"]

LIDAR_HEIGHT = 0.95  # m above the floor


@dataclass(frozen=True)
class PersonSpec:
    """A person standing at ``pose`` (x, y, heading) or walking along ``path``."""

    pose: tuple[float, float, float] | None = None
    path: PolylinePath | None = None


@dataclass(frozen=True)
class Preset:
    """One scenario. ``frame_times`` are the LiDAR timestamps (``mode`` "stop-and-go" or
    "continuous" at ``rate_hz``); ``cart_paths(n)`` gives the paths of ``n`` carts."""

    name: str
    description: str
    layout: Callable[[], CorridorLayout]
    robot: RobotPath
    mode: str
    default_frames: int
    people: tuple[PersonSpec, ...]
    cart_lane: tuple[tuple[float, float], ...] = ((2.0, -0.5), (30.0, -0.5))
    rate_hz: float = 10.0
    start_time: float = 1.0
    unbounded: bool = False  # the schedule repeats: any number of frames

    def frame_time(self, index: int) -> float:
        """The LiDAR timestamp of frame ``index``."""
        if self.mode == "stop-and-go":
            stops = self.robot.stand_midpoints()
            return float(stops[index])
        return self.start_time + index / self.rate_hz

    def max_frames(self) -> int | None:
        """How many frames the scenario has at most (None: unbounded)."""
        if self.mode == "stop-and-go":
            return len(self.robot.stand_midpoints())
        return None

    def cart_paths(self, count: int) -> list[PolylinePath]:
        """``count`` carts pushed back and forth along the cart lane, staggered."""
        lane = self.cart_lane
        length = float(np.sum(np.linalg.norm(np.diff(np.asarray(lane), axis=0), axis=1)))
        return [
            PolylinePath(
                lane, speed=0.6 + 0.1 * (i % 3), mode="pingpong", offset=(i + 0.5) * 2 * length / max(count, 1)
            )
            for i in range(count)
        ]


def _stop_and_go(stops: int, distance: float = 4.5, speed: float = 0.45, stand: float = 5.0) -> RobotPath:
    actions = [Stand(stand)]
    for _ in range(stops - 1):
        actions += [Drive(distance, speed), Stand(stand)]
    return RobotPath((0.0, 0.0, 0.0), actions)


def _experiment_1() -> Preset:
    people = (
        PersonSpec(pose=(5.5, 0.80, np.pi)),
        PersonSpec(pose=(11.0, -0.80, np.pi * 0.75)),
        PersonSpec(pose=(16.5, 0.75, -np.pi * 0.6)),
        PersonSpec(pose=(22.5, -0.80, np.pi)),
    )
    return Preset(
        "experiment-1",
        "paper Exp. I: four people standing, stop-and-go, 7 frames",
        straight_corridor,
        _stop_and_go(7),
        "stop-and-go",
        7,
        people,
    )


def _experiment_2_people(walker_speed: float) -> tuple[PersonSpec, ...]:
    walker = PolylinePath(((4.0, 0.30), (33.0, 0.30)), speed=walker_speed, mode="once")
    return (
        PersonSpec(pose=(7.0, -0.80, np.pi)),
        PersonSpec(pose=(14.5, 0.80, -np.pi * 0.7)),
        PersonSpec(pose=(21.5, -0.75, np.pi * 0.8)),
        PersonSpec(path=walker),
    )


def _experiment_2() -> Preset:
    return Preset(
        "experiment-2",
        "paper Exp. II: three standing, one walking ahead, stop-and-go, 7 frames",
        straight_corridor,
        _stop_and_go(7),
        "stop-and-go",
        7,
        _experiment_2_people(0.30),
    )


def _continuous() -> Preset:
    robot = RobotPath((0.0, 0.0, 0.0), [Stand(1.0), Drive(27.0, 0.45), Stand(2.0)])
    return Preset(
        "continuous",
        "10 Hz continuous drive past the people of experiment-2",
        straight_corridor,
        robot,
        "continuous",
        400,
        _experiment_2_people(0.55),
    )


def _walkers() -> Preset:
    robot = RobotPath((0.0, 0.0, 0.0), [Stand(1.0), Drive(16.0, 0.5), Stand(3.0)])
    people = (
        PersonSpec(pose=(4.0, 0.85, -np.pi / 2)),
        PersonSpec(pose=(8.5, -0.85, np.pi / 2)),
        PersonSpec(pose=(13.0, 0.80, np.pi)),
        # overtakes the robot on its right
        PersonSpec(path=PolylinePath(((-3.0, -0.55), (33.0, -0.55)), 1.2, start_time=0.5)),
        # comes towards the robot on its left and ends up behind it
        PersonSpec(path=PolylinePath(((30.0, 0.55), (-3.5, 0.55)), 1.1)),
        # follows the robot a few metres behind (and stops short of where the robot stops)
        PersonSpec(path=PolylinePath(((-3.0, 0.15), (14.5, 0.15)), 0.5, start_time=1.2)),
    )
    return Preset(
        "walkers",
        "10 Hz drive past standing people with walkers overtaking, meeting and following",
        straight_corridor,
        robot,
        "continuous",
        300,
        people,
    )


def _l_corridor() -> Preset:
    robot = RobotPath(
        (12.0, 0.0, 0.0), [Stand(1.0), Drive(12.0, 0.5), Turn(np.pi / 2, 0.5), Drive(11.0, 0.5), Stand(2.0)]
    )
    people = (
        PersonSpec(pose=(18.0, 0.85, np.pi)),
        PersonSpec(pose=(24.8, 6.0, -np.pi / 2)),
        PersonSpec(pose=(23.2, 11.0, 0.0)),
        PersonSpec(path=PolylinePath(((24.6, 17.0), (24.6, -0.6), (5.0, -0.6)), 1.0)),
        PersonSpec(path=PolylinePath(((14.0, 0.5), (23.4, 0.5), (23.4, 19.0)), 0.8, start_time=2.0)),
    )
    return Preset(
        "l-corridor",
        "10 Hz drive round a 90-degree corner of an L-shaped corridor, with walkers",
        l_corridor,
        robot,
        "continuous",
        500,
        people,
        cart_lane=((14.0, -0.5), (24.5, -0.5), (24.5, 18.0)),
        start_time=1.0,
    )


def _long() -> Preset:
    robot = RobotPath(
        (0.0, 0.0, 0.0),
        [Stand(1.0), Drive(26.0, 0.5), Turn(np.pi, 0.5), Drive(26.0, 0.5), Turn(np.pi, 0.5)],
        repeat=True,
    )
    people = (
        PersonSpec(pose=(6.0, 0.85, np.pi)),
        PersonSpec(pose=(13.0, -0.85, 0.0)),
        PersonSpec(pose=(20.0, 0.85, -np.pi / 2)),
        PersonSpec(path=PolylinePath(((-2.0, -0.6), (31.0, -0.6)), 1.0, mode="pingpong")),
        PersonSpec(path=PolylinePath(((31.0, 0.6), (-2.0, 0.6)), 0.8, mode="pingpong", offset=10.0)),
        PersonSpec(path=PolylinePath(((3.0, -0.55), (28.0, -0.55)), 1.3, mode="pingpong", offset=30.0)),
    )
    return Preset(
        "long",
        "back and forth along the corridor for as long as wanted (frames=10000 works)",
        straight_corridor,
        robot,
        "continuous",
        600,
        people,
        unbounded=True,
    )


PRESETS: dict[str, Callable[[], Preset]] = {
    "experiment-1": _experiment_1,
    "experiment-2": _experiment_2,
    "continuous": _continuous,
    "walkers": _walkers,
    "l-corridor": _l_corridor,
    "long": _long,
}


def preset_names() -> tuple[str, ...]:
    return tuple(PRESETS)
