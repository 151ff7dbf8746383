"""The frame source: the one place that iterates a sensor and decides what a corrupt frame does.

Sensors say what they have (:mod:`dynfilter.providers`): a :class:`RecordedSensor` has a
length and reads frame ``i`` (raising :class:`~dynfilter.errors.CorruptFrame` when frame
``i`` exists but cannot be read); a :class:`LiveSensor` yields frames, and a
``CorruptFrame`` in the place of one it could not read. The core owns the policy:

- recorded sensors are read ``read(0) .. read(len - 1)`` in a background thread a few
  frames ahead (decoding PNGs, depth, point files and bag messages is I/O and C code that
  releases the GIL, so frame k+1 is decoded while the pipeline works on frame k);
- ``[pipeline] on_corrupt_frame``: ``"skip"`` logs the frame and counts it in
  :attr:`FrameSource.skipped` as ``(index, reason)``; ``"error"`` raises its error at its
  place in the sequence (the frames before it come out first);
- a recording none of whose frames can be read is an :class:`~dynfilter.errors.InputError`;
- ``max_frames`` stops after that many frames; each frame's read time (ms: the wait for
  it, with read-ahead) is measured for the pipeline's ``read`` stage.
"""

from __future__ import annotations

import functools
import logging
import os
import queue
import threading
import time
from collections.abc import Iterator
from typing import Literal

from .errors import CorruptFrame, InputError, UserError
from .types import Frame

__all__ = [
    "FrameSource",
    "is_recorded",
    "sensor_items",
    "prefetched",
    "read_ahead_depth",
    "RecordedFrames",
    "frame_reader",
    "CORRUPT_FRAME_POLICIES",
    "READ_AHEAD_FRAMES",
    "READ_AHEAD_ENV",
]

log = logging.getLogger("dynfilter.frames")

CorruptFramePolicy = Literal["skip", "error"]
CORRUPT_FRAME_POLICIES: tuple[str, ...] = ("skip", "error")
#: Frames decoded ahead of the consumer: one in hand, one being decoded is enough to hide decoding
#: behind a stage that is slower than it; more only holds more images in memory.
READ_AHEAD_FRAMES = 2
#: ``DYNFILTER_READ_AHEAD=0`` reads in the consumer's thread (e.g. to profile the decoding itself).
READ_AHEAD_ENV = "DYNFILTER_READ_AHEAD"

_DONE = object()


def is_recorded(sensor) -> bool:
    """Whether the sensor is a :class:`~dynfilter.providers.RecordedSensor` (``len()`` and ``read(i)``)."""
    return callable(getattr(sensor, "read", None)) and hasattr(sensor, "__len__")


def sensor_items(sensor) -> Iterator[Frame | CorruptFrame]:
    """The sensor's frames in order, with a :class:`CorruptFrame` (its ``index`` set) in the place of each
    frame that cannot be read. No policy here: that is :class:`FrameSource`'s."""
    if is_recorded(sensor):
        for index in range(len(sensor)):
            try:
                yield sensor.read(index)
            except CorruptFrame as error:
                if error.index is None:
                    error.index = index
                yield error
        return
    for item in sensor.frames():
        if isinstance(item, CorruptFrame) and item.index is None:
            raise TypeError(f"{type(sensor).__name__}.frames() yielded a CorruptFrame without its index: {item}")
        yield item


def read_ahead_depth() -> int:
    """Frames to read ahead: ``DYNFILTER_READ_AHEAD`` when set, else :data:`READ_AHEAD_FRAMES`."""
    setting = os.environ.get(READ_AHEAD_ENV, "").strip()
    if setting and not setting.isdigit():
        raise UserError(
            f"environment variable {READ_AHEAD_ENV}={setting!r}: expected a whole number of "
            f"frames to read ahead (0: read in the caller's thread)"
        )
    return int(setting) if setting else READ_AHEAD_FRAMES


class _Raised:
    """An exception of the producer, to be raised in the consumer."""

    def __init__(self, error: BaseException):
        self.error = error


def prefetched(items: Iterator, depth: int = READ_AHEAD_FRAMES, name: str = "dynfilter-read-ahead") -> Iterator:
    """Yield the items of ``items`` in order, produced by a daemon thread up to ``depth`` items ahead.

    Whatever the producer raises is raised in the consumer at the same position in the
    sequence. Closing the consumer's iterator (a run stopped early, ``max_frames``) stops
    the thread and closes ``items`` there (its own cleanup, e.g. open bag readers, runs there).
    """
    if depth <= 0:
        yield from items
        return
    ready: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                ready.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(item):
                    return
            put(_DONE)
        except BaseException as error:  # handed over, raised in the consumer
            put(_Raised(error))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    worker = threading.Thread(target=produce, name=name, daemon=True)
    worker.start()
    try:
        while True:
            item = ready.get()
            if item is _DONE:
                return
            if isinstance(item, _Raised):
                raise item.error
            yield item
    finally:
        stop.set()
        worker.join(timeout=5.0)


