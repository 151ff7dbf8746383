"""Glass fronts: wall sections the LiDAR sees through and mostly gets no return from.

A glass pane is not part of the raycasting mesh: the camera sees through it into
the room behind (as through clean glass), and the LiDAR's rays that cross it are
dropped with probability ``dropout`` (specular glass returns nothing to the sensor);
the others pass and return from the room behind, so the room shows up sparsely.
That is what a VLP-16 does at an office's glass wall, and what a scan matcher
built on dense walls does not expect.

:class:`ExtendedScene` is a :class:`~.scene.StaticScene` with extra solid boxes
(sills, lintels and the rooms behind the glass, free-standing pillars of a hall)
and extra free space (the rooms), so the same raycasting, free-space test and
ground-truth map sampling cover them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import o3d

from .lidar import LidarScan, Vlp16
from .scene import Box, CorridorLayout, StaticScene, _boxes_to_mesh

__all__ = ["GlassPane", "ExtendedScene", "GlassVlp16"]


@dataclass(frozen=True)
class GlassPane:
    """A vertical pane in the plane ``coordinate`` on world axis ``normal_axis`` (0: x = c, 1: y = c),
    spanning ``along`` on the other horizontal axis and ``z`` in height (metres, world frame)."""

    normal_axis: int
    coordinate: float
    along: tuple[float, float]
    z: tuple[float, float]


class ExtendedScene(StaticScene):
    """A static scene with ``extra_solids`` beyond the wall runs' boxes (free space comes with the layout)."""

    def __init__(self, layout: CorridorLayout, extra_solids: list[Box] = ()):
        super().__init__(layout)
        if not extra_solids:
            return
        # The wall runs' boxes are built by StaticScene; the extra ones join them in one mesh.
        self.solids = self.solids + list(extra_solids)
        self.vertices, self.triangles, self.triangle_material = _boxes_to_mesh(self.solids)
        self.raycasting = o3d.t.geometry.RaycastingScene()
        self.raycasting.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))
        self._lo = np.array([b.lo for b in self.solids])
        self._hi = np.array([b.hi for b in self.solids])


def crosses_panes(origins: np.ndarray, ends: np.ndarray, panes: tuple[GlassPane, ...]) -> np.ndarray:
    """N bool: the segment from ``origins[i]`` to ``ends[i]`` (N x 3, world) passes through a pane."""
    crossing = np.zeros(len(ends), dtype=bool)
    for pane in panes:
        normal = pane.normal_axis
        other = 1 - normal
        start, delta = origins[:, normal], ends[:, normal] - origins[:, normal]
        with np.errstate(divide="ignore", invalid="ignore"):
            fraction = (pane.coordinate - start) / delta
        valid = (fraction > 0.0) & (fraction < 1.0)
        along = origins[:, other] + fraction * (ends[:, other] - origins[:, other])
        height = origins[:, 2] + fraction * (ends[:, 2] - origins[:, 2])
        crossing |= (
            valid & (along > pane.along[0]) & (along < pane.along[1]) & (height > pane.z[0]) & (height < pane.z[1])
        )
    return crossing


class GlassVlp16(Vlp16):
    """A VLP-16 that loses a ``dropout`` fraction of the returns whose ray crosses a glass pane."""

    def __init__(self, panes: tuple[GlassPane, ...], dropout: float, **kwargs):
        super().__init__(**kwargs)
        self.panes = tuple(panes)
        self.dropout = float(dropout)

    def scan(
        self, scene: StaticScene, dynamic, column_poses: np.ndarray, height: float, rng: np.random.Generator
    ) -> LidarScan:
        scan = super().scan(scene, dynamic, column_poses, height, rng)
        if not self.panes or len(scan.points) == 0:
            return scan
        # Each point back in the world from its own column's pose (its firing time).
        column = np.rint((scan.point_times * self.rate_hz + 0.5) * self.columns).astype(np.int64)
        pose = column_poses[np.clip(column, 0, self.columns - 1)]
        cos, sin = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        local = scan.points.astype(np.float64)
        origins = np.stack([pose[:, 0], pose[:, 1], np.full(len(pose), height)], axis=1)
        ends = origins + np.stack(
            [cos * local[:, 0] - sin * local[:, 1], sin * local[:, 0] + cos * local[:, 1], local[:, 2]], axis=1
        )
        through = crosses_panes(origins, ends, self.panes)
        keep = ~(through & (rng.random(len(through)) < self.dropout))
        return LidarScan(
            scan.points[keep], scan.intensity[keep], scan.ring[keep], scan.point_times[keep], scan.instance[keep]
        )
