"""Surface materials of the static corridor: albedo with procedural texture, LiDAR reflectivity.

The textures (floor tiles, wall mottling and baseboards, ceiling panels, wood
grain, cabinet drawers) exist so that camera images are not flat: a detector
and a human looking at them see a plausible indoor corridor.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MATERIALS", "MATERIAL_INDEX", "REFLECTIVITY", "static_albedo"]

#: name -> (albedo RGB in 0..1, LiDAR reflectivity 0..1)
MATERIALS: dict[str, tuple[tuple[float, float, float], float]] = {
    "air": ((0.0, 0.0, 0.0), 0.0),
    "wall": ((0.80, 0.78, 0.72), 0.55),
    "floor": ((0.55, 0.53, 0.50), 0.35),
    "ceiling": ((0.88, 0.88, 0.86), 0.60),
    "door": ((0.52, 0.34, 0.20), 0.40),
    "pillar": ((0.66, 0.66, 0.68), 0.50),
    "cabinet": ((0.30, 0.40, 0.52), 0.70),
}
MATERIAL_INDEX = {name: index for index, name in enumerate(MATERIALS)}
_ALBEDO = np.array([value[0] for value in MATERIALS.values()], dtype=np.float32)
REFLECTIVITY = np.array([value[1] for value in MATERIALS.values()], dtype=np.float32)


def static_albedo(material: np.ndarray, points: np.ndarray) -> np.ndarray:
    """N x 3 float32 albedo of static hits of ``material`` (N int) at world ``points`` (N x 3)."""
    albedo = _ALBEDO[material].copy()
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    along = x + y  # a coordinate along any axis-aligned wall
    factor = np.ones(len(material), dtype=np.float32)

    floor = material == MATERIAL_INDEX["floor"]
    if np.any(floor):
        fx, fy = x[floor], y[floor]
        checker = ((np.floor(fx / 0.5) + np.floor(fy / 0.5)) % 2).astype(np.float32)
        grout = (np.abs((fx / 0.5) % 1.0 - 0.5) > 0.47) | (np.abs((fy / 0.5) % 1.0 - 0.5) > 0.47)
        factor[floor] = (0.92 + 0.12 * checker) * np.where(grout, 0.6, 1.0)

    wall = material == MATERIAL_INDEX["wall"]
    if np.any(wall):
        a, h = along[wall], z[wall]
        mottle = 0.04 * np.sin(1.7 * a + 0.9 * h) + 0.03 * np.sin(5.3 * a - 3.1 * h) + 0.02 * np.sin(13.0 * h)
        factor[wall] = 1.0 + mottle
        baseboard = h < 0.12
        rail = (h > 0.95) & (h < 1.02)
        factor[wall] = np.where(baseboard, 0.35, np.where(rail, 0.7, factor[wall]))

    ceiling = material == MATERIAL_INDEX["ceiling"]
    if np.any(ceiling):
        cx, cy = x[ceiling], y[ceiling]
        seams = (np.abs((cx / 0.6) % 1.0 - 0.5) > 0.46) | (np.abs((cy / 0.6) % 1.0 - 0.5) > 0.46)
        # Lamp panels every 4 m on the centre line of either leg (legs run on the 4 m grid).
        def near(value, offset, half):
            return np.abs((value - offset + 2.0) % 4.0 - 2.0) < half
        lamp = (near(cx, 2.0, 0.3) & near(cy, 0.0, 0.25)) | (near(cx, 0.0, 0.25) & near(cy, 2.0, 0.3))
        factor[ceiling] = np.where(lamp, 1.6, np.where(seams, 0.8, 1.0))

    door = material == MATERIAL_INDEX["door"]
    if np.any(door):
        a, h = along[door], z[door]
        grain = 0.06 * np.sin(60.0 * a + 2.0 * np.sin(3.0 * h)) + 0.04 * np.sin(17.0 * a)
        handle = (np.abs(h - 1.0) < 0.04) & (np.abs((a % 1.0) - 0.85) < 0.06)
        factor[door] = np.where(handle, 1.8, 1.0 + grain)

    cabinet = material == MATERIAL_INDEX["cabinet"]
    if np.any(cabinet):
        h = z[cabinet]
        drawer_gap = np.abs((h / 0.45) % 1.0 - 0.5) > 0.46
        factor[cabinet] = np.where(drawer_gap, 0.45, 1.0 + 0.03 * np.sin(9.0 * along[cabinet]))

    pillar = material == MATERIAL_INDEX["pillar"]
    if np.any(pillar):
        factor[pillar] = 1.0 + 0.05 * np.sin(7.0 * z[pillar] + 3.0 * along[pillar])

    return np.clip(albedo * factor[:, None], 0.0, 1.0).astype(np.float32)
