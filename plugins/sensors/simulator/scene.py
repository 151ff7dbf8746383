"""The static corridor: axis-aligned boxes (walls, doors, pillars, cabinets, floor, ceiling).

World frame of the simulator: x along the (first leg of the) corridor, y left, z up,
floor at z = 0. Everything static is a solid axis-aligned box, so the same list of
boxes gives the raycasting mesh and an exact, visibility-aware sampling of the
surfaces (the ground-truth static map).

Walls are built from *wall runs*: a straight wall with features along it -- door
recesses (which break the corridor's translational symmetry, so ICP along the
corridor is not degenerate), pillars and cabinets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import o3d

from .materials import MATERIAL_INDEX

__all__ = ["Box", "Feature", "WallRun", "CorridorLayout", "StaticScene", "straight_corridor", "l_corridor"]

WALL_THICKNESS = 0.3  # m; also the depth of a door recess
DOOR_HEIGHT = 2.1  # m


@dataclass(frozen=True)
class Box:
    """A solid axis-aligned box ``lo``..``hi`` (world frame, metres) of one material."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    material: str


@dataclass(frozen=True)
class Feature:
    """Something along a wall run: ``kind`` is "door", "pillar" or "cabinet".

    ``at`` is the centre along the run, ``width`` its extent along the run,
    ``depth`` how far it protrudes into the corridor (pillar, cabinet) and
    ``height`` its height (cabinet).
    """

    kind: str
    at: float
    width: float
    depth: float = 0.0
    height: float = 0.0


@dataclass(frozen=True)
class WallRun:
    """A straight wall along ``axis`` (0 = runs along x, 1 = along y) from ``start`` to ``end``.

    Its corridor-side face is at coordinate ``face`` on the other axis; the wall's
    body lies on the side ``outward`` (+1 or -1) of the face, the corridor on the other.
    """

    axis: int
    start: float
    end: float
    face: float
    outward: int
    features: tuple[Feature, ...] = ()


@dataclass
class CorridorLayout:
    """A corridor: its wall runs, the free space inside (boxes) and the centre line."""

    walls: list[WallRun]
    interior: list[Box]  # free space (corridor legs); recesses are added by the builder
    height: float
    centreline: np.ndarray  # K x 2 polyline along the corridor (for lights and paths)
    extent_lo: tuple[float, float]
    extent_hi: tuple[float, float]


def _span_box(
    axis: int, along: tuple[float, float], across: tuple[float, float], z: tuple[float, float], material: str
) -> Box:
    """A box given by its extent along a run's axis, across it and in z."""
    a0, a1 = sorted(along)
    c0, c1 = sorted(across)
    if axis == 0:
        return Box((a0, c0, z[0]), (a1, c1, z[1]), material)
    return Box((c0, a0, z[0]), (c1, a1, z[1]), material)


def build_wall(run: WallRun, height: float) -> tuple[list[Box], list[Box]]:
    """The solid boxes of one wall run and the free-space boxes of its door recesses."""
    solids: list[Box] = []
    recesses: list[Box] = []
    body = (run.face, run.face + run.outward * WALL_THICKNESS)
    doors = sorted((f for f in run.features if f.kind == "door"), key=lambda f: f.at)
    cursor = run.start
    for door in doors:
        d0, d1 = door.at - door.width / 2, door.at + door.width / 2
        if d0 > cursor:
            solids.append(_span_box(run.axis, (cursor, d0), body, (0.0, height), "wall"))
        # The recess: the door leaf at the back, a lintel above the opening.
        back = (run.face + run.outward * WALL_THICKNESS, run.face + run.outward * (WALL_THICKNESS + 0.1))
        solids.append(_span_box(run.axis, (d0, d1), back, (0.0, height), "door"))
        solids.append(_span_box(run.axis, (d0, d1), body, (DOOR_HEIGHT, height), "wall"))
        recesses.append(_span_box(run.axis, (d0, d1), body, (0.0, DOOR_HEIGHT), "air"))
        cursor = d1
    if run.end > cursor:
        solids.append(_span_box(run.axis, (cursor, run.end), body, (0.0, height), "wall"))
    for feature in run.features:
        if feature.kind == "door":
            continue
        f0, f1 = feature.at - feature.width / 2, feature.at + feature.width / 2
        across = (run.face, run.face - run.outward * feature.depth)
        top = height if feature.kind == "pillar" else feature.height
        solids.append(_span_box(run.axis, (f0, f1), across, (0.0, top), feature.kind))
    return solids, recesses


