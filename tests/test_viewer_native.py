"""``dynfilter run --spawn`` with a display: the native rerun viewer listens on 127.0.0.1 only.

rerun's own ``--bind`` default is 0.0.0.0 (every interface); a recording of a building is not
something to serve to the whole network by accident (issue 15, item 9). The display is a
virtual X server (Debian's ``xvfb``, installed by ``.ci/run``); the viewer renders with
Mesa's software Vulkan (lavapipe, ``mesa-vulkan-drivers``): Mesa's software GL lacks a texture
format the viewer needs, and the viewer would exit right after it started listening.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import psutil
import pytest
from viewer_helpers import free_port, listening_addresses

XVFB = shutil.which("Xvfb")


@pytest.fixture
def display():
    if XVFB is None:
        pytest.skip("Xvfb is not installed (.ci/run installs it: apt-get install xvfb)")
    number = 90 + os.getpid() % 100
    server = subprocess.Popen([XVFB, f":{number}", "-screen", "0", "1280x800x24", "-nolisten", "tcp"])
    time.sleep(1.0)
    assert server.poll() is None, "Xvfb did not start"
    yield f":{number}"
    server.terminate()
    server.wait(timeout=10)


def _viewers(port: int) -> list[psutil.Process]:
    found = []
    for process in psutil.process_iter(["name", "cmdline"]):
        cmdline = process.info["cmdline"] or []
        if any("rerun" in part for part in cmdline[:2]) and str(port) in cmdline:
            found.append(process)
    return found


def test_spawned_native_viewer_listens_on_localhost_only(display, tmp_path):
    port = free_port()
    config = tmp_path / "pipeline.toml"
    config.write_text(
        '[sensor]\nname = "simulated-corridor"\npreset = "experiment-1"\nframes = 2\nrender_images = false\n'
        '[detector]\nname = "none"\n[removal]\nname = "none"\n[backend]\nname = "odometry"\n'
        f"[rerun]\nenabled = true\nviewer_port = {port}\n"
    )
    environment = {**os.environ, "DISPLAY": display, "WGPU_BACKEND": "vulkan"}
    environment.pop("WAYLAND_DISPLAY", None)
    run = subprocess.run(
        [sys.executable, "-m", "dynfilter.cli", "run", str(config), "--output", str(tmp_path / "run"), "--spawn"],
        capture_output=True,
        text=True,
        timeout=300,
        env=environment,
    )
    viewers = _viewers(port)
    try:
        assert run.returncode == 0, run.stderr
        assert viewers, f"no rerun viewer was spawned on port {port}: {run.stderr[-2000:]}"
        addresses = [address for viewer in viewers for address in listening_addresses(viewer.pid)]
        assert f"127.0.0.1:{port}" in addresses
        assert all(address.startswith("127.0.0.1:") for address in addresses), addresses
    finally:
        for viewer in viewers:
            os.kill(viewer.pid, signal.SIGTERM)
