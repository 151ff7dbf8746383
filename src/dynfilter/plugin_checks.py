"""What the core checks in every value a backend plugin returns, before anything sees it.

A pose must be a finite 4 x 4 rigid transform (a rotation within
:data:`dynfilter.geometry.RIGID_TOLERANCE`, determinant +1, last row 0 0 0 1); a map
must be N x 3 finite points. A value that is not is a :class:`~dynfilter.errors.PluginError` naming the plugin and its
distribution; it is never written to the outputs.
"""

from __future__ import annotations

import numpy as np

from .errors import PluginError
from .geometry import RIGID_TOLERANCE, rigid_transform, rigidity_error

__all__ = ["checked_pose", "checked_map"]


def _who(entry) -> str:
    if entry is None:  # a backend given to the engine directly (tests, benchmarks)
        return "the backend"
    return f"backend {entry.name!r} (from {entry.distribution} {entry.version})"


def checked_pose(pose, entry, frame_index: int) -> np.ndarray:
    """``pose`` as an exactly rigid float64 4 x 4 (rounding removed) when it is a finite rigid
    transform, else a PluginError."""
    array = np.asarray(pose, dtype=np.float64)
    problem = None
    if array.shape != (4, 4):
        problem = f"a pose of shape {array.shape}, expected 4 x 4"
    elif not np.isfinite(array).all():
        problem = "a pose with non-finite values (NaN or infinity)"
    elif not np.allclose(array[3], (0.0, 0.0, 0.0, 1.0), atol=RIGID_TOLERANCE):
        problem = f"a pose whose last row is {array[3].tolist()}, expected [0, 0, 0, 1]"
    elif rigidity_error(array) > RIGID_TOLERANCE:
        problem = (
            f"a pose that is not rigid (|R^T R - I|, |det R - 1| up to {rigidity_error(array):.3g}; "
            f"tolerance {RIGID_TOLERANCE:g})"
        )
    if problem is not None:
        raise PluginError(
            f"{_who(entry)} returned {problem} for frame {frame_index}; nothing of that frame is "
            f"written (the outputs cover the frames before it)"
        )
    return rigid_transform(array)


def checked_map(points, entry) -> np.ndarray:
    """``points`` when they are N x 3 and finite, else a PluginError."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise PluginError(f"{_who(entry)} returned a map of shape {array.shape}, expected N x 3")
    if array.dtype.kind not in "fiu":
        raise PluginError(f"{_who(entry)} returned a map of {array.dtype} values, expected numbers (float)")
    if not np.isfinite(array).all():
        bad = int((~np.isfinite(array).all(axis=1)).sum())
        raise PluginError(
            f"{_who(entry)} returned a map with {bad} non-finite points (of {len(array)}); the map is not written"
        )
    return array