class StaticScene:
    """The static corridor ready for raycasting, with per-triangle materials.

    ``raycasting`` is an ``o3d.t.geometry.RaycastingScene`` built once;
    ``triangle_material`` maps a primitive id to an index of
    :data:`~.materials.MATERIALS`.
    """

    def __init__(self, layout: CorridorLayout):
        self.layout = layout
        self.height = layout.height
        solids: list[Box] = []
        interior = list(layout.interior)
        for run in layout.walls:
            wall_solids, recesses = build_wall(run, layout.height)
            solids += wall_solids
            interior += recesses
        (x0, y0), (x1, y1) = layout.extent_lo, layout.extent_hi
        solids.append(Box((x0, y0, -0.2), (x1, y1, 0.0), "floor"))
        solids.append(Box((x0, y0, layout.height), (x1, y1, layout.height + 0.2), "ceiling"))
        self.solids = solids
        self.interior = interior
        self.vertices, self.triangles, self.triangle_material = _boxes_to_mesh(solids)
        self.raycasting = o3d.t.geometry.RaycastingScene()
        self.raycasting.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))
        self._lo = np.array([b.lo for b in solids])
        self._hi = np.array([b.hi for b in solids])
        self._interior_lo = np.array([b.lo for b in interior])
        self._interior_hi = np.array([b.hi for b in interior])

    def is_free(self, points: np.ndarray, margin: float = 1e-4) -> np.ndarray:
        """N bool: the point lies in the corridor's free space (inside, not in a solid)."""
        points = np.asarray(points, dtype=np.float64)
        if len(points) > 8192:
            # Spatially compact chunks, so that each is tested against the few boxes near it.
            axis = int(np.argmax(np.ptp(points, axis=0)))
            order = np.argsort(points[:, axis], kind="stable")
            result = np.empty(len(points), dtype=bool)
            for chunk in np.array_split(order, int(np.ceil(len(points) / 4096))):
                result[chunk] = self._is_free(points[chunk], margin)
            return result
        return self._is_free(points, margin)

    def _is_free(self, points: np.ndarray, margin: float) -> np.ndarray:
        if len(points) == 0:
            return np.zeros(0, dtype=bool)
        lo_all, hi_all = points.min(axis=0), points.max(axis=0)
        inside = np.zeros(len(points), dtype=bool)
        # Only the boxes that overlap these points' bounding box matter.
        near_interior = np.all((self._interior_hi + margin >= lo_all) & (self._interior_lo - margin <= hi_all), axis=1)
        for lo, hi in zip(self._interior_lo[near_interior], self._interior_hi[near_interior]):
            inside |= np.all((points > lo - margin) & (points < hi + margin), axis=1)
        near_solid = np.all((self._hi >= lo_all) & (self._lo <= hi_all), axis=1)
        for lo, hi in zip(self._lo[near_solid], self._hi[near_solid]):
            inside &= ~np.all((points > lo + margin) & (points < hi - margin), axis=1)
        return inside

    def sample_surfaces(self, spacing: float) -> np.ndarray:
        """Points on a ``spacing`` grid over every static surface seen from the corridor.

        A face sample is kept when a point just in front of it (along the face's
        outward normal) is free space, so hidden faces (inside walls, behind the
        floor, between touching boxes) are left out. Returns N x 3 float64 (world).
        """
        samples = []
        for box in self.solids:
            lo, hi = np.array(box.lo), np.array(box.hi)
            for axis in range(3):
                u_axis, v_axis = [a for a in range(3) if a != axis]
                u = _grid(lo[u_axis], hi[u_axis], spacing)
                v = _grid(lo[v_axis], hi[v_axis], spacing)
                uu, vv = np.meshgrid(u, v, indexing="ij")
                for side, value in ((-1.0, lo[axis]), (1.0, hi[axis])):
                    points = np.empty((uu.size, 3))
                    points[:, axis] = value
                    points[:, u_axis] = uu.ravel()
                    points[:, v_axis] = vv.ravel()
                    probe = points.copy()
                    probe[:, axis] += side * 0.005
                    keep = self.is_free(probe)
                    if np.any(keep):
                        samples.append(points[keep])
        return np.concatenate(samples) if samples else np.empty((0, 3))


def _grid(lo: float, hi: float, spacing: float) -> np.ndarray:
    """Cell centres of a regular grid over [lo, hi] with at most ``spacing`` between them."""
    count = max(1, int(np.ceil((hi - lo) / spacing)))
    return lo + (np.arange(count) + 0.5) * (hi - lo) / count


# The 12 triangles of a unit box, on the vertex order of _box_corners.
_BOX_TRIANGLES = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],  # z = lo
        [4, 5, 6],
        [4, 6, 7],  # z = hi
        [0, 1, 5],
        [0, 5, 4],  # y = lo
        [3, 7, 6],
        [3, 6, 2],  # y = hi
        [0, 4, 7],
        [0, 7, 3],  # x = lo
        [1, 2, 6],
        [1, 6, 5],  # x = hi
    ],
    dtype=np.uint32,
)


def _box_corners(lo, hi) -> np.ndarray:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    return np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    )


