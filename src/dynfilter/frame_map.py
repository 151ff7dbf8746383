"""The backend's map as the observers get it: fetched once per frame, timed and checked."""

from __future__ import annotations

import time

import numpy as np

from .errors import PluginError
from .plugin_checks import checked_map

__all__ = ["FrameMap"]


class FrameMap:
    """The backend's map for the observers: fetched at most once per frame, and timed.

    The outputs' flush and rerun's map update may fall on the same frame; both get the
    one (read-only) array, and ``fetch_ms`` is the frame's "map" stage.
    """

    def __init__(self, backend, entry=None):
        self._backend, self._entry = backend, entry
        self._points: np.ndarray | None = None
        self.fetch_ms = 0.0
        self._poisoned: str | None = None

    def new_frame(self) -> None:
        self._points, self.fetch_ms = None, 0.0

    def poison(self, reason: str) -> None:
        """The backend returned a bad pose: its map (built with it) is never handed out again."""
        self._poisoned, self._points = reason, None

    def __call__(self) -> np.ndarray:
        if self._poisoned is not None:
            raise PluginError(f"the map is not written: {self._poisoned}")
        if self._points is None:
            start = time.perf_counter()
            points = np.asarray(self._backend.map_points())
            self._points = _freeze(points if self._entry is None else checked_map(points, self._entry))
            self.fetch_ms = (time.perf_counter() - start) * 1000.0
        return self._points


def _freeze(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.setflags(write=False)
    return view
