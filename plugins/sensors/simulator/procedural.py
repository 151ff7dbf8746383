"""Held-out worlds: seeded procedural indoor scenes unlike the hand-made presets.

``procedural_preset(seed)`` builds one world. ``seed % 4`` picks its kind (so any four
consecutive seeds hold one of each), the rest is drawn from the seed:

``straight``    a long straight corridor (30-60 m)
``l-junction``  an L-shaped corridor, the robot turns left or right at the corner
``t-junction``  a T junction, the robot turns into the branch or drives past it
``hall``        a corridor into a large hall with free-standing pillars, the robot crosses and turns

Every world: width 2.2-6 m, ceiling 2.4-4 m; door recesses at one regular pitch per world
(repetitive, as in an office block); pillars and cabinets at irregular spacing; a
featureless stretch of 8-14 m (no doors, no features on either wall) on a long leg;
often glass fronts (see :mod:`.glass`: the LiDAR loses most returns through them);
2-5 walkers (oncoming, overtaking, following, back and forth) and 3-7 standing people;
a robot at 0.3-1.0 m/s, sometimes stopping on the way. The robot drives the corridors'
centre line and turns on the spot at junctions; the schedule lasts at least 35 s, so a
world has at least 350 frames at 10 Hz. The layout, people and robot use the same VLP-16,
RGB-D camera and wheel-odometry models as the presets (the sensor ``simulated-world``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .glass import ExtendedScene, GlassPane, GlassVlp16
from .paths import PolylinePath
from .presets import PersonSpec, Preset
from .robot import Drive, RobotPath, Stand, Turn
from .scene import WALL_THICKNESS, Box, CorridorLayout, Feature, WallRun

__all__ = ["KINDS", "WorldSpec", "ProceduralPreset", "procedural_preset"]

KINDS = ("straight", "l-junction", "t-junction", "hall")
T = WALL_THICKNESS
ROOM_DEPTH = (2.0, 3.5)  # m, the rooms behind glass fronts
# Glass rooms stay this far from openings and wall ends, so that no two rooms (or a room
# and a corridor) overlap.
ROOM_MARGIN = T + ROOM_DEPTH[1] + 0.5


@dataclass(frozen=True)
class WorldSpec:
    """What was drawn for one world (for tests, the benchmark's tables and the docs)."""

    seed: int
    kind: str
    width_m: float
    height_m: float
    speed_mps: float
    walkers: int
    standers: int
    glass_panes: int
    glass_dropout: float
    featureless_m: float
    route_m: float


@dataclass(frozen=True)
class ProceduralPreset(Preset):
    """A :class:`~.presets.Preset` with its own static scene (extra solids) and glass-aware LiDAR."""

    spec: WorldSpec | None = None
    extra_solids: tuple[Box, ...] = ()
    panes: tuple[GlassPane, ...] = ()
    built_scene: ExtendedScene | None = field(default=None, compare=False, repr=False)

    def scene(self) -> ExtendedScene:
        return self.built_scene

    def lidar(self, noise_m: float) -> GlassVlp16:
        return GlassVlp16(self.panes, self.spec.glass_dropout, noise_m=noise_m)


def _span(axis: int, along, across, z, material: str) -> Box:
    """A box by its extent along a wall's axis (0: x, 1: y), across it and in z."""
    a0, a1 = sorted(along)
    c0, c1 = sorted(across)
    if axis == 0:
        return Box((a0, c0, z[0]), (a1, c1, z[1]), material)
    return Box((c0, a0, z[0]), (c1, a1, z[1]), material)


def _subtract(interval, holes) -> list[tuple[float, float]]:
    """``interval`` minus the ``holes`` (intervals), as sorted pieces."""
    pieces = [tuple(interval)]
    for h0, h1 in holes:
        pieces = [p for lo, hi in pieces for p in ((lo, min(hi, h0)), (max(lo, h1), hi)) if p[1] - p[0] > 1e-9]
    return sorted(pieces)


def _overlaps(lo: float, hi: float, intervals) -> bool:
    return any(lo < b and a < hi for a, b in intervals)


class _Builder:
    """Collects the walls, extra solids, free space and glass panes of one world."""

    def __init__(self, rng: np.random.Generator, height: float, max_depth: float):
        self.rng = rng
        self.height = height
        self.max_depth = max_depth
        self.walls: list[WallRun] = []
        self.solids: list[Box] = []
        self.interior: list[Box] = []
        self.panes: list[GlassPane] = []
        self.door_pitch = rng.uniform(3.0, 6.0)  # one pitch per world: repetitive doors
        self.door_width = rng.uniform(0.9, 1.2)
        self.glass_chance = rng.choice([0.2, 0.5, 0.8])
        self.sill = 0.0 if rng.random() < 0.4 else rng.uniform(0.5, 0.9)

    def free(self, lo, hi) -> None:
        self.interior.append(Box((lo[0], lo[1], 0.0), (hi[0], hi[1], self.height), "air"))

    def cap(self, axis: int, lo: float, hi: float, face: float, outward: int) -> None:
        """A plain wall (a corridor's end)."""
        self.walls.append(WallRun(axis, lo, hi, face, outward))

    def wall(self, axis: int, lo: float, hi: float, face: float, outward: int, gaps=(), quiet=()) -> None:
        """A corridor wall along ``axis`` from ``lo`` to ``hi`` with openings ``gaps`` and
        featureless stretches ``quiet``: doors, pillars, cabinets, perhaps a glass front."""
        keepout = (
            list(quiet)
            + [(g0 - ROOM_MARGIN, g1 + ROOM_MARGIN) for g0, g1 in gaps]
            + [(lo - 1.0, lo + ROOM_MARGIN), (hi - ROOM_MARGIN, hi + 1.0)]
        )
        for p0, p1 in _subtract((lo, hi), gaps):
            glass = self._glass(axis, p0, p1, face, outward, keepout)
            features = self._features(p0, p1, list(quiet) + [(g0 - 0.3, g1 + 0.3) for g0, g1 in glass])
            for s0, s1 in _subtract((p0, p1), glass):
                inside = tuple(f for f in features if s0 < f.at < s1)
                self.walls.append(WallRun(axis, s0, s1, face, outward, inside))

    def _features(self, p0: float, p1: float, blocked) -> list[Feature]:
        rng, features, taken = self.rng, [], list(blocked)
        at = p0 + 0.8 + rng.uniform(0.0, self.door_pitch)
        while at + self.door_width / 2 < p1 - 0.5:
            span = (at - self.door_width / 2 - 0.2, at + self.door_width / 2 + 0.2)
            if rng.random() < 0.9 and not _overlaps(*span, taken):
                features.append(Feature("door", at, self.door_width))
                taken.append(span)
            at += self.door_pitch
        at = p0 + rng.uniform(0.5, 3.0)
        while at < p1 - 0.6:
            if rng.random() < 0.6:
                feature = Feature("pillar", at, rng.uniform(0.3, 0.5), rng.uniform(0.12, min(0.3, self.max_depth)))
            else:
                feature = Feature(
                    "cabinet", at, rng.uniform(0.8, 1.6), rng.uniform(0.25, self.max_depth), rng.uniform(0.8, 1.9)
                )
            span = (at - feature.width / 2 - 0.15, at + feature.width / 2 + 0.15)
            if span[0] > p0 + 0.1 and span[1] < p1 - 0.1 and not _overlaps(*span, taken):
                features.append(feature)
                taken.append(span)
            at += rng.uniform(1.5, 7.0)
        return features

    def _glass(self, axis, p0, p1, face, outward, keepout) -> list[tuple[float, float]]:
        """Perhaps one glass front on this wall piece, with a room behind it; its interval."""
        rng = self.rng
        if rng.random() >= self.glass_chance:
            return []
        length = rng.uniform(3.0, 8.0)
        for _ in range(10):
            g0 = rng.uniform(p0, max(p0, p1 - length))
            g1 = g0 + length
            if g1 <= p1 and not _overlaps(g0, g1, keepout):
                break
        else:
            return []
        h, depth = self.height, rng.uniform(*ROOM_DEPTH)
        top = h - rng.uniform(0.2, 0.4)
        body = (face, face + outward * T)
        room = (face + outward * T, face + outward * (T + depth))
        if self.sill > 0:
            self.solids.append(_span(axis, (g0, g1), body, (0.0, self.sill), "wall"))
        self.solids.append(_span(axis, (g0, g1), body, (top, h), "wall"))
        self.interior.append(_span(axis, (g0, g1), body, (self.sill, top), "air"))
        self.interior.append(_span(axis, (g0, g1), room, (0.0, h), "air"))
        back = (room[1], room[1] + outward * T)
        self.solids.append(_span(axis, (g0 - T, g1 + T), back, (0.0, h), "wall"))
        self.solids.append(_span(axis, (g0 - T, g0), room, (0.0, h), "wall"))
        self.solids.append(_span(axis, (g1, g1 + T), room, (0.0, h), "wall"))
        self.panes.append(GlassPane(1 - axis, face + outward * T / 2, (g0, g1), (self.sill, top)))
        return [(g0, g1)]

    def featureless(self, lo: float, hi: float) -> tuple[list[tuple[float, float]], float]:
        """A featureless stretch of 8-14 m inside ``lo``..``hi`` (none if the leg is too short)."""
        length = self.rng.uniform(8.0, 14.0)
        if hi - lo < length + 4.0:
            return [], 0.0
        start = self.rng.uniform(lo + 2.0, hi - 2.0 - length)
        return [(start, start + length)], length

    def layout(self) -> CorridorLayout:
        lo = np.min([b.lo for b in self.interior], axis=0) - 1.5
        hi = np.max([b.hi for b in self.interior], axis=0) + 1.5
        return CorridorLayout(
            self.walls,
            list(self.interior),
            self.height,
            np.zeros((0, 2)),
            (float(lo[0]), float(lo[1])),
            (float(hi[0]), float(hi[1])),
        )


@dataclass
class _Plan:
    """The robot's route (centre-line waypoints), each leg's half width, and how far the
    corridor runs behind the start and beyond the end (for walkers' paths)."""

    route: list[tuple[float, float]]
    halves: list[float]
    behind: float
    beyond: float
    featureless: float = 0.0


def _straight(b: _Builder, rng, half: float, speed: float) -> _Plan:
    behind = rng.uniform(2.0, 6.0)
    drive = speed * rng.uniform(35.0, 60.0)
    length = max(rng.uniform(30.0, 60.0), behind + drive + rng.uniform(3.0, 10.0))
    start, end = -behind, length - behind
    quiet, quiet_m = b.featureless(start, end)
    b.wall(0, start, end, half, +1, quiet=quiet)
    b.wall(0, start, end, -half, -1, quiet=quiet)
    b.cap(1, -half - T, half + T, start, -1)
    b.cap(1, -half - T, half + T, end, +1)
    b.free((start, -half), (end, half))
    return _Plan([(0.0, 0.0), (drive, 0.0)], [half], behind, end - drive, quiet_m)


def _l_junction(b: _Builder, rng, half: float, half_b: float, speed: float) -> _Plan:
    side = float(rng.choice([-1.0, 1.0]))  # +1: the corner turns left
    behind = rng.uniform(2.0, 12.0)
    corner = speed * rng.uniform(8.0, 16.0)
    second = speed * rng.uniform(20.0, 35.0) + 2.0
    beyond = rng.uniform(2.0, 10.0)
    start, y_end = -behind, side * (second + beyond)
    quiet, quiet_m = b.featureless(half, second + beyond)  # on the second leg, if long enough
    quiet = [tuple(sorted((side * q0, side * q1))) for q0, q1 in quiet]
    b.wall(0, start, corner - half_b, side * half, int(side))
    b.wall(0, start, corner + half_b + T, -side * half, int(-side))
    b.cap(1, -half - T, half + T, start, -1)
    b.wall(1, *sorted((side * half, y_end)), corner - half_b, -1, quiet=quiet)
    b.wall(1, *sorted((-side * (half + T), y_end)), corner + half_b, +1, quiet=quiet)
    b.cap(0, corner - half_b - T, corner + half_b + T, y_end, int(side))
    b.free((start, -half), (corner + half_b, half))
    b.free((corner - half_b, min(-side * half, y_end)), (corner + half_b, max(-side * half, y_end)))
    return _Plan([(0.0, 0.0), (corner, 0.0), (corner, side * second)], [half, half_b], behind, beyond, quiet_m)


def _t_junction(b: _Builder, rng, half: float, half_b: float, speed: float) -> _Plan:
    side = float(rng.choice([-1.0, 1.0]))  # the branch's side
    behind = rng.uniform(2.0, 12.0)
    junction = speed * rng.uniform(8.0, 16.0)
    turn = rng.random() < 0.6
    if turn:
        second = speed * rng.uniform(20.0, 35.0) + 2.0
        beyond = rng.uniform(2.0, 10.0)
        end = junction + half_b + rng.uniform(3.0, 12.0)
        branch_end = second + beyond
        route = [(0.0, 0.0), (junction, 0.0), (junction, side * second)]
        halves = [half, half_b]
    else:
        drive = max(junction + half_b + 3.0, speed * rng.uniform(35.0, 50.0))
        beyond = rng.uniform(2.0, 10.0)
        end = drive + beyond
        branch_end = half + rng.uniform(4.0, 15.0)
        route, halves = [(0.0, 0.0), (drive, 0.0)], [half]
    start = -behind
    gap = (junction - half_b, junction + half_b)
    quiet, quiet_m = b.featureless(gap[1] + 1.0, end) if not turn else b.featureless(half, branch_end)
    main_quiet = quiet if not turn else []
    branch_quiet = [] if not turn else [tuple(sorted((side * q0, side * q1))) for q0, q1 in quiet]
    b.wall(0, start, end, side * half, int(side), gaps=[gap], quiet=main_quiet)
    b.wall(0, start, end, -side * half, int(-side), quiet=main_quiet)
    b.cap(1, -half - T, half + T, start, -1)
    b.cap(1, -half - T, half + T, end, +1)
    y0, y1 = sorted((side * half, side * branch_end))
    b.wall(1, y0, y1, gap[0], -1, quiet=branch_quiet)
    b.wall(1, y0, y1, gap[1], +1, quiet=branch_quiet)
    b.cap(0, gap[0] - T, gap[1] + T, side * branch_end, int(side))
    b.free((start, -half), (end, half))
    b.free((gap[0], min(0.0, side * branch_end)), (gap[1], max(0.0, side * branch_end)))
    return _Plan(route, halves, behind, beyond, quiet_m)


def _hall(b: _Builder, rng, half: float, speed: float, lane: float) -> _Plan:
    behind = rng.uniform(2.0, 12.0)
    entry = speed * rng.uniform(8.0, 14.0)  # the hall's near wall, x
    length = max(rng.uniform(12.0, 25.0), speed * 22.0)
    width = rng.uniform(10.0, 18.0)
    centre = rng.uniform(-1.0, 1.0) * (width / 2 - half - 1.5)  # the corridor enters off-centre
    south, north, far = centre - width / 2, centre + width / 2, entry + length
    side = 1.0 if north > -south else -1.0  # turn towards the roomier side
    turn_x, y_target = far - 3.0, (north - 2.5) if side > 0 else (south + 2.5)
    start = -behind
    b.wall(0, start, entry, half, +1)
    b.wall(0, start, entry, -half, -1)
    b.cap(1, -half - T, half + T, start, -1)
    b.wall(1, south - T, north + T, entry, -1, gaps=[(-half, half)])
    b.wall(1, south - T, north + T, far, +1)
    b.wall(0, entry, far, south, -1)
    b.wall(0, entry, far, north, +1)
    b.free((start, -half), (entry, half))
    b.free((entry, south), (far, north))
    route = [(0.0, 0.0), (turn_x, 0.0), (turn_x, y_target)]
    # Free-standing pillars on a grid, clear of the route and the walkers' lanes.
    pitch, size = rng.uniform(4.5, 7.0), rng.uniform(0.4, 0.7)
    for x in np.arange(entry + rng.uniform(1.5, pitch), far - 1.0, pitch):
        for y in np.arange(south + rng.uniform(1.5, pitch), north - 1.0, pitch):
            if _distance_to_route(np.array([x, y]), route) > lane + 0.9 + size:
                b.solids.append(
                    Box((x - size / 2, y - size / 2, 0.0), (x + size / 2, y + size / 2, b.height), "pillar")
                )
    quiet, quiet_m = b.featureless(start, entry)
    return _Plan(route, [half, 3.0], behind, 2.0, quiet_m)


def _distance_to_route(point: np.ndarray, route) -> float:
    best = np.inf
    for p0, p1 in zip(np.asarray(route[:-1]), np.asarray(route[1:])):
        d = p1 - p0
        t = np.clip(np.dot(point - p0, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(point - (p0 + t * d))))
    return best


def _offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """The axis-aligned polyline ``points`` shifted ``offset`` to its left (right if negative)."""
    directions = np.diff(points, axis=0)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    normals = np.stack([-directions[:, 1], directions[:, 0]], axis=1)
    vertex_normals = np.vstack([normals[:1], normals[:-1] + normals[1:], normals[-1:]])  # exact at 90-degree corners
    return points + offset * vertex_normals


def _robot(plan: _Plan, rng, speed: float) -> RobotPath:
    actions = [Stand(1.0)]
    waypoints = np.asarray(plan.route)
    headings = [np.arctan2(*(b - a)[::-1]) for a, b in zip(waypoints[:-1], waypoints[1:])]
    for leg, (a, b) in enumerate(zip(waypoints[:-1], waypoints[1:])):
        if leg > 0:
            actions.append(Turn(float((headings[leg] - headings[leg - 1] + np.pi) % (2 * np.pi) - np.pi), 0.5))
        distance = float(np.linalg.norm(b - a))
        if leg == 0 and rng.random() < 0.3:  # a stop on the way (a door, a person)
            split = rng.uniform(0.3, 0.7)
            actions += [
                Drive(distance * split, speed),
                Stand(rng.uniform(2.0, 4.0)),
                Drive(distance * (1 - split), speed),
            ]
        else:
            actions.append(Drive(distance, speed))
    actions.append(Stand(2.0))
    return RobotPath((0.0, 0.0, 0.0), actions)


def _walkers(plan: _Plan, rng, count: int, lane: float, side: float, speed: float) -> list[PersonSpec]:
    route = np.asarray(plan.route)
    first = (route[1] - route[0]) / np.linalg.norm(route[1] - route[0])
    last = (route[-1] - route[-2]) / np.linalg.norm(route[-1] - route[-2])
    line = np.vstack([route[0] - first * (plan.behind - 0.6), route[1:-1], route[-1] + last * (plan.beyond - 0.6)])
    forward = tuple(map(tuple, _offset_polyline(line, side * lane)))
    length = float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))
    kinds = ["oncoming", "overtaking"] + list(
        rng.choice(["oncoming", "overtaking", "following", "pingpong"], count - 2)
    )
    people = []
    for kind in kinds:
        if kind == "oncoming":
            path = PolylinePath(
                forward[::-1], rng.uniform(0.8, 1.4), mode="pingpong", offset=rng.uniform(0.0, 0.3 * length)
            )
        elif kind == "overtaking":
            path = PolylinePath(
                forward, speed + rng.uniform(0.3, 0.7), start_time=rng.uniform(0.0, 5.0), mode="pingpong"
            )
        elif kind == "following":
            path = PolylinePath(forward, speed * rng.uniform(0.8, 1.0), start_time=rng.uniform(0.5, 3.0))
        else:
            path = PolylinePath(forward, rng.uniform(0.6, 1.3), mode="pingpong", offset=rng.uniform(0.0, 2 * length))
        people.append(PersonSpec(path=path))
    return people


