"""Reading and detection one frame ahead, in a worker thread.

With ``[pipeline] overlap = true`` (the default on two or more cores) the next frame
is read and detected in a worker thread while the engine removes and registers the
current one (onnxruntime and the C++ backends release the GIL). Frames come out in
order, so the results are those of a sequential run.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from .errors import CorruptFrame
from .types import Detection, Frame

__all__ = ["Prepared", "prepared_frames", "handed_over", "WORKER_STOP_WAIT_S"]

#: How long an interrupted run waits for the read-and-detect worker to finish its frame (seconds);
#: a slower detector is left to finish in its (daemon) thread while the run ends.
WORKER_STOP_WAIT_S = 0.2


@dataclass
class Prepared:
    """A frame read and detected (possibly ahead, in the worker thread), with both stages' ms."""

    frame: Frame
    detections: list[Detection]
    timings_ms: dict[str, float]
    #: The frame turned out corrupt when detected (an image decoded on first use was damaged).
    corrupt: CorruptFrame | None = None


def prepared_frames(
    frames: Iterator[tuple[Frame, float]], detect: Callable[[Frame], list[Detection]], *, overlap: bool
) -> Iterator[Prepared]:
    """``(frame, read_ms)`` pairs read and detected, in order: in this thread, or one frame ahead in a worker."""
    if not overlap:
        yield from (_prepare(frame, detect, read_ms) for frame, read_ms in frames)
        return
    ahead: queue.Queue = queue.Queue(maxsize=2)
    stop = threading.Event()
    done = object()

    def work():
        try:
            for frame, read_ms in frames:
                if stop.is_set():
                    return
                ahead.put(_prepare(frame, detect, read_ms))
            ahead.put(done)
        except BaseException as error:  # handed to the main thread, raised there
            ahead.put(error)

    worker = threading.Thread(target=work, name="dynfilter-read-detect", daemon=True)
    worker.start()
    try:
        yield from handed_over(ahead, done)
    finally:
        stop.set()
        # Unblock a worker waiting on a full queue, but never wait for a busy detector:
        # an interrupted run ends now; the daemon worker ends with its frame or the process.
        deadline = time.monotonic() + WORKER_STOP_WAIT_S
        while worker.is_alive() and time.monotonic() < deadline:
            try:
                ahead.get(timeout=0.05)
            except queue.Empty:
                pass
        while True:
            try:
                ahead.get_nowait()
            except queue.Empty:
                break


def handed_over(items: queue.Queue, end) -> Iterator:
    """What a worker thread puts on ``items``, in order, until it puts ``end``; an exception it
    puts there is raised here, in the consumer's thread."""
    while True:
        item = items.get()
        if item is end:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


def _prepare(frame: Frame, detect, read_ms: float) -> Prepared:
    start = time.perf_counter()
    try:
        detections, corrupt = detect(frame), None
    except CorruptFrame as error:  # handed over in order, for the driver's corrupt-frame policy
        detections, corrupt = [], error
    return Prepared(frame, detections, {"read": read_ms, "detect": (time.perf_counter() - start) * 1000.0}, corrupt)
