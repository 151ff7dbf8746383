"""Raycasting the world: the static corridor (one BVH, built once) plus the dynamic objects.

The dynamic objects of one instant go into a small second ``RaycastingScene``
(a few thousand triangles, built in well under a millisecond); each ray takes the
nearer of the two hits. Only rays that can reach a dynamic object are cast
against it (the caller passes that subset), so people cost little.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import o3d

from .materials import REFLECTIVITY, static_albedo
from .people import MeshSnapshot
from .scene import StaticScene

__all__ = ["Hits", "DynamicScene", "make_rays", "cast_static", "cast_dynamic"]


@dataclass
class Hits:
    """First hits of N rays: distance (in ray-direction units; inf = none), unit normal,
    albedo (None when not asked for), reflectivity and instance id (0 = static)."""

    distance: np.ndarray  # N float32
    normal: np.ndarray  # N x 3 float32
    albedo: np.ndarray | None  # N x 3 uint8 (0..255)
    reflectivity: np.ndarray  # N float32
    instance: np.ndarray  # N int32
    all_hit: bool = False  # every ray hit something (indoors, the usual case)


def make_rays(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """N x 6 float32 rays ``[ox, oy, oz, dx, dy, dz]`` (``origins`` one or N)."""
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = directions
    return rays


def cast_static(
    scene: StaticScene,
    rays: np.ndarray,
    albedo: bool = True,
    components: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Hits:
    """Cast N x 6 ``rays`` against the static corridor; albedo from the materials' textures.

    ``components`` (optional, for speed): ``(origin, dx, dy, dz)``, one origin and the
    rays' directions as three contiguous arrays, when every ray starts at ``origin``.
    """
    result = scene.raycasting.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)))
    # Writable views that keep Open3D's buffers alive (their base holds them); nearer dynamic
    # hits overwrite them in place later.
    distance = result["t_hit"].numpy()
    primitive = result["primitive_ids"].numpy()
    normal = result["primitive_normals"].numpy()
    hit = np.isfinite(distance)
    everything = bool(hit.all())  # the usual case indoors: skip the masking
    material = scene.triangle_material[primitive if everything else np.where(hit, primitive, 0)]
    if not everything:
        material[~hit] = 0
    colour = None
    if albedo:
        safe = distance if everything else np.where(hit, distance, np.float32(0.0))
        if components is None:
            origin, dx, dy, dz = rays[:, :3], rays[:, 3], rays[:, 4], rays[:, 5]
            x, y, z = origin[:, 0] + dx * safe, origin[:, 1] + dy * safe, origin[:, 2] + dz * safe
        else:
            origin, dx, dy, dz = components
            x, y, z = dx * safe, dy * safe, dz * safe
            x += np.float32(origin[0])
            y += np.float32(origin[1])
            z += np.float32(origin[2])
        colour = static_albedo(material, x, y, z)
    return Hits(distance, normal, colour, REFLECTIVITY[material], np.zeros(len(distance), dtype=np.int32), everything)


class DynamicScene:
    """The dynamic objects of one instant, ready for raycasting."""

    def __init__(self, snapshot: MeshSnapshot):
        self.snapshot = snapshot
        self._scene = None
        if not snapshot.empty:
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(o3d.core.Tensor(snapshot.vertices), o3d.core.Tensor(snapshot.triangles))

    @property
    def empty(self) -> bool:
        return self._scene is None

    def cast(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance N, normal N x 3, primitive id N) of N x 6 rays against the dynamic objects."""
        if self._scene is None or len(rays) == 0:
            return (
                np.full(len(rays), np.inf, dtype=np.float32),
                np.zeros((len(rays), 3), np.float32),
                np.zeros(len(rays), dtype=np.int64),
            )
        result = self._scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)))
        return (
            result["t_hit"].numpy(),
            result["primitive_normals"].numpy(),
            result["primitive_ids"].numpy().astype(np.int64),
        )


def cast_dynamic(hits: Hits, dynamic: DynamicScene, rows: np.ndarray, rays: np.ndarray) -> None:
    """Cast ``rays[rows]`` against ``dynamic``; where nearer, overwrite those ``hits`` in place."""
    if dynamic.empty or len(rows) == 0:
        return
    distance, normal, primitive = dynamic.cast(rays[rows])
    nearer = np.isfinite(distance) & (distance < hits.distance[rows])
    if not np.any(nearer):
        return
    target = rows[nearer]
    triangle = primitive[nearer]
    snap = dynamic.snapshot
    hits.distance[target] = distance[nearer]
    hits.normal[target] = normal[nearer]
    if hits.albedo is not None:
        hits.albedo[target] = snap.albedo[triangle]
    hits.reflectivity[target] = snap.reflectivity[triangle]
    hits.instance[target] = snap.instance[triangle]
