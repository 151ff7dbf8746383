"""[output.scans] after a SIGKILL: what is on disk is readable up to the last flush, and ``dynfilter run --resume``
finishes the bag or folder (``dynfilter filter`` run as a subprocess, as a user runs it)."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import numpy as np
import pytest
from reliability_helpers import dynfilter, start_dynfilter
from rosbags.highlevel import AnyReader
from test_bad_input import summary_of
from test_scans_out_bags import LIDAR, bag_messages, write_input_bag

from dynfilter.config import build_provider
from dynfilter.outputs import read_removed
from dynfilter.scans_out.labels import STATIC

FRAMES = 16
FLUSH_EVERY = 4
PIPELINE = ["--set", "detector.name=none", "--set", "removal.name=none", "--set", "removal.moving.enabled=true"]


@pytest.fixture(scope="module")
def input_bag(tmp_path_factory):
    sensor = build_provider("sensor", "simulated-corridor", preset="walkers", frames=FRAMES, render_images=False)
    return write_input_bag(tmp_path_factory.mktemp("input") / "in", "sqlite3", list(sensor.frames()))


def _kill_when(process, done, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    try:
        while not done():
            assert process.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline, "the run did not get far enough in time"
            time.sleep(0.005)  # (at 0.05 s a quiet machine could finish the last 8 frames between two looks)
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()


def _parts(out):
    folder = out.with_name(out.name + ".parts")
    return sorted(p for p in folder.iterdir() if p.name.isdigit()) if folder.is_dir() else []


def test_killed_bag_is_readable_in_parts_and_resume_finishes_it(tmp_path, input_bag):
    out, run = tmp_path / "out", tmp_path / "run"
    arguments = ["filter", input_bag, "--output", out, "--run-dir", run, "--no-progress", *PIPELINE]
    process = start_dynfilter(*arguments, "--set", f"output.flush_every={FLUSH_EVERY}")
    _kill_when(process, lambda: len(_parts(out)) >= 2)
    parts = _parts(out)
    assert not out.exists() and 2 <= len(parts) < FRAMES // FLUSH_EVERY + 1
    source = bag_messages(input_bag, "sqlite3")
    with AnyReader(parts) as reader:  # rosbags reads the parts as one bag
        killed = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    scans = [t for topic, t, _ in killed if topic == LIDAR]
    assert len(scans) == FLUSH_EVERY * len(parts)
    others = [(c.topic, t, raw) for c, t, raw in source if c.topic != LIDAR]
    kept = [(topic, t, raw) for topic, t, raw in killed if topic != LIDAR]
    assert kept == others[: len(kept)] and kept[-1][1] <= scans[-1]  # a prefix, up to the last scan written

    resumed = dynfilter("run", "--resume", run, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert not out.with_name(out.name + ".parts").exists()
    written = bag_messages(out, "sqlite3")
    assert [(c.topic, t, raw) for c, t, raw in written if c.topic != LIDAR] == others
    removed = read_removed(run / "removed.npz")
    assert len(removed) == FRAMES and sum(map(len, removed.values())) > 500
    clouds_in = [raw for c, _, raw in source if c.topic == LIDAR]
    clouds_out = [raw for c, _, raw in written if c.topic == LIDAR]
    assert len(clouds_out) == FRAMES
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    for index, (raw_in, raw_out) in enumerate(zip(clouds_in, clouds_out)):
        cloud_in = typestore.deserialize_cdr(raw_in, "sensor_msgs/msg/PointCloud2")
        cloud_out = typestore.deserialize_cdr(raw_out, "sensor_msgs/msg/PointCloud2")
        assert cloud_out.width == cloud_in.width - len(removed[index])


def test_killed_kitti_folder_lists_only_whole_scans_and_resume_finishes_it(tmp_path, input_bag):
    out, run = tmp_path / "kitti", tmp_path / "run"
    arguments = ["filter", input_bag, "--output", out, "--format", "kitti", "--mode", "flag", "--run-dir", run]
    process = start_dynfilter(*arguments, "--no-progress", *PIPELINE, "--set", f"output.flush_every={FLUSH_EVERY}")
    times = out / "times.txt"
    _kill_when(process, lambda: times.is_file() and times.read_text().count("\n") >= FRAMES // 2)
    listed = times.read_text().count("\n")
    scans = sorted((out / "velodyne").glob("*.bin"))
    assert FRAMES // 2 <= listed < FRAMES and len(scans) - listed in (0, 1)
    for path in scans[:listed]:  # every listed scan is whole: one label per point
        assert (
            np.fromfile(path, np.float32).size == 4 * np.fromfile(out / "labels" / f"{path.stem}.label", np.uint32).size
        )

    resumed = dynfilter("run", "--resume", run, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    frames = list(build_provider("sensor", "kitti", path=out).frames())
    assert len(frames) == FRAMES
    removed = read_removed(run / "removed.npz")
    for frame in frames:
        labels = np.fromfile(out / "labels" / f"{frame.index:06d}.label", np.uint32)
        assert len(labels) == len(frame.points)
        np.testing.assert_array_equal(np.flatnonzero(labels != STATIC), removed[frame.index])


def test_a_flood_of_ctrl_c_leaves_the_filtered_bag_whole(tmp_path):
    # Found by hammering Ctrl-C: a signal let through during a frame's hand-over broke a new bag part's
    # sqlite set-up, the merge at the end failed and no bag was left at all.
    from reliability_helpers import signal_when_ready, write_kitti_folder

    kitti = write_kitti_folder(tmp_path / "kitti", 300, images=False)
    out, run = tmp_path / "out", tmp_path / "run"
    process = start_dynfilter(
        "filter", kitti, "--output", out, "--format", "rosbag", "--run-dir", run, "--no-progress",
        "--set", "output.flush_every=1", "--set", "rerun.enabled=false",
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    stderr = signal_when_ready(process, lambda: len(_parts(out)) >= 3, count=20)
    assert process.returncode == 130 and "Traceback" not in stderr, stderr
    frames = summary_of(run)["frames"]
    last = stderr.strip().splitlines()[-1]  # says where both the run's outputs and the scans are
    assert (
        last == f"interrupted after {frames} frames; the outputs in {run.absolute()} and the filtered scans in "
        f"{out.absolute()} cover them"
    ), last
    with AnyReader([out]) as reader:
        scans = [t for c, t, _ in reader.messages() if c.topic == "/points"]
    assert 3 <= len(scans) == frames
