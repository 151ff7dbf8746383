"""Point-cloud helpers shared by the core and plugins: voxel grids and a bounded voxel map."""

from __future__ import annotations

import numpy as np

__all__ = [
    "voxel_cells",
    "cell_keys",
    "voxel_keys",
    "voxel_downsample_indices",
    "unique_keys_first",
    "column_min",
    "column_max",
    "VoxelMap",
]

# Voxel coordinates are packed into one int64: 21 bits per axis, offset to be positive.
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_cells(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Each point's voxel (a cube of ``voxel_size`` metres) as N x 3 int64 cell coordinates."""
    return np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)


def cell_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 key per row of :func:`voxel_cells`' cells naming that voxel."""
    cells = cells + _OFFSET
    cells &= _MASK
    return (cells[:, 0] << (2 * _BITS)) | (cells[:, 1] << _BITS) | cells[:, 2]


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 key per point naming its voxel (a cube of ``voxel_size`` metres)."""
    return cell_keys(voxel_cells(points, voxel_size))


def column_min(values: np.ndarray) -> np.ndarray:
    """``values.min(axis=0)`` of a non-empty N x D array (few columns), the same numbers: NumPy reduces
    such an array along axis 0 row by row, 5-20x slower than one ``reduceat`` segment (docs/speed.md)."""
    return np.minimum.reduceat(values, [0], axis=0)[0]


def column_max(values: np.ndarray) -> np.ndarray:
    """``values.max(axis=0)`` of a non-empty N x D array (see :func:`column_min`)."""
    return np.maximum.reduceat(values, [0], axis=0)[0]


def voxel_downsample_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices of one representative point per voxel (the first in input order), sorted.

    Indices rather than new points, so that whoever downsamples can always map a
    result back onto the full input.
    """
    if len(points) == 0 or voxel_size <= 0:
        return np.arange(len(points), dtype=np.int64)
    _, first = unique_keys_first(voxel_keys(points, voxel_size))
    return np.sort(first)


def unique_keys_first(keys: np.ndarray, bound: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The sorted distinct keys and, for each, the index of its first occurrence (``np.unique``'s
    ``return_index``): the same result, with NumPy's fast unstable sort instead of a stable one
    (the first occurrence is the smallest index of each run of equal keys).

    ``bound``: every key lies in ``[0, bound)``, when the caller knows it. If the index then fits in the
    int64 beside the key, each key is sorted with its index in the low bits (one sort of values instead
    of an argsort and a gather: about half the time)."""
    if len(keys) == 0:
        return keys[:0], np.empty(0, dtype=np.int64)
    bits = int(len(keys) - 1).bit_length()
    if bound is not None and bound <= 1 << (62 - bits):
        packed = np.sort((keys.astype(np.int64) << bits) | np.arange(len(keys), dtype=np.int64))
        sorted_keys = packed >> bits
        starts = np.flatnonzero(np.concatenate(([True], sorted_keys[1:] != sorted_keys[:-1])))
        return sorted_keys[starts], packed[starts] & ((1 << bits) - 1)
    order = np.argsort(keys)
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.concatenate(([True], sorted_keys[1:] != sorted_keys[:-1])))
    return sorted_keys[starts], np.minimum.reduceat(order, starts).astype(np.int64)


#: The recent run is merged into the map's main run when it holds this fraction of the main run's voxels.
_MERGE_FRACTION = 0.25


def _occupied(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Which of ``keys`` are in ``sorted_keys`` (binary search: no pass over ``sorted_keys``)."""
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), dtype=bool)
    at = np.searchsorted(sorted_keys, keys)
    return sorted_keys[np.minimum(at, len(sorted_keys) - 1)] == keys


def _merged(keys_a, points_a, keys_b, points_b) -> tuple[np.ndarray, np.ndarray]:
    """Two sorted runs of distinct keys (and their points) as one sorted run."""
    if len(keys_a) == 0:
        return keys_b, points_b
    at = np.searchsorted(keys_a, keys_b)
    return np.insert(keys_a, at, keys_b), np.insert(points_a, at, points_b, axis=0)


class VoxelMap:
    """A map with at most one point per voxel: memory bounded by the mapped volume.

    Points already covered by a voxel are not added again, so a robot standing
    still does not grow the map. ``max_points`` (optional) bounds it further by
    dropping the voxels farthest from the last inserted origin.

    The voxels are kept as two sorted runs: the main one and a recent one, which
    new voxels are merged into; the recent run is merged into the main one when it
    reaches a quarter of it, and when the map is read. An insertion thus costs its
    batch and the recent run, not the whole map (a long run's map has millions of
    voxels), and the points come out in voxel-key order as from a single sorted run.
    """

    def __init__(self, voxel_size: float, max_points: int | None = None):
        self.voxel_size = float(voxel_size)
        self.max_points = max_points
        self._keys = np.empty(0, dtype=np.int64)  # sorted
        self._points = np.empty((0, 3), dtype=np.float32)  # in the order of _keys
        self._recent_keys = np.empty(0, dtype=np.int64)  # sorted, disjoint from _keys
        self._recent_points = np.empty((0, 3), dtype=np.float32)

    def __len__(self) -> int:
        return len(self._keys) + len(self._recent_keys)

    def insert(self, points_map: np.ndarray, origin: np.ndarray | None = None) -> None:
        """Add points (map frame); only those in voxels not yet occupied are kept."""
        if len(points_map) == 0:
            return
        points_map = np.asarray(points_map, dtype=np.float32)
        keys, first = unique_keys_first(voxel_keys(points_map, self.voxel_size))
        new = ~(_occupied(self._keys, keys) | _occupied(self._recent_keys, keys))
        self._recent_keys, self._recent_points = _merged(
            self._recent_keys, self._recent_points, keys[new], points_map[first[new]]
        )
        if self.max_points is not None or len(self._recent_keys) > _MERGE_FRACTION * len(self._keys):
            self._merge_recent()
        if self.max_points is not None and len(self._keys) > self.max_points:
            centre = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
            distance = np.linalg.norm(self._points - centre, axis=1)
            keep = np.sort(np.argsort(distance, kind="stable")[: self.max_points])
            self._keys, self._points = self._keys[keep], self._points[keep]

    def _merge_recent(self) -> None:
        if len(self._recent_keys):
            self._keys, self._points = _merged(self._keys, self._points, self._recent_keys, self._recent_points)
            self._recent_keys, self._recent_points = self._recent_keys[:0], self._recent_points[:0]

    def points(self) -> np.ndarray:
        """The map's points, M x 3 float32 (a copy)."""
        self._merge_recent()
        return self._points.copy()
