"""Surface materials of the static corridor: textured albedo and LiDAR reflectivity.

The textures (floor tiles with grout, mottled walls with a baseboard and a rail,
ceiling panels with lamps, wood-grain doors with handles, cabinet drawers) and
the light pools under the ceiling lamps exist so that camera images are not
flat: a detector and a human looking at them see a plausible indoor corridor.

Each material's texture is baked once into a 4 m x 4 m tile (1 cm texels, the
corridor's features repeat on a 4 m grid) and looked up with one gather per
frame: floors and ceilings by (x, y), walls by (x + y, z).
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
REFLECTIVITY = np.array([value[1] for value in MATERIALS.values()], dtype=np.float32)
_HORIZONTAL = np.array([name in ("floor", "ceiling") for name in MATERIALS])

_TILE = 4.0  # m, the period of every texture
_TEXELS = 400  # per tile side (1 cm)
_K = 2 * np.pi / _TILE  # sines of k * _K repeat seamlessly on the tile


def _light_pools(along: np.ndarray) -> np.ndarray:
    """Brighter under the ceiling lamps (at 2 m mod 4 m along the corridor), darker between."""
    return 0.86 + 0.14 * np.cos(_K * (along - 2.0))


def _factor(name: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The brightness pattern of material ``name`` at texture coordinates (u, v) in metres."""
    if name == "floor":
        checker = (np.floor(u / 0.5) + np.floor(v / 0.5)) % 2
        grout = (np.abs((u / 0.5) % 1.0 - 0.5) > 0.47) | (np.abs((v / 0.5) % 1.0 - 0.5) > 0.47)
        return (0.92 + 0.12 * checker) * np.where(grout, 0.6, 1.0) * _light_pools(u + v)
    if name == "wall":
        mottle = (
            1.0 + 0.04 * np.sin(2 * _K * u + 0.9 * v) + 0.03 * np.sin(5 * _K * u - 3.1 * v) + 0.02 * np.sin(13.0 * v)
        )
        mottle = np.where(v < 0.12, 0.35, np.where((v > 0.95) & (v < 1.02), 0.7, mottle))
        return mottle * _light_pools(u)
    if name == "ceiling":
        seams = (np.abs((u / 0.5) % 1.0 - 0.5) > 0.46) | (np.abs((v / 0.5) % 1.0 - 0.5) > 0.46)

        def near(value, offset, half):
            return np.abs((value - offset + 2.0) % 4.0 - 2.0) < half

        lamp = (near(u, 2.0, 0.3) & near(v, 0.0, 0.25)) | (near(u, 0.0, 0.25) & near(v, 2.0, 0.3))
        return np.where(lamp, 1.6, np.where(seams, 0.8, 1.0))
    if name == "door":
        grain = 1.0 + 0.06 * np.sin(240 * _K * u + 2.0 * np.sin(3.0 * v)) + 0.04 * np.sin(68 * _K * u)
        handle = (np.abs(v - 1.0) < 0.04) & (np.abs((u % 1.0) - 0.85) < 0.06)
        return np.where(handle, 1.8, grain) * _light_pools(u)
    if name == "cabinet":
        drawer_gap = np.abs((v / 0.45) % 1.0 - 0.5) > 0.46
        return np.where(drawer_gap, 0.45, 1.0 + 0.03 * np.sin(36 * _K * u)) * _light_pools(u)
    if name == "pillar":
        return (1.0 + 0.05 * np.sin(7.0 * v + 12 * _K * u)) * _light_pools(u)
    return np.zeros_like(u)


def _bake() -> np.ndarray:
    """materials x texels x texels x 3 float32: the albedo tiles, indexed [material, v, u]."""
    centres = (np.arange(_TEXELS) + 0.5) * (_TILE / _TEXELS)
    u, v = np.meshgrid(centres, centres)
    tiles = np.empty((len(MATERIALS), _TEXELS, _TEXELS, 3), dtype=np.float32)
    for index, (name, (albedo, _)) in enumerate(MATERIALS.items()):
        tiles[index] = np.clip(np.asarray(albedo) * _factor(name, u, v)[..., None], 0.0, 1.0)
    return tiles


# uint8 (3.4 MB rather than 13 MB): the per-pixel gather is bound by memory traffic.
_TILES = np.round(_bake() * 255.0).astype(np.uint8).reshape(-1, 3)  # rows: (material * texels + v) * texels + u


def static_albedo(material: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """N x 3 uint8 albedo (0..255) of static hits of ``material`` (N int) at world points (x, y, z)."""
    horizontal = _HORIZONTAL[material]
    u = np.where(horizontal, x, x + y)  # along any axis-aligned wall, x + y runs along it
    v = np.where(horizontal, y, z)
    scale = np.float32(_TEXELS / _TILE)
    # Offset by whole tiles so that truncation towards zero is a floor for negative coordinates.
    offset = np.float32(_TEXELS * 1000)
    iu = (u * scale + offset).astype(np.int32) % _TEXELS
    iv = (v * scale + offset).astype(np.int32) % _TEXELS
    iv += material.astype(np.int32) * _TEXELS
    iv *= _TEXELS
    iv += iu
    return np.take(_TILES, iv, axis=0)
