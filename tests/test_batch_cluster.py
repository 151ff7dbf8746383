"""dynfilter batch joining a Ray cluster: a head started with ``ray start --head`` on 127.0.0.1,
the command line pointed at it with ``--ray``, the head stopped afterwards (its process group,
by pid: ``ray stop`` would stop every Ray on the machine)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from reliability_helpers import dynfilter
from test_batch import FRAMES, bench

pytest.importorskip("ray")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture
def ray_head(tmp_path_factory):
    port = _free_port()
    temp_dir = tmp_path_factory.mktemp("ray-head")
    ray_cli = Path(sys.executable).with_name("ray")
    command = [
        str(ray_cli) if ray_cli.exists() else shutil.which("ray"), "start", "--head", "--block",
        "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
        f"--temp-dir={temp_dir}", "--disable-usage-stats",
    ]  # fmt: skip
    head = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    address = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if head.poll() is not None:
            pytest.fail(f"ray start --head exited with {head.returncode}: {head.stderr.read().decode()[-2000:]}")
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.2)
    else:
        pytest.fail("the Ray head never listened")
    yield address
    os.killpg(head.pid, signal.SIGINT)  # --block: Ctrl-C stops the head and the processes it started
    try:
        head.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(head.pid, signal.SIGKILL)
        head.wait()


def test_batch_joins_a_ray_head_given_with_ray(ray_head, tmp_path):
    recordings = tmp_path / "recordings"
    for seed in (0, 1):
        bench.write_simulated_recording(recordings / f"world-{seed}", FRAMES, seed)
    pipeline = bench.write_pipeline(tmp_path / "pipeline.toml", flush_every=2)
    out = tmp_path / "out"
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    result = dynfilter(
        "batch", pipeline, recordings / "*", "--ray", ray_head, "--output", out, "--no-progress", env=env
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "2 recordings: 2 complete (0 done earlier), 0 failed" in result.stdout
    header = json.loads((out / "batch.json").read_text())["batch"]
    assert header["ray_address"] == ray_head and header["frames"] == 2 * FRAMES
    for seed in (0, 1):
        assert json.loads((out / f"world-{seed}" / "summary.json").read_text())["complete"]


def test_an_address_nothing_listens_on_is_a_user_error_in_seconds(tmp_path):
    pipeline = bench.write_pipeline(tmp_path / "pipeline.toml")
    recording = bench.write_corrupt_recording(tmp_path / "recording")
    address = f"127.0.0.1:{_free_port()}"
    start = time.monotonic()
    result = dynfilter("batch", pipeline, recording, "--ray", address, "--output", tmp_path / "out")
    assert result.returncode == 2, result.stderr
    assert f"--ray {address}: no Ray cluster reachable there" in result.stderr
    assert time.monotonic() - start < 30  # Ray alone retries for minutes