class FrameSource:
    """A sensor's usable frames, by the one corrupt-frame policy; iterate for ``(frame, read_ms)``.

    ``name`` names the input in the every-frame-is-corrupt error (default: the sensor's
    ``path`` or ``root``). ``read_ahead`` is the number of frames a recorded sensor is read
    ahead in a thread (default :func:`read_ahead_depth`; live sensors are read in the
    caller's thread: their frames arrive in real time and they have receive threads of their
    own). ``skipped`` holds ``(index, reason)`` of the frames skipped so far in the current pass.
    """

    def __init__(
        self,
        sensor,
        *,
        on_corrupt_frame: CorruptFramePolicy = "skip",
        max_frames: int | None = None,
        read_ahead: int | None = None,
        name: str | None = None,
    ):
        if on_corrupt_frame not in CORRUPT_FRAME_POLICIES:
            raise ValueError(f"on_corrupt_frame must be one of {CORRUPT_FRAME_POLICIES}, got {on_corrupt_frame!r}")
        self.sensor = sensor
        self.on_corrupt_frame = on_corrupt_frame
        self.max_frames = max_frames
        self.recorded = is_recorded(sensor)
        self.read_ahead = (read_ahead_depth() if read_ahead is None else read_ahead) if self.recorded else 0
        self.name = name or str(getattr(sensor, "path", None) or getattr(sensor, "root", None) or type(sensor).__name__)
        self.skipped: list[tuple[int, str]] = []
        self.frames_read = 0

    def __len__(self) -> int:
        """Frames the source will give at most (the recording's, capped by ``max_frames``)."""
        total = len(self.sensor)
        return total if self.max_frames is None else min(total, self.max_frames)

    def __iter__(self) -> Iterator[tuple[Frame, float]]:
        self.skipped, self.frames_read = [], 0  # each pass reads the sensor from its start
        items = prefetched(
            sensor_items(self.sensor), self.read_ahead, name=f"dynfilter-read-{type(self.sensor).__name__}"
        )
        try:
            start = time.perf_counter()  # a skipped frame's reading counts in the next frame's read time
            while self.max_frames is None or self.frames_read < self.max_frames:
                try:
                    item = next(items)
                except StopIteration:
                    break
                if isinstance(item, CorruptFrame):
                    self.corrupt(item)
                    continue
                self.frames_read += 1
                yield item, (time.perf_counter() - start) * 1000.0
                start = time.perf_counter()
        finally:
            items.close()
        if self.frames_read == 0 and self.skipped:
            raise InputError(f"{self.name}: every frame is corrupt; first: {self.skipped[0][1]}")

    def frames(self) -> Iterator[Frame]:
        """The frames alone (without their read times)."""
        for frame, _ in self:
            yield frame

    def corrupt(self, error: CorruptFrame) -> None:
        """Skip (and log) or raise a corrupt frame, by the policy; the driver also hands over the frames
        found corrupt after they were read (an image decoded on first use)."""
        if self.on_corrupt_frame == "error":
            raise error
        log.warning("frame %d skipped: %s", error.index, error)
        self.skipped.append((error.index, str(error)))


def frame_reader(read):
    """Decorator for a recorded sensor's ``read(i)``: an :class:`~dynfilter.errors.InputError` about
    frame ``i`` (a damaged file of that frame) becomes a :class:`CorruptFrame` for it, which the
    core skips or stops on by ``[pipeline] on_corrupt_frame``."""

    @functools.wraps(read)
    def checked_read(self, index: int) -> Frame:
        try:
            return read(self, index)
        except CorruptFrame:
            raise
        except InputError as error:
            raise CorruptFrame(str(error), index=index) from error

    return checked_read


class RecordedFrames:
    """``frames()`` for a :class:`~dynfilter.providers.RecordedSensor`: its frames through a
    :class:`FrameSource` (read ahead, corrupt frames skipped and logged).

    For code that iterates a recording outside a run (evaluation, tests, benchmarks): the
    same policy as a run with ``on_corrupt_frame = "skip"``, not a second one. A run uses a
    FrameSource of its own, configured from ``[pipeline]``.
    """

    def frames(self) -> Iterator[Frame]:
        return FrameSource(self).frames()