def _boxes_to_mesh(boxes: list[Box]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vertices = np.concatenate([_box_corners(b.lo, b.hi) for b in boxes]).astype(np.float32)
    offsets = (np.arange(len(boxes), dtype=np.uint32) * 8)[:, None, None]
    triangles = (_BOX_TRIANGLES[None] + offsets).reshape(-1, 3)
    materials = np.repeat([MATERIAL_INDEX[b.material] for b in boxes], 12).astype(np.int32)
    return vertices, triangles, materials


def straight_corridor(
    length: float = 38.0, width: float = 2.8, height: float = 2.6, start: float = -4.0
) -> CorridorLayout:
    """The paper's corridor: straight, doors, pillars and cabinets on both walls."""
    half = width / 2
    end = start + length
    left = (
        Feature("door", 1.5, 1.0),
        Feature("pillar", 5.0, 0.4, 0.25),
        Feature("door", 8.0, 1.0),
        Feature("pillar", 11.0, 0.4, 0.25),
        Feature("cabinet", 12.6, 1.2, 0.45, 1.8),
        Feature("door", 15.5, 1.0),
        Feature("pillar", 17.0, 0.4, 0.25),
        Feature("door", 23.0, 1.0),
        Feature("pillar", 25.0, 0.4, 0.25),
        Feature("cabinet", 27.1, 1.2, 0.45, 1.8),
        Feature("door", 30.0, 1.0),
        Feature("pillar", 32.0, 0.4, 0.25),
    )
    right = (
        Feature("pillar", 2.0, 0.4, 0.25),
        Feature("door", 4.0, 1.0),
        Feature("cabinet", 6.0, 1.0, 0.45, 1.2),
        Feature("pillar", 8.0, 0.4, 0.25),
        Feature("door", 12.0, 1.0),
        Feature("pillar", 14.0, 0.4, 0.25),
        Feature("cabinet", 17.0, 1.5, 0.45, 0.9),
        Feature("door", 19.5, 1.0),
        Feature("pillar", 21.0, 0.4, 0.25),
        Feature("cabinet", 24.5, 1.0, 0.45, 1.2),
        Feature("door", 27.5, 1.0),
        Feature("pillar", 29.0, 0.4, 0.25),
    )
    t = WALL_THICKNESS
    walls = [
        WallRun(0, start, end, half, +1, left),
        WallRun(0, start, end, -half, -1, right),
        WallRun(1, -half - t, half + t, start, -1),
        WallRun(1, -half - t, half + t, end, +1),
    ]
    interior = [Box((start, -half, 0.0), (end, half, height), "air")]
    centreline = np.array([[start, 0.0], [end, 0.0]])
    return CorridorLayout(walls, interior, height, centreline, (start - 1.0, -half - 1.0), (end + 1.0, half + 1.0))


def l_corridor(
    first_leg: float = 24.0, second_leg: float = 20.0, width: float = 2.8, height: float = 2.6, start: float = -4.0
) -> CorridorLayout:
    """An L-shaped corridor: along +x to a corner at x = ``first_leg``, then along +y."""
    half = width / 2
    t = WALL_THICKNESS
    cx = first_leg  # centre line of the second leg
    y_end = second_leg
    a_left = (
        Feature("door", 1.5, 1.0),
        Feature("pillar", 5.0, 0.4, 0.25),
        Feature("door", 9.0, 1.0),
        Feature("cabinet", 12.5, 1.2, 0.45, 1.8),
        Feature("pillar", 16.0, 0.4, 0.25),
        Feature("door", 19.0, 1.0),
    )
    a_right = (
        Feature("door", 3.5, 1.0),
        Feature("pillar", 7.0, 0.4, 0.25),
        Feature("cabinet", 10.0, 1.0, 0.45, 1.2),
        Feature("door", 14.0, 1.0),
        Feature("pillar", 18.0, 0.4, 0.25),
        Feature("door", 22.0, 1.0),
    )
    # Second leg, running along +y: its left wall (robot's left) is at x = cx - half.
    b_left = (
        Feature("door", 5.0, 1.0),
        Feature("pillar", 9.0, 0.4, 0.25),
        Feature("cabinet", 12.5, 1.2, 0.45, 1.8),
        Feature("door", 16.0, 1.0),
    )
    b_right = (
        Feature("pillar", 4.0, 0.4, 0.25),
        Feature("door", 7.5, 1.0),
        Feature("cabinet", 11.0, 1.0, 0.45, 1.2),
        Feature("door", 14.5, 1.0),
        Feature("pillar", 17.5, 0.4, 0.25),
    )
    walls = [
        WallRun(0, start, cx - half, half, +1, a_left),
        WallRun(0, start, cx + half + t, -half, -1, a_right),
        WallRun(1, -half - t, half + t, start, -1),
        WallRun(1, half, y_end, cx - half, -1, b_left),
        WallRun(1, -half - t, y_end, cx + half, +1, b_right),
        WallRun(0, cx - half - t, cx + half + t, y_end, +1),
    ]
    interior = [
        Box((start, -half, 0.0), (cx + half, half, height), "air"),
        Box((cx - half, -half, 0.0), (cx + half, y_end, height), "air"),
    ]
    centreline = np.array([[start, 0.0], [cx, 0.0], [cx, y_end]])
    return CorridorLayout(
        walls, interior, height, centreline, (start - 1.0, -half - 1.0), (cx + half + 1.0, y_end + 1.0)
    )
