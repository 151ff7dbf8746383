"""Ctrl-C and SIGTERM held back while a frame is handed to the observers.

A frame counts as processed once every observer has seen it: the summary's frame count,
the trajectory, ``removed.npz``, the scans and the metrics then cover the same frames.
A signal arriving in the middle of that hand-over (one observer has the frame, the next
not yet) would leave them disagreeing by one frame, so :func:`held_signals` keeps the
signal until the hand-over ends and then delivers it to the handler that was installed
before. A second signal during the same hand-over is delivered at once: a user pressing
Ctrl-C twice gets out of an observer that hangs.

Python only lets the main thread install signal handlers, and delivers signals to the
main thread only; elsewhere (a run in a worker thread) this is a no-op.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["held_signals", "HELD_SIGNALS"]

#: The signals a run stops on (SIGTERM: the command line turns it into the same orderly stop).
HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def held_signals() -> Iterator[None]:
    """Hold :data:`HELD_SIGNALS` for the ``with`` body; deliver a held one on leaving it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {}

    def hold(signum, frame) -> None:
        if pending:  # the second one: give up holding and deliver it now
            pending.clear()
            _restore(previous)
            signal.raise_signal(signum)
            return
        pending.append(signum)

    try:  # (a signal between two installs still finds every handler restored)
        for signum in HELD_SIGNALS:
            handler = signal.getsignal(signum)
            if handler is signal.SIG_IGN or handler is None:
                continue  # ignored (nohup) or installed outside Python: leave it alone
            previous[signum] = handler
            signal.signal(signum, hold)
        yield
    finally:
        _restore(previous)
        if pending:
            # Re-raised against the restored handler: KeyboardInterrupt for Ctrl-C, the
            # command line's RunTerminated for SIGTERM, the default action otherwise.
            signal.raise_signal(pending[0])


def _restore(previous: dict) -> None:
    for signum, handler in previous.items():
        signal.signal(signum, handler)
    previous.clear()
