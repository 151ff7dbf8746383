"""CI-sized versions of the long runs (examples/long_run.py) and of "nothing lost".

* a simulated run of a few hundred frames: memory must not keep growing;
* a live VLP-16 over the loopback with packet loss and a pause: the run rides out
  the pause, ends on its idle timeout, and flags the scans with lost packets;
* a KITTI folder run killed with SIGKILL: the files on disk are valid and cover
  every frame up to the last flush, and ``dynfilter run --resume`` finishes the run
  with the same result as an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import open3d as o3d
import pytest
import reliability_helpers as helpers
from reliability_helpers import REPO, invoke, kitti_config, load_long_run, write_kitti_folder

from dynfilter.outputs import read_removed, read_trajectory
from dynfilter.pipeline import run_pipeline

long_run = load_long_run()


def test_simulated_run_memory_stays_bounded(tmp_path):
    report = long_run.run_simulated(100, tmp_path / "run", tmp_path / "report.json", backend="kiss-icp", every=20)
    assert report["status"] == "complete" and report["frames"] == 100 and report["skipped_frames"] == 0
    # During the run (the sample after it also holds the final evaluation's KD-tree of the map).
    by_frame = {s["frame"]: s["rss_mb"] for s in report["samples"] if not s["after_run"]}
    # Imports and caches fill up in the first frames; after that only kiss-icp's local map grows
    # while the robot drives into new parts of the corridor (~0.2 MB per frame, bounded by its range).
    growth = max(by_frame[f] for f in (60, 80, 100)) - by_frame[40]
    assert growth < 30.0, report["samples"]
    assert (tmp_path / "report.png").stat().st_size > 5000
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["complete"] and summary["points_removed"] > 0  # the walkers' points went
    assert len(read_trajectory(tmp_path / "run" / "trajectory.tum")[1]) == 100
    assert sorted(read_removed(tmp_path / "run" / "removed.npz")) == list(range(100))


def test_live_vlp16_over_the_loopback_with_loss_and_a_pause(tmp_path):
    report = long_run.run_loopback(
        6.0,
        tmp_path / "run",
        tmp_path / "report.json",
        loss=0.07,
        pause_after=2.5,
        pause=2.0,
        idle_timeout=3.0,
        backend="kiss-icp",
        every=10,
    )
    assert report["sender_error"] is None
    assert report["complete"] and report["status"] == "complete"  # ended on the idle timeout, not an error
    assert report["packets_in_pause"] > 1000 and report["packets_dropped_by_sender"] > 100
    # The sensor counts what never arrived from the gaps in the packets' own timestamps.
    expected_lost = report["packets_dropped_by_sender"] + report["packets_in_pause"]
    assert abs(report["packets_lost_counted"] - expected_lost) <= 0.01 * expected_lost
    # ~40 scans sent (60 minus the 20 of the pause); about every scan has lost packets.
    assert 28 <= report["frames"] <= 50
    assert report["flagged_frames"] >= 0.8 * report["frames"]
    assert report["skipped_frames"] == 0


def test_a_slow_pipeline_loses_no_live_packets_and_keeps_arrival_times(tmp_path):
    """While the pipeline is busy with a scan the LiDAR keeps sending: nothing may be lost, and
    each scan keeps the time its packets arrived, not the time the pipeline got round to them."""
    from dynfilter.config import build_provider

    port = helpers.free_udp_port()
    sensor = build_provider("sensor", "vlp16", address="127.0.0.1", port=port, start_timeout=30.0, idle_timeout=1.0)
    sender = helpers.LossyLoopbackSender(port, seconds=1.5, loss=0.0)
    sender.start()
    frames = []
    for frame in sensor.frames():
        frames.append(frame)
        time.sleep(0.25)  # a pipeline 2.5 times slower than the LiDAR
    sender.join(timeout=30)
    assert sender.error is None and sender.sent > 1100
    assert sensor.packets_received == sender.sent and sensor.packets_lost == 0
    assert not any(f.warnings for f in frames) and len(frames) >= 14
    spacing = np.diff([f.timestamp for f in frames[1:-1]])
    assert np.allclose(spacing, 0.1, atol=0.03), spacing


def _flushed(run) -> int:
    trajectory = run / "trajectory.tum"
    return len(trajectory.read_text().splitlines()) if trajectory.is_file() else 0


def test_sigkill_keeps_flushed_outputs_and_resume_finishes_a_kitti_run(tmp_path, monkeypatch):
    # Big enough scans (12,000 points) that the run is still going when it is killed.
    monkeypatch.setattr(helpers, "room_scan", lambda x, rng, count=0, _scan=helpers.room_scan: _scan(x, rng, 12000))
    folder = write_kitti_folder(tmp_path / "kitti", 18, images=False)
    config = kitti_config(folder, tmp_path / "pipeline.toml", output={"flush_every": 3})
    run = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "dynfilter.cli", "run", str(config), "--output", str(run), "--no-progress"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while _flushed(run) < 6 and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.02)
        finished_early = process.poll() is not None
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    assert not finished_early, "the run finished before it could be killed"

    # What a SIGKILL leaves: whole files covering every frame up to the last flush.
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "running" and not summary["complete"]
    _, poses = read_trajectory(run / "trajectory.tum")
    removed = read_removed(run / "removed.npz")
    assert 6 <= len(poses) < 18 and len(poses) % 3 == 0
    # A flush writes removed.npz, then the map, then the trajectory: removed may lead by one flush.
    assert len(poses) <= len(removed) <= len(poses) + 3 and sorted(removed) == list(range(len(removed)))
    assert len(o3d.io.read_point_cloud(str(run / "map.ply")).points) > 1000

    result = invoke("run", "--resume", run, "--no-progress")
    assert result.returncode == 0, result.stderr
    resumed = json.loads((run / "summary.json").read_text())
    assert resumed["complete"] and resumed["frames"] == 18 and resumed["resumed_frames"] == len(poses)

    reference = tmp_path / "reference"
    run_pipeline(config, output_dir=reference)
    _, resumed_poses = read_trajectory(run / "trajectory.tum")
    _, reference_poses = read_trajectory(reference / "trajectory.tum")
    assert np.allclose(np.stack(resumed_poses), np.stack(reference_poses), atol=1e-6)
    a, b = read_removed(run / "removed.npz"), read_removed(reference / "removed.npz")
    assert sorted(a) == sorted(b) == list(range(18)) and all(np.array_equal(a[k], b[k]) for k in a)


def test_resume_of_a_complete_run_is_a_clear_error(tmp_path):
    folder = write_kitti_folder(tmp_path / "kitti", 3, images=False)
    run_pipeline(kitti_config(folder, tmp_path / "pipeline.toml"), output_dir=tmp_path / "run")
    result = invoke("run", "--resume", tmp_path / "run")
    assert result.returncode == 2 and "that run is complete (3 frames); nothing to resume" in result.stderr
    result = invoke("run", "--resume", tmp_path / "kitti")
    assert result.returncode == 2 and "not a dynfilter run folder (no summary.json)" in result.stderr


@pytest.mark.parametrize("flush_every", [1, 4])
def test_outputs_are_flushed_every_n_frames(tmp_path, flush_every):
    """After frame k, the files on disk cover the frames of the last multiple of ``flush_every``."""
    from dynfilter import hookimpl
    from dynfilter.config import validate_config
    from dynfilter.pipeline import Pipeline

    folder = write_kitti_folder(tmp_path / "kitti", 9, images=False)
    output = tmp_path / "run"
    seen = []

    class Watcher:
        @hookimpl(trylast=True)  # after the output writer has seen the frame
        def dynfilter_frame_done(self, run, result):
            seen.append(
                (
                    result.frame.index,
                    len(read_trajectory(output / "trajectory.tum")[1]) if (output / "trajectory.tum").is_file() else 0,
                    len(read_removed(output / "removed.npz")) if (output / "removed.npz").is_file() else 0,
                )
            )

    config = validate_config(
        {
            "sensor": {"name": "kitti", "path": str(folder)},
            "rerun": {"enabled": False},
            "output": {"flush_every": flush_every},
        }
    )
    watcher = Watcher()
    config.registry.manager.register(watcher)
    try:
        Pipeline(config, output).run()
    finally:
        config.registry.manager.unregister(watcher)
    for index, trajectory_frames, removed_frames in seen:
        expected = (index + 1) // flush_every * flush_every
        assert trajectory_frames == removed_frames == expected, seen
    assert len(read_trajectory(output / "trajectory.tum")[1]) == 9
