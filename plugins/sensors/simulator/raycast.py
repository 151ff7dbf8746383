"""Raycasting the world: the static corridor (one BVH, built once) plus the dynamic objects.

The dynamic objects of one instant go into a small second ``RaycastingScene``
(a few thousand triangles, built in well under a millisecond); each ray takes the
nearer of the two hits. Only rays that can reach a dynamic object are cast
against it (the caller passes that subset), so people cost little.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .materials import REFLECTIVITY, static_albedo
from .people import MeshSnapshot
from .scene import StaticScene

__all__ = ["Hits", "DynamicScene", "cast_static", "cast_dynamic"]


@dataclass
class Hits:
    """First hits of N rays: distance (in ray-direction units; inf = none), unit normal,
    albedo, reflectivity and instance id (0 = static)."""

    distance: np.ndarray      # N float32
    normal: np.ndarray        # N x 3 float32
    albedo: np.ndarray        # N x 3 float32
    reflectivity: np.ndarray  # N float32
    instance: np.ndarray      # N int32


def _rays(origins: np.ndarray, directions: np.ndarray) -> o3d.core.Tensor:
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = directions
    return o3d.core.Tensor.from_numpy(rays)


def cast_static(scene: StaticScene, origins: np.ndarray, directions: np.ndarray) -> Hits:
    """Cast rays against the static corridor; albedo from the procedural materials."""
    result = scene.raycasting.cast_rays(_rays(origins, directions))
    # Copies: the hits are overwritten in place by nearer dynamic hits later.
    distance = result["t_hit"].numpy().copy()
    primitive = result["primitive_ids"].numpy()
    normal = result["primitive_normals"].numpy().copy()
    hit = np.isfinite(distance)
    everything = bool(hit.all())  # the usual case indoors: skip the masking
    safe_primitive = primitive if everything else np.where(hit, primitive, 0)
    material = scene.triangle_material[safe_primitive]
    if not everything:
        material[~hit] = 0
    safe_distance = distance if everything else np.where(hit, distance, 0.0).astype(np.float32)
    points = origins + directions * safe_distance[:, None]
    albedo = static_albedo(material, points)
    return Hits(distance, normal, albedo, REFLECTIVITY[material], np.zeros(len(distance), dtype=np.int32))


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

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance N, normal N x 3, primitive id N) of rays against the dynamic objects."""
        if self._scene is None or len(directions) == 0:
            return (np.full(len(directions), np.inf, dtype=np.float32), np.zeros((len(directions), 3), np.float32),
                    np.zeros(len(directions), dtype=np.int64))
        result = self._scene.cast_rays(_rays(origins, directions))
        return (result["t_hit"].numpy(), result["primitive_normals"].numpy(),
                result["primitive_ids"].numpy().astype(np.int64))


def cast_dynamic(hits: Hits, dynamic: DynamicScene, rows: np.ndarray, origins: np.ndarray,
                 directions: np.ndarray) -> None:
    """Cast the rays ``rows`` of ``hits`` against ``dynamic``; where nearer, overwrite ``hits`` in place.

    ``origins`` is one origin (3) or one per row (len(rows) x 3); ``directions`` one per row.
    """
    if dynamic.empty or len(rows) == 0:
        return
    distance, normal, primitive = dynamic.cast(origins, directions)
    nearer = np.isfinite(distance) & (distance < hits.distance[rows])
    if not np.any(nearer):
        return
    target = rows[nearer]
    triangle = primitive[nearer]
    snap = dynamic.snapshot
    hits.distance[target] = distance[nearer]
    hits.normal[target] = normal[nearer]
    hits.albedo[target] = snap.albedo[triangle]
    hits.reflectivity[target] = snap.reflectivity[triangle]
    hits.instance[target] = snap.instance[triangle]
