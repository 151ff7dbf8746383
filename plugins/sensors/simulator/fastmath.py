"""Rotations of tall N x 3 arrays without BLAS.

A BLAS matmul on an N x 3 array is slow here when Open3D's worker threads and
BLAS's compete for the two cores (measured 10x slower after a raycast); written
out by columns it costs a few elementwise passes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotate", "transform"]


def rotate(vectors: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``vectors @ rotation.T`` (N x 3), in the dtype of ``vectors``."""
    r = np.asarray(rotation).astype(vectors.dtype)
    out = np.empty(vectors.shape, dtype=vectors.dtype)
    x, y, z = vectors[:, 0], vectors[:, 1], vectors[:, 2]
    for row in range(3):
        np.multiply(x, r[row, 0], out=out[:, row])
        out[:, row] += y * r[row, 1]
        out[:, row] += z * r[row, 2]
    return out


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``T_a_b`` applied to N x 3 points in b (float64 maths), as float32."""
    out = rotate(np.asarray(points, dtype=np.float64), T[:3, :3])
    out += T[:3, 3]
    return out.astype(np.float32)
