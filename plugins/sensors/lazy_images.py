"""Camera views whose image files are decoded when first looked at, not when the frame is read.

A run without a detector (and without rerun's images) never uses a frame's
colour or depth image: decoding two 640x480 PNGs is then most of what reading a
frame costs. :class:`LazyCameraView` is a :class:`~dynfilter.types.CameraView`
(same fields, same behaviour) whose ``image`` and ``depth`` are decoded on first
access, once (thread-safe: the detector may run in another thread than the
removal), and kept. A reader shares one :class:`DecodeDemand` among its views:
once any view has been decoded, something in the run does use the images, and
the reader goes back to decoding them itself (in its read-ahead thread, off the
critical path).

The image size needed for the intrinsics comes from the PNG header (``IHDR``)
without decoding; a PNG whose data is corrupt behind a valid header is reported when
its image is first used (the reader's decode raises ``CorruptFrame`` naming the file,
and the run skips or stops on that frame by ``[pipeline] on_corrupt_frame``).
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dynfilter.api import CameraIntrinsics, CameraView

__all__ = ["DecodeDemand", "LazyCameraView", "PNG_GREYSCALE", "png_header", "png_size"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_header(path: Path) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG file's IHDR chunk, or None when it is not a PNG."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(26)
    except OSError:
        return None
    if len(head) < 26 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", head[16:24])
    if width == 0 or height == 0:
        return None
    return int(width), int(height), head[24], head[25]


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG file's header, or None when it is not a PNG with an IHDR chunk first."""
    header = png_header(path)
    return None if header is None else header[:2]


#: PNG colour type of a single-channel (greyscale) image.
PNG_GREYSCALE = 0


class DecodeDemand:
    """Whether any view of a reader has had its images used (then the reader decodes eagerly)."""

    def __init__(self):
        self.wanted = False


class LazyCameraView(CameraView):
    """A CameraView whose ``image`` and ``depth`` come from ``decode()`` on first access.

    ``decode`` returns ``(image, depth)`` (depth may be None). Built with ``image``
    given (e.g. by ``dataclasses.replace``), it is an ordinary, already decoded view.
    """

    def __init__(
        self,
        name: str,
        image: np.ndarray | None = None,
        intrinsics: CameraIntrinsics | None = None,
        T_camera_lidar: np.ndarray | None = None,
        timestamp: float = 0.0,
        depth: np.ndarray | None = None,
        gt_instance_ids: np.ndarray | None = None,
        *,
        decode: Callable[[], tuple[np.ndarray, np.ndarray | None]] | None = None,
        demand: DecodeDemand | None = None,
    ):
        self.name, self.intrinsics, self.T_camera_lidar = name, intrinsics, T_camera_lidar
        self.timestamp, self.gt_instance_ids = timestamp, gt_instance_ids
        self._image, self._depth = image, depth
        self._decode = decode if image is None else None
        self._demand = demand
        self._lock = threading.Lock()

    @property
    def decoded(self) -> bool:
        """Whether the images are in memory (False until first used)."""
        return self._decode is None

    def _load(self) -> None:
        with self._lock:
            if self._decode is None:
                return
            self._image, self._depth = self._decode()
            self._decode = None
            if self._demand is not None:
                self._demand.wanted = True

    @property
    def image(self) -> np.ndarray:
        if self._decode is not None:
            self._load()
        return self._image

    @image.setter
    def image(self, value: np.ndarray) -> None:
        self._image, self._decode = value, None

    @property
    def depth(self) -> np.ndarray | None:
        if self._decode is not None:
            self._load()
        return self._depth

    @depth.setter
    def depth(self, value: np.ndarray | None) -> None:
        if self._decode is not None:
            self._load()
        self._depth = value

    def __getstate__(self) -> dict:
        self._load()
        state = dict(self.__dict__)
        state.pop("_lock")
        state["_demand"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
