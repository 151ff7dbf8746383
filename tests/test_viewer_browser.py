"""``dynfilter view`` without a display: rerun's web viewer on 127.0.0.1, loaded in headless Chromium.

Debian's ``chromium`` (installed by ``.ci/run``) is driven by Playwright for Python; its
software GL (SwiftShader) needs tens of seconds on two cores before the first full frame.
The viewer draws everything (entity names too) on a canvas, so what it shows is checked in
the screenshot: the layout's regions and the colours the recording's entities are drawn in.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from viewer_helpers import free_port, listening_addresses, wait_listening

from dynfilter.pipeline import run_pipeline

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--use-gl=swiftshader",
    "--enable-unsafe-swiftshader",
    "--no-sandbox",
    "--disable-gpu-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
WIDTH, HEIGHT = 1600, 900
DOCS_SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "images" / "viewer.png"

DEMO = {
    "sensor": {"name": "simulated-corridor", "preset": "experiment-2"},
    "detector": {"name": "ground-truth"},
    "removal": {"name": "rgbd-cluster-nn"},
    "backend": {"name": "simple-icp"},
}


@pytest.fixture(scope="module")
def served_run(tmp_path_factory):
    """A short run's recording served by ``dynfilter view`` with no display, on free ports."""
    run = tmp_path_factory.mktemp("run")
    run_pipeline(DEMO, output_dir=run, max_frames=5)
    web_port, grpc_port = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    viewer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dynfilter.cli",
            "view",
            str(run),
            "--port",
            str(web_port),
            "--grpc-port",
            str(grpc_port),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        url_line = viewer.stdout.readline()
        wait_listening(web_port, viewer)
        wait_listening(grpc_port, viewer)
        yield {"run": run, "url_line": url_line, "viewer": viewer, "web_port": web_port, "grpc_port": grpc_port}
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)  # the CLI and the rerun process it started
        try:
            viewer.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)


def _viewer_processes(root_pid: int) -> list[int]:
    import psutil

    root = psutil.Process(root_pid)
    return [root.pid, *(child.pid for child in root.children(recursive=True))]


def test_view_without_display_prints_the_url_and_listens_on_localhost_only(served_run):
    assert served_run["url_line"].startswith(f"open http://127.0.0.1:{served_run['web_port']}/")
    addresses = [a for pid in _viewer_processes(served_run["viewer"].pid) for a in listening_addresses(pid)]
    assert f"127.0.0.1:{served_run['web_port']}" in addresses and f"127.0.0.1:{served_run['grpc_port']}" in addresses
    assert all(a.startswith("127.0.0.1:") for a in addresses), addresses


def _region(image: np.ndarray, left: float, top: float, right: float, bottom: float) -> np.ndarray:
    height, width = image.shape[:2]
    return image[int(top * height) : int(bottom * height), int(left * width) : int(right * width)]


def _near(region: np.ndarray, colour, tolerance: int = 40) -> float:
    """Fraction of the region's pixels within ``tolerance`` of ``colour`` in every channel."""
    return float((np.abs(region[..., :3].astype(int) - np.array(colour)).max(axis=2) <= tolerance).mean())


def _rendered(image: np.ndarray) -> dict:
    """What the layout should show once the recording is drawn (regions as fractions of the page)."""
    view_3d = _region(image, 0.14, 0.08, 0.62, 0.72)  # the large 3D view, left of centre
    camera = _region(image, 0.66, 0.06, 0.98, 0.25)  # the camera image, top right
    depth = _region(image, 0.66, 0.28, 0.98, 0.46)  # its depth image below it
    return {
        "3d_std": float(view_3d[..., :3].std()),
        "3d_map_blue": _near(view_3d, (90, 140, 220)),  # the map's colour
        "camera_std": float(camera[..., :3].std()),
        "camera_red_boxes": _near(camera, (230, 40, 40), 50),  # detection boxes and removed points
        "camera_image": float((camera[..., :3].max(axis=2) < 180).mean()),  # the corridor's image itself
        "depth_std": float(depth[..., :3].std()),
    }


def _looks_rendered(found: dict) -> bool:
    return (
        found["3d_std"] > 8
        and found["3d_map_blue"] > 0.002
        and found["camera_std"] > 15
        and found["camera_red_boxes"] > 0.001
        and found["camera_image"] > 0.1
        and found["depth_std"] > 15
    )


@pytest.mark.slow
def test_web_viewer_renders_the_recording_in_headless_chromium(served_run, tmp_path):
    playwright = pytest.importorskip("playwright.sync_api", reason="pip install playwright (in the test extra)")
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"no chromium at {CHROMIUM} (apt-get install chromium; .ci/run does)")
    url = served_run["url_line"].split()[1]
    screenshot = tmp_path / "viewer.png"
    found: dict = {}
    with playwright.sync_playwright() as driver:
        browser = driver.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
            page.goto(url, timeout=120_000)
            deadline = time.monotonic() + 240  # about 25 s on two quiet cores; far more when they are busy
            while time.monotonic() < deadline:
                time.sleep(5)
                page.screenshot(path=str(screenshot), timeout=120_000)
                from matplotlib.image import imread

                found = _rendered((imread(screenshot)[..., :3] * 255).astype(np.uint8))
                if _looks_rendered(found):
                    break
        finally:
            browser.close()
    if os.environ.get("DYNFILTER_UPDATE_DOCS_SCREENSHOT"):
        DOCS_SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(screenshot, DOCS_SCREENSHOT)
    assert _looks_rendered(found), f"{found}; the last screenshot: {screenshot}"