def _standers(
    plan: _Plan, scene: ExtendedScene, rng, count: int, lane: float, side: float | None, speed: float
) -> list[PersonSpec]:
    """People standing beside the route (within the first ~30 s of driving), clear of obstacles."""
    route = np.asarray(plan.route)
    lengths = np.linalg.norm(np.diff(route, axis=0), axis=1)
    reach = min(float(lengths.sum()), speed * 30.0 + 10.0)
    ring = np.array([[np.cos(a) * 0.3, np.sin(a) * 0.3] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    placed: list[np.ndarray] = []
    people = []
    for _ in range(count * 40):
        if len(people) == count:
            break
        along = rng.uniform(1.5, reach)
        leg = int(min(np.searchsorted(np.cumsum(lengths), along), len(lengths) - 1))
        direction = (route[leg + 1] - route[leg]) / lengths[leg]
        point = route[leg] + direction * (along - np.cumsum(lengths)[leg] + lengths[leg])
        if any(
            np.linalg.norm(point - c) < plan.halves[min(i + 1, len(plan.halves) - 1)] + 1.5
            for i, c in enumerate(route[1:-1])
        ):
            continue  # not in a junction the robot turns in
        half = plan.halves[leg]
        low, high = max(0.6, lane + 0.55 if side is None else 0.6), half - 0.35
        if high < low:
            continue
        sign = float(rng.choice([-1.0, 1.0])) if side is None else side
        normal = np.array([-direction[1], direction[0]])
        xy = point + sign * rng.uniform(low, high) * normal
        body = np.array([[*(xy + r), z] for r in ring for z in (0.3, 1.0, 1.6)])
        if not np.all(scene.is_free(body)) or any(np.linalg.norm(xy - p) < 0.9 for p in placed):
            continue
        placed.append(xy)
        people.append(PersonSpec(pose=(float(xy[0]), float(xy[1]), float(rng.uniform(-np.pi, np.pi)))))
    return people


def procedural_preset(seed: int) -> ProceduralPreset:
    """The held-out world of ``seed`` (deterministic: the same seed gives the same world)."""
    seed = int(seed)
    rng = np.random.default_rng([seed, 0x3D1])
    kind = KINDS[seed % len(KINDS)]
    width, height, speed = rng.uniform(2.2, 6.0), rng.uniform(2.4, 4.0), rng.uniform(0.3, 1.0)
    half = width / 2
    # A junction's second corridor has its own width half the time.
    half_b = half if kind in ("straight", "hall") or rng.random() < 0.5 else rng.uniform(1.1, 3.0)
    narrowest = min(half, half_b)
    max_depth = 0.25 if narrowest < 1.4 else 0.5  # how far pillars and cabinets protrude
    lane = float(np.clip(narrowest - max_depth - 0.3, 0.45, 1.5))  # walkers' offset from the centre line
    builder = _Builder(rng, height, max_depth)
    if kind == "straight":
        plan = _straight(builder, rng, half, speed)
    elif kind == "l-junction":
        plan = _l_junction(builder, rng, half, half_b, speed)
    elif kind == "t-junction":
        plan = _t_junction(builder, rng, half, half_b, speed)
    else:
        plan = _hall(builder, rng, half, speed, lane)
    layout = builder.layout()
    scene = ExtendedScene(layout, builder.solids)
    robot = _robot(plan, rng, speed)
    walker_side = float(rng.choice([-1.0, 1.0]))
    # Where walkers and standers cannot pass each other, they keep to opposite sides.
    narrow = min(plan.halves) - 0.35 < lane + 0.55
    walkers = _walkers(plan, rng, int(rng.integers(2, 6)), lane, walker_side, speed)
    standers = _standers(plan, scene, rng, int(rng.integers(3, 8)), lane, -walker_side if narrow else None, speed)
    route_m = float(np.sum(np.linalg.norm(np.diff(np.asarray(plan.route), axis=0), axis=1)))
    spec = WorldSpec(
        seed,
        kind,
        round(width, 3),
        round(height, 3),
        round(speed, 3),
        len(walkers),
        len(standers),
        len(builder.panes),
        round(float(rng.uniform(0.6, 0.95)), 3),
        round(plan.featureless, 3),
        round(route_m, 3),
    )
    frames = int((robot.duration - 1.0) * 10.0)
    cart_lane = tuple(map(tuple, _offset_polyline(np.asarray(plan.route), -walker_side * lane)))
    description = (
        f"held-out world {seed}: {kind}, {width:.1f} m wide, {height:.1f} m high, robot "
        f"{speed:.2f} m/s, {len(walkers)} walking and {len(standers)} standing, "
        f"{len(builder.panes)} glass fronts"
    )
    return ProceduralPreset(
        f"world-{seed}",
        description,
        lambda: layout,
        robot,
        "continuous",
        frames,
        tuple(walkers + standers),
        cart_lane=cart_lane,
        spec=spec,
        extra_solids=tuple(builder.solids),
        panes=tuple(builder.panes),
        built_scene=scene,
    )
