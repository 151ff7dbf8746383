"""Point-cloud helpers shared by the core and plugins: voxel grids and a bounded voxel map."""

from __future__ import annotations

import numpy as np

__all__ = ["voxel_keys", "voxel_downsample_indices", "VoxelMap"]

# Voxel coordinates are packed into one int64: 21 bits per axis, offset to be positive.
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 key per point naming its voxel (a cube of ``voxel_size`` metres)."""
    cells = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64) + _OFFSET
    cells &= _MASK
    return (cells[:, 0] << (2 * _BITS)) | (cells[:, 1] << _BITS) | cells[:, 2]


def voxel_downsample_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices of one representative point per voxel (the first in input order), sorted.

    Indices rather than new points, so that whoever downsamples can always map a
    result back onto the full input.
    """
    if len(points) == 0 or voxel_size <= 0:
        return np.arange(len(points), dtype=np.int64)
    _, first = np.unique(voxel_keys(points, voxel_size), return_index=True)
    return np.sort(first).astype(np.int64)


class VoxelMap:
    """A map with at most one point per voxel: memory bounded by the mapped volume.

    Points already covered by a voxel are not added again, so a robot standing
    still does not grow the map. ``max_points`` (optional) bounds it further by
    dropping the voxels farthest from the last inserted origin.
    """

    def __init__(self, voxel_size: float, max_points: int | None = None):
        self.voxel_size = float(voxel_size)
        self.max_points = max_points
        self._keys = np.empty(0, dtype=np.int64)  # sorted
        self._points = np.empty((0, 3), dtype=np.float32)  # in the order of _keys

    def __len__(self) -> int:
        return len(self._keys)

    def insert(self, points_map: np.ndarray, origin: np.ndarray | None = None) -> None:
        """Add points (map frame); only those in voxels not yet occupied are kept."""
        if len(points_map) == 0:
            return
        points_map = np.asarray(points_map, dtype=np.float32)
        keys = voxel_keys(points_map, self.voxel_size)
        keys, first = np.unique(keys, return_index=True)
        new = ~np.isin(keys, self._keys, assume_unique=True)
        keys, points = keys[new], points_map[first[new]]
        all_keys = np.concatenate([self._keys, keys])
        order = np.argsort(all_keys, kind="stable")
        self._keys = all_keys[order]
        self._points = np.concatenate([self._points, points])[order]
        if self.max_points is not None and len(self._keys) > self.max_points:
            centre = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
            distance = np.linalg.norm(self._points - centre, axis=1)
            keep = np.sort(np.argsort(distance, kind="stable")[: self.max_points])
            self._keys, self._points = self._keys[keep], self._points[keep]

    def points(self) -> np.ndarray:
        """The map's points, M x 3 float32 (a copy)."""
        return self._points.copy()
