"""How a run takes Ctrl-C (SIGINT) and SIGTERM: the first stops it, its outputs are always written whole.

* :func:`stop_signals` (the commands ``run``, ``demo``, ``relay``, ``filter``): the first signal stops the
  run (``KeyboardInterrupt``, or :class:`.errors.RunTerminated` for SIGTERM, so that systemd and
  ``docker stop`` get the same orderly stop); later ones are ignored while it writes its outputs.
  A user pressing Ctrl-C five times gets exit 130 and whole outputs, not a traceback from the
  middle of a flush or a process killed by the default action.
* :func:`held_signals` (the driver, :mod:`.pipeline`): a frame counts as processed once every
  observer has seen it, so the summary's frame count, the trajectory, ``removed.npz``, the scans
  and the metrics cover the same frames. A signal arriving in the middle of that hand-over (one
  observer has the frame, the next not yet) is held until it ends, then delivered to the handler
  installed before; more during the same hand-over are held too (an interrupt in the middle of
  a bag part's sqlite set-up lost the whole bag). With ``stopping`` (the final write of the
  outputs), signals are dropped: the run is ending anyway. An observer that hangs is left with
  ``kill -9``, which the warning names; the files then stay at their last flush, whole.

Python only lets the main thread install signal handlers, and delivers signals to the main thread
only; elsewhere (a run in a worker thread) these are no-ops.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from .errors import RunTerminated

__all__ = ["held_signals", "stop_signals", "STOP_SIGNALS"]

log = logging.getLogger("dynfilter.pipeline")

#: The signals a run stops on.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
ALREADY_STOPPING = "already stopping: the outputs are being written (kill -9 abandons them)"
_LAST_TOLD = [-float("inf")]  # when ALREADY_STOPPING was last logged (time.monotonic)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def stop_signals(*, leave_ignored: bool = False) -> Iterator[None]:
    """The first of :data:`STOP_SIGNALS` in the body raises (``KeyboardInterrupt`` / ``RunTerminated``),
    later ones are ignored. On leaving, the handlers from before are put back; with ``leave_ignored``
    (the command line, whose process exits next) they stay ignored once a signal has stopped the run,
    so that one more landing on the way out cannot kill the process before it reports."""
    if not _in_main_thread():
        yield
        return
    fired: list[int] = []

    def stop(signum, frame) -> None:
        fired.append(signum)
        if len(fired) > 1:
            _tell_already_stopping()
            return
        raise RunTerminated() if signum == signal.SIGTERM else KeyboardInterrupt()

    previous: dict = {}
    _LAST_TOLD[0] = -float("inf")  # a new command: its first flood is told of
    try:
        _take(stop, previous)
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_IGN if fired and leave_ignored else handler)


@contextmanager
def held_signals(*, stopping: bool = False) -> Iterator[None]:
    """Hold :data:`STOP_SIGNALS` for the ``with`` body; deliver a held one on leaving it (``stopping``:
    drop them)."""
    if not _in_main_thread():
        yield
        return
    pending: list[int] = []
    previous: dict = {}

    def hold(signum, frame) -> None:
        # While stopping the run is ending and writing its outputs; otherwise only the first is
        # delivered, once the frame is handed over.
        if stopping or pending:
            _tell_already_stopping()
            return
        pending.append(signum)
        _LAST_TOLD[0] = -float("inf")  # a new stop: say it once for the signals that follow

    try:
        _take(hold, previous)
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if pending:
            _deliver(pending[0], previous[pending[0]])


def _take(handler, previous: dict) -> None:
    """Install ``handler`` for each of :data:`STOP_SIGNALS` that Python handles, recording the one it
    replaces in ``previous`` as it goes (a signal landing between two installs still finds ``previous``
    complete for the caller to put back). An ignored signal (``nohup``, a script's background job) or
    one handled outside Python is left as it is."""
    for signum in STOP_SIGNALS:
        before = signal.getsignal(signum)
        if before is signal.SIG_IGN or before is None:
            continue
        previous[signum] = before
        signal.signal(signum, handler)


def _deliver(signum: int, handler) -> None:
    """Hand a held signal to the handler that was installed before: KeyboardInterrupt for Ctrl-C, the
    command line's RunTerminated for SIGTERM, the default action for SIG_DFL.

    The handler is called, not the signal raised again: a Ray worker blocks SIGINT in its threads (it
    cancels a task with ``_thread.interrupt_main``, which runs the handler), so a raised SIGINT would
    stay pending and the cancelled task ran to its end."""
    if callable(handler):
        handler(signum, None)
    else:
        signal.raise_signal(signum)


def _tell_already_stopping() -> None:
    """Say that further signals are ignored, once for a flood of them (not again within 5 s of one)."""
    now = time.monotonic()
    if now - _LAST_TOLD[0] > 5.0:
        log.warning(ALREADY_STOPPING)
    _LAST_TOLD[0] = now
