"""Open3D, imported where it is first used (not when the CLI, a config or the plugins load).

``o3d`` stands in for the module: its first attribute access imports Open3D. When
that fails (most often the system library ``libusb-1.0.so.0`` is missing: Open3D's
wheel links against it), the error says what to install, as a
:class:`~dynfilter.errors.UserError` (exit 2, no traceback).
"""

from __future__ import annotations

import importlib

from .errors import UserError

__all__ = ["o3d", "load_open3d"]


def load_open3d():
    """The ``open3d`` module, or a UserError saying what to install."""
    try:
        return importlib.import_module("open3d")
    except ImportError as error:
        hint = (
            "install the system library: apt-get install libusb-1.0-0"
            if "libusb" in str(error)
            else "install it: pip install open3d (and, on Debian/Ubuntu, apt-get install libusb-1.0-0)"
        )
        raise UserError(f"Open3D could not be loaded ({error}); {hint}") from error


class _Lazy:
    """An attribute path into Open3D (``o3d``, ``o3d.pipelines.registration``), imported on first use."""

    def __init__(self, path: str = ""):
        self._path = path

    def _target(self):
        target = load_open3d()
        for part in filter(None, self._path.split(".")):
            target = getattr(target, part)
        return target

    def __getattr__(self, name: str):
        return getattr(self._target(), name)

    def lazy(self, path: str) -> _Lazy:
        """A lazy handle on ``o3d.<path>`` (for module-level aliases such as ``reg``)."""
        return _Lazy(f"{self._path}.{path}" if self._path else path)


o3d = _Lazy()
