"""Starting rerun's viewers: the native one where there is a display, the web one where not.

Both listen on 127.0.0.1 unless told otherwise (rerun's own default is every
interface, 0.0.0.0). A viewer that cannot be started or reached is a warning for a
run (``--spawn``): the run goes on and its ``recording.rrd`` is complete.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = [
    "has_display",
    "spawn_viewer",
    "web_viewer_command",
    "viewer_command",
    "LOCALHOST",
    "DEFAULT_GRPC_PORT",
    "DEFAULT_WEB_PORT",
]

log = logging.getLogger("dynfilter.viewer")

LOCALHOST = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876  # rerun's
DEFAULT_WEB_PORT = 9090  # rerun's


def has_display(environ=None) -> bool:
    """Whether a native window can open: on Linux (and other X11/Wayland systems) a
    ``DISPLAY`` or ``WAYLAND_DISPLAY``; macOS and Windows always have one."""
    environ = os.environ if environ is None else environ
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def _rerun() -> list[str]:
    return [sys.executable, "-m", "rerun"]


def viewer_command(recording: Path, *, bind: str = LOCALHOST, port: int = DEFAULT_GRPC_PORT) -> list[str]:
    """The native viewer on ``recording``, its gRPC server on ``bind:port``."""
    return [*_rerun(), "--bind", bind, "--port", str(port), str(recording)]


def web_viewer_command(
    recording: Path, *, bind: str = LOCALHOST, web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT
) -> list[str]:
    """rerun's web viewer serving ``recording`` over HTTP on ``bind:web_port``."""
    return [
        *_rerun(),
        "--web-viewer",
        "--bind",
        bind,
        "--web-viewer-port",
        str(web_port),
        "--port",
        str(grpc_port),
        str(recording),
    ]


def web_viewer_url(bind: str, web_port: int, grpc_port: int) -> str:
    host = LOCALHOST if bind in ("0.0.0.0", "::") else bind
    return f"http://{host}:{web_port}/?url=rerun%2Bhttp://{host}:{grpc_port}/proxy"


def _reachable(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


#: A viewer that cannot open its window (a display without a server) binds its port first and exits
#: right after: it must stay up this long once listening to count as started, s.
VIEWER_SETTLE_S = 1.0


def _stays_up(process: subprocess.Popen, seconds: float) -> bool:
    """Whether ``process`` is still running ``seconds`` from now."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if process.poll() is not None:
            return False
        time.sleep(0.05)
    return process.poll() is None


def spawn_viewer(
    *, bind: str = LOCALHOST, port: int = DEFAULT_GRPC_PORT, wait_s: float = 15.0, environ=None
) -> str | None:
    """Start a native viewer listening on ``bind:port`` (or use one already listening
    there) and return the gRPC URL to stream to; ``None``, with a warning saying why and
    what to do instead, when there is no display or the viewer does not come up."""
    host = LOCALHOST if bind in ("0.0.0.0", "::") else bind
    url = f"rerun+http://{host}:{port}/proxy"
    if _reachable(host, port):
        return url
    if not has_display(environ):
        log.warning(
            "--spawn: no display (DISPLAY and WAYLAND_DISPLAY are unset), so no viewer is opened; "
            "the run goes on, and `dynfilter view RUN_DIR` serves its recording.rrd in a browser"
        )
        return None
    command = [*_rerun(), "--bind", bind, "--port", str(port), "--expect-data-soon"]
    # Its log goes to a file, not a pipe: a long-lived viewer must never block on a full pipe.
    viewer_log = tempfile.TemporaryFile()
    try:
        process = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=viewer_log, start_new_session=True
        )
    except OSError as error:
        log.warning("--spawn: the rerun viewer could not be started (%s); the run goes on without it", error)
        return None
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if _reachable(host, port) and _stays_up(process, VIEWER_SETTLE_S):
            return url
        if process.poll() is not None:
            viewer_log.seek(0)
            stderr = viewer_log.read().decode(errors="replace").strip().splitlines()
            log.warning(
                "--spawn: the rerun viewer exited (code %s%s); the run goes on without it",
                process.returncode,
                f": {stderr[-1]}" if stderr else "",
            )
            return None
        time.sleep(0.2)
    process.terminate()  # ours, and of no use now
    log.warning(
        "--spawn: the rerun viewer did not listen on %s:%d within %.0f s; the run goes on without it",
        host,
        port,
        wait_s,
    )
    return None
