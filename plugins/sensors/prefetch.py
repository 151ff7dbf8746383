"""Read ahead: a recorded sensor's frames decoded in a background thread, a few frames ahead.

Decoding a frame (PNG images, 16-bit depth, point files, bag messages) is I/O and
C code that releases the GIL (OpenCV, NumPy), so running the sensor's own
``frames()`` generator in a thread lets frame k+1 be decoded while the pipeline
detects, removes and registers frame k: the pipeline's ``read`` stage becomes the
time to take a ready frame off a queue.

The generator runs unchanged, only in another thread: frames come out in the same
order, with the same contents, and whatever it raises (a corrupt frame with
``on_corrupt_frame = "error"``, an unreadable folder) is raised in the consumer at
the same position in the sequence. Closing the consumer's iterator (a run stopped
early, ``max_frames``) stops the thread and closes the sensor's generator there.
"""

from __future__ import annotations

import functools
import os
import queue
import threading
from collections.abc import Callable, Iterator

from dynfilter.errors import UserError

__all__ = ["read_ahead", "prefetched", "READ_AHEAD_FRAMES", "READ_AHEAD_ENV"]

#: Frames decoded ahead of the consumer: one in hand, one being decoded is enough to hide decoding
#: behind a stage that is slower than it; more only holds more images in memory.
READ_AHEAD_FRAMES = 2
#: ``DYNFILTER_READ_AHEAD=0`` reads in the consumer's thread (e.g. to profile the decoding itself).
READ_AHEAD_ENV = "DYNFILTER_READ_AHEAD"

_DONE = object()


class _Raised:
    """An exception of the producer, to be raised in the consumer."""

    def __init__(self, error: BaseException):
        self.error = error


def prefetched(frames: Iterator, depth: int = READ_AHEAD_FRAMES, name: str = "dynfilter-read-ahead") -> Iterator:
    """Yield the items of ``frames`` in order, produced by a daemon thread up to ``depth`` items ahead."""
    if depth <= 0:
        yield from frames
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
            for item in frames:
                if not put(item):
                    return
            put(_DONE)
        except BaseException as error:  # handed over, raised in the consumer
            put(_Raised(error))
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()  # in this thread: the generator's own cleanup (open bag readers) runs here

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


def read_ahead(method: Callable[..., Iterator]) -> Callable[..., Iterator]:
    """Decorate a sensor's ``frames`` generator method so that it runs in a read-ahead thread."""

    @functools.wraps(method)
    def frames(self, *args, **kwargs):
        setting = os.environ.get(READ_AHEAD_ENV, "").strip()
        if setting and not setting.isdigit():
            raise UserError(
                f"environment variable {READ_AHEAD_ENV}={setting!r}: expected a whole number of "
                f"frames to read ahead (0: read in the caller's thread)"
            )
        depth = int(setting) if setting else READ_AHEAD_FRAMES
        return prefetched(method(self, *args, **kwargs), depth, name=f"dynfilter-read-{type(self).__name__}")

    return frames
