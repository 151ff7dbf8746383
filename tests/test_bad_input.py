"""The bad-input catalogue: what dynfilter does with each kind of bad input.

Every case is either a clear error -- exit code 2 from ``dynfilter run``, no
traceback, a message naming the file, the field and what was expected -- or a
logged skip of the frame, listed in ``summary.json`` under ``skipped_frames``
(bad points inside a usable scan: ignored, with a warning in ``warnings``).
The table in ``docs/reliability-reference.md`` has one row per test here.

Most cases run the real command line on a small KITTI-style folder written
into ``tmp_path`` (see ``reliability_helpers``).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from reliability_helpers import (
    LossyLoopbackSender,
    dynfilter,
    free_udp_port,
    invoke,
    kitti_config,
    lidar_only_corridor,
    row,
    write_kitti_folder,
)

from dynfilter import hookimpl
from dynfilter.config import validate_config
from dynfilter.errors import UserError
from dynfilter.outputs import read_map, read_removed, read_trajectory
from dynfilter.pipeline import Pipeline, run_pipeline
from dynfilter.run_folder import LOCK_FILE


def summary_of(run: Path) -> dict:
    return json.loads((run / "summary.json").read_text())


def assert_user_error(result, *texts):
    """Exit code 2, one-line message(s) without a traceback, naming each of ``texts``."""
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("error: "), result.stderr
    for text in texts:
        assert text in result.stderr, (text, result.stderr)


@pytest.fixture
def kitti(tmp_path) -> Path:
    return write_kitti_folder(tmp_path / "kitti", 6)


def run_kitti(tmp_path, folder, *args, **tables):
    config = kitti_config(folder, tmp_path / "pipeline.toml", **tables)
    output = tmp_path / "run"
    return invoke("run", config, "--output", output, "--no-progress", *args), output


# -- config -------------------------------------------------------------------------------------


def test_unknown_config_key(tmp_path, kitti):
    result, _ = run_kitti(tmp_path, kitti, backend={"voxel_sise": 0.2})
    assert_user_error(result, "pipeline.toml", "[backend] voxel_sise", "did you mean 'voxel_size'", "allowed keys")


def test_wrong_value_type(tmp_path, kitti):
    result, _ = run_kitti(tmp_path, kitti, output={"flush_every": "often"})
    assert_user_error(result, "pipeline.toml", "[output] flush_every", "expected an integer", "'often'")


def test_unknown_plugin(tmp_path, kitti):
    result, _ = run_kitti(tmp_path, kitti, detector={"name": "yollo"})
    assert_user_error(result, "pipeline.toml", "[detector] name", "yollo", "did you mean 'yolo'")


def test_missing_input_path(tmp_path):
    result, _ = run_kitti(tmp_path, tmp_path / "no-such-folder")
    assert_user_error(result, "pipeline.toml", "[sensor] path", "path does not exist", "no-such-folder")
    guessed = invoke("run", "--input", tmp_path / "nothing-here", "--output", tmp_path / "run2")
    assert_user_error(guessed, "nothing-here")


# -- scans --------------------------------------------------------------------------------------


def test_empty_scan_is_skipped(tmp_path, kitti, caplog):
    (kitti / "velodyne" / "000002.bin").write_bytes(b"")
    with caplog.at_level(logging.WARNING, logger="dynfilter.pipeline"):
        result, run = run_kitti(tmp_path, kitti)
    assert result.returncode == 0, result.stderr
    summary = summary_of(run)
    assert summary["frames"] == 5
    assert [s["frame"] for s in summary["skipped_frames"]] == [2]
    assert "empty scan" in summary["skipped_frames"][0]["reason"]
    assert "frame 2 skipped: empty scan" in caplog.text  # logged
    assert sorted(read_removed(run / "removed.npz")) == [0, 1, 3, 4, 5]


def test_nan_and_infinite_points_are_ignored(tmp_path, kitti):
    path = kitti / "velodyne" / "000003.bin"
    records = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    records[::40, 0] = np.nan
    records[5::40, 2] = np.inf
    bad = int(np.count_nonzero(~np.isfinite(records[:, :3]).all(axis=1)))
    records.tofile(path)
    # A scan with no finite point at all is an empty scan: skipped.
    all_bad = np.fromfile(kitti / "velodyne" / "000004.bin", dtype=np.float32).reshape(-1, 4)
    all_bad[:, 1] = -np.inf
    all_bad.tofile(kitti / "velodyne" / "000004.bin")
    result, run = run_kitti(tmp_path, kitti, removal={"name": "frustum"}, detector={"name": "ground-truth"})
    assert result.returncode == 0, result.stderr
    summary = summary_of(run)
    assert summary["frames"] == 5 and [s["frame"] for s in summary["skipped_frames"]] == [4]
    assert "no finite points" in summary["skipped_frames"][0]["reason"]
    assert {"frame": 3, "warning": f"{bad} non-finite points ignored"} in summary["warnings"]
    assert np.isfinite(read_map(run / "map.ply")).all()


def test_points_no_lidar_measures_are_ignored_like_non_finite_ones(tmp_path, shared_dir):
    """One point at 1e20 m overflowed the removal's int64 grid (an OverflowError, exit 1): such points
    are ignored like NaN, the rest of the frame removed and registered as without it."""
    folder = tmp_path / "recording"
    shutil.copytree(shared_dir / "data" / "argoverse_kitti_peds", folder)
    path = folder / "velodyne" / "000000.bin"
    path.chmod(0o644)
    records = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    records[7, :3] = 1e20
    records[8, 1] = -3e38
    records.tofile(path)
    result, run = run_kitti(
        tmp_path, folder, "--max-frames", "1", detector={"name": "ground-truth"}, removal={"name": "frustum"}
    )
    assert result.returncode == 0, result.stderr
    summary = summary_of(run)
    assert summary["frames"] == 1 and summary["points_removed"] > 100
    assert {"frame": 0, "warning": "2 points farther than 1e+06 m along an axis ignored"} in summary["warnings"]
    assert np.abs(read_map(run / "map.ply")).max() < 1e3


def test_truncated_bin_mid_sequence_is_skipped(tmp_path, kitti):
    path = kitti / "velodyne" / "000003.bin"
    path.write_bytes(path.read_bytes()[:-6])
    result, run = run_kitti(tmp_path, kitti)
    assert result.returncode == 0, result.stderr
    (skipped,) = summary_of(run)["skipped_frames"]
    assert skipped["frame"] == 3 and "000003.bin" in skipped["reason"] and "truncated" in skipped["reason"]
    assert "16-byte records" in skipped["reason"]


def test_truncated_bin_everywhere_is_an_error(tmp_path):
    folder = write_kitti_folder(tmp_path / "kitti", 2)
    for path in (folder / "velodyne").iterdir():
        path.write_bytes(path.read_bytes()[:-3])
    result, _ = run_kitti(tmp_path, folder)
    assert_user_error(result, "every frame is corrupt", "000000.bin", "truncated")


# -- calibration and images ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "calib, expected",
    [
        (f"P2: {row(np.eye(3, 4))}\n", ["calib.txt", "missing 'Tr_velo_to_cam' / 'Tr_velo_cam' / 'Tr'"]),
        (f"P2: 1 2 3 4 5\nTr: {row(np.eye(3, 4))}\n", ["calib.txt", "'P2' has 5 values, expected 12", "3 x 4"]),
        (f"P2: {row(np.eye(3, 4))}\nTr: 1 0 0 0 0 1 0 0 0 0 1\n", ["calib.txt", "'Tr' has 11 values, expected 12"]),
        (f"P2: abc {row(np.eye(3, 4))}\nTr: {row(np.eye(3, 4))}\n", ["calib.txt", "'P2' is not 12 numbers: 'abc 1"]),
    ],
)
def test_calibration_missing_a_matrix_or_with_the_wrong_number_of_values(tmp_path, kitti, calib, expected):
    (kitti / "calib.txt").write_text(calib)
    result, _ = run_kitti(tmp_path, kitti)
    assert_user_error(result, *expected)


def test_image_size_not_matching_the_intrinsics(tmp_path, kitti):
    # One image of another size: that frame is skipped (the calibration is for 320 x 240).
    cv2.imwrite(str(kitti / "image_2" / "000002.png"), np.zeros((100, 150, 3), np.uint8))
    result, run = run_kitti(tmp_path, kitti)
    assert result.returncode == 0, result.stderr
    (skipped,) = summary_of(run)["skipped_frames"]
    assert skipped["frame"] == 2 and "000002.png" in skipped["reason"]
    assert "150x100, expected 320x240" in skipped["reason"]
    # Every image of another size than P2 was made for: a clear error at the start.
    for path in (kitti / "image_2").iterdir():
        cv2.imwrite(str(path), np.zeros((100, 150, 3), np.uint8))
    result, _ = run_kitti(tmp_path, kitti)
    assert_user_error(result, "calib.txt", "'P2'", "principal point at (160, 120)", "outside the 150x100 image")


def test_depth_image_of_the_wrong_dtype(tmp_path):
    folder = write_kitti_folder(tmp_path / "kitti", 4, depth=True)
    cv2.imwrite(str(folder / "depth_2" / "000001.png"), np.full((240, 320), 40, dtype=np.uint8))
    result, run = run_kitti(tmp_path, folder)
    assert result.returncode == 0, result.stderr
    (skipped,) = summary_of(run)["skipped_frames"]
    assert skipped["frame"] == 1 and "000001.png" in skipped["reason"] and "16-bit" in skipped["reason"]


def test_scan_and_image_counts_that_differ(tmp_path, kitti):
    (kitti / "image_2" / "000004.png").unlink()
    result, _ = run_kitti(tmp_path, kitti)
    assert_user_error(result, "image_2", "5 image files for 6 scans", "missing 000004", "expected one image per scan")


def test_non_monotonic_timestamps_are_skipped(tmp_path, kitti):
    (kitti / "times.txt").write_text("0.0\n0.1\n0.2\n0.15\n0.2\n0.5\n")
    result, run = run_kitti(tmp_path, kitti)
    assert result.returncode == 0, result.stderr
    skipped = summary_of(run)["skipped_frames"]
    assert [s["frame"] for s in skipped] == [3, 4]
    assert "timestamp 0.150000 s is not after the previous frame's (0.200000 s, frame 2)" in skipped[0]["reason"]
    _, poses = read_trajectory(run / "trajectory.tum")
    assert len(poses) == 4


# -- detector models ----------------------------------------------------------------------------


def test_model_file_that_is_not_onnx(tmp_path, kitti):
    model = tmp_path / "models" / "file.onnx"
    model.parent.mkdir()
    model.write_bytes(b"this is not a protobuf, just text" * 10)
    result, _ = run_kitti(tmp_path, kitti, detector={"name": "yolo", "model": str(model)})
    assert_user_error(result, str(model), "cannot load it as an ONNX model")
    missing = tmp_path / "models" / "absent.onnx"
    result, _ = run_kitti(tmp_path, kitti, detector={"name": "yolo", "model": str(missing)})
    assert_user_error(result, "model file", str(missing), "does not exist")


def test_missing_model_offline_fails_fast(tmp_path, kitti):
    """An empty model folder: the download is tried and fails at once, saying where to put the file.

    model_store has no option for the download URL, so the test routes urllib through a proxy
    on a closed port of 127.0.0.1: the request is refused at once and never leaves the machine.
    """
    empty = tmp_path / "empty-models"
    empty.mkdir()
    closed = free_udp_port()  # nothing listens on this TCP port either
    env = {k: v for k, v in os.environ.items() if k.lower() not in ("no_proxy",)}
    env.update(
        DYNFILTER_MODEL_DIR=str(empty),
        https_proxy=f"http://127.0.0.1:{closed}",
        HTTPS_PROXY=f"http://127.0.0.1:{closed}",
        http_proxy=f"http://127.0.0.1:{closed}",
    )
    config = kitti_config(kitti, tmp_path / "pipeline.toml", detector={"name": "yolo"})
    result = dynfilter("run", config, "--output", tmp_path / "run", "--no-progress", env=env, timeout=60)
    assert_user_error(
        result,
        "model yolox-nano",
        "download from https://",
        "failed",
        f"put it at {empty / 'yolox_nano.onnx'}",
        "DYNFILTER_MODEL_DIR",
    )
    assert list(empty.iterdir()) == []  # no partial download left behind


# -- recordings ---------------------------------------------------------------------------------


def test_corrupt_bag(tmp_path):
    bag = tmp_path / "run.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + os.urandom(4000))
    config = tmp_path / "pipeline.toml"
    config.write_text(f'[sensor]\nname = "rosbag"\npath = "{bag}"\n[rerun]\nenabled = false\n')
    result = invoke("run", config, "--output", tmp_path / "run")
    assert_user_error(result, str(bag), "not a readable ROS bag")


def test_pcap_with_no_lidar_packets(tmp_path):
    from dynfilter_sensors import velodyne_packets as vp

    pcap = vp.write_pcap(tmp_path / "other.pcap", [(1.0 + 0.01 * i, bytes(512)) for i in range(30)])
    config = tmp_path / "pipeline.toml"
    config.write_text(f'[sensor]\nname = "vlp16"\npath = "{pcap}"\n[rerun]\nenabled = false\n')
    result = invoke("run", config, "--output", tmp_path / "run")
    assert_user_error(result, str(pcap), "no VLP-16 data packets", "product id 0x22")


def test_udp_packet_loss_on_the_live_lidar_is_flagged(tmp_path):
    port = free_udp_port()
    sender = LossyLoopbackSender(port, seconds=1.5, loss=0.08, seed=3, speed=2.0)
    sender.start()
    summary = run_pipeline(
        {
            "sensor": {
                "name": "vlp16",
                "address": "127.0.0.1",
                "port": port,
                "start_timeout": 30.0,
                "idle_timeout": 1.0,
            },
            "backend": {"name": "simple-icp"},
            "rerun": {"enabled": False},
        },
        output_dir=tmp_path / "run",
    )
    sender.join(timeout=30)
    assert sender.error is None and sender.dropped > 0
    assert summary["complete"] and summary["frames"] >= 10
    flagged = [w for w in summary["warnings"] if w["warning"].startswith("packet loss")]
    assert len(flagged) >= summary["frames"] // 2
    assert all("VLP-16 packets missing" in w["warning"] for w in flagged)


# -- the output folder --------------------------------------------------------------------------


def test_output_folder_that_is_not_writable(tmp_path, kitti):
    """Root ignores permission bits, so the folder is made impossible: a path under a regular file."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    result, _ = run_kitti(tmp_path, kitti, "--output", blocker / "run")
    # (run_kitti's own --output comes first; click keeps the last one)
    assert_user_error(result, f"output folder {blocker / 'run'} is not writable")


def _mount_tmpfs(path: Path, options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return (
        subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True).returncode == 0
    )


@pytest.fixture
def tmpfs(tmp_path):
    """A 4 MB tmpfs (root only; skipped elsewhere). Yields its mount point."""
    mount_point = tmp_path / "tmpfs"
    if not _mount_tmpfs(mount_point, "size=4m"):
        pytest.skip("needs root and mount -t tmpfs")
    yield mount_point
    subprocess.run(["mount", "-o", "remount,rw", str(mount_point)], capture_output=True)
    subprocess.run(["umount", "-l", str(mount_point)], capture_output=True)


def test_read_only_output_folder(tmpfs, tmp_path, kitti):
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    result, _ = run_kitti(tmp_path, kitti, "--output", tmpfs / "run")
    assert_user_error(result, f"output folder {tmpfs / 'run'} is not writable", "Read-only file system")


class _AfterFrame:
    """Test observer: runs ``action`` once, when frame ``index`` is done (before the outputs see it)."""

    def __init__(self, index: int, action):
        self.index, self.action = index, action

    @hookimpl(tryfirst=True)
    def dynfilter_frame_done(self, run, result):
        if result.frame.index == self.index:
            self.action()


def _run_with(config: dict, output: Path, observer) -> UserError:
    validated = validate_config(config)
    validated.registry.manager.register(observer)
    try:
        with pytest.raises(UserError) as error:
            Pipeline(validated, output).run()
    finally:
        validated.registry.manager.unregister(observer)
    return error.value


def _check_earlier_outputs(output: Path, frames: int):
    """The files of the last good flush are whole and cover ``frames`` frames."""
    assert len(read_trajectory(output / "trajectory.tum")[1]) == frames
    assert sorted(read_removed(output / "removed.npz")) == list(range(frames))
    assert len(read_map(output / "map.ply")) > 1000
    assert summary_of(output)["frames"] == frames
    left = [p.name for p in output.iterdir() if p.name.startswith(".") and p.name != LOCK_FILE]
    assert not left, "temporary files left behind"


def _kitti_dict(folder: Path) -> dict:
    return {
        "sensor": {"name": "kitti", "path": str(folder)},
        "backend": {"name": "simple-icp"},
        "output": {"flush_every": 2},
        "rerun": {"enabled": False},
    }


def test_folder_turning_read_only_mid_run_keeps_earlier_files(tmpfs, kitti):
    output = tmpfs / "run"
    remount = lambda: subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)  # noqa: E731
    error = _run_with(_kitti_dict(kitti), output, _AfterFrame(2, remount))
    assert "Read-only file system" in str(error)
    assert f"could not write {output / 'removed.npz'}" in str(error)  # a flush's first file
    _check_earlier_outputs(output, 2)


def test_full_disk_while_writing_keeps_earlier_files(tmpfs, kitti):
    output = tmpfs / "run"

    def fill_the_disk():
        with open(tmpfs / "filler", "wb") as filler:
            try:
                while True:
                    filler.write(b"\0" * 65536)
                    filler.flush()
            except OSError as error:
                assert error.errno == errno.ENOSPC

    error = _run_with(_kitti_dict(kitti), output, _AfterFrame(2, fill_the_disk))
    assert "No space left on device" in str(error) and str(output / "removed.npz") in str(error)
    _check_earlier_outputs(output, 2)


def test_full_disk_without_tmpfs_via_a_failing_rename(tmp_path, kitti, monkeypatch):
    """The same with a failing writer, where no tmpfs can be mounted: ``os.replace`` raises ENOSPC."""
    import dynfilter.outputs as outputs

    output = tmp_path / "run"
    real_replace = os.replace

    def break_the_disk():
        def full(source, target):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(target))

        monkeypatch.setattr(outputs.os, "replace", full)

    error = _run_with(_kitti_dict(kitti), output, _AfterFrame(4, break_the_disk))
    monkeypatch.setattr(outputs.os, "replace", real_replace)
    assert "No space left on device" in str(error) and str(output / "removed.npz") in str(error)
    _check_earlier_outputs(output, 4)


def test_a_failed_flush_of_removed_npz_is_retried_whole(tmp_path, monkeypatch):
    """A flush that failed (disk full, Ctrl-C during the write) must not forget the frames it was writing."""
    import dynfilter.outputs as outputs
    from dynfilter.outputs import RemovedWriter

    writer = RemovedWriter(tmp_path / "removed.npz")
    writer.add(0, np.array([1, 2]))
    writer.flush()
    writer.add(1, np.array([3]))
    writer.add(2, np.array([], dtype=np.int64))

    def full(source, target):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(target))

    with monkeypatch.context() as patch:
        patch.setattr(outputs.os, "replace", full)
        with pytest.raises(UserError, match=r"removed\.npz: No space left on device"):
            writer.flush()
    assert sorted(read_removed(tmp_path / "removed.npz")) == [0]  # the previous archive is intact
    writer.flush()  # the disk has room again
    assert {k: v.tolist() for k, v in read_removed(tmp_path / "removed.npz").items()} == {0: [1, 2], 1: [3], 2: []}


def test_full_disk_through_the_cli_exits_2_naming_the_file(tmpfs, tmp_path, kitti):
    """A run into a tmpfs too small for its outputs: exit 2, the file named, the first error kept."""
    (tmpfs / "filler").write_bytes(b"\0" * (4 * 1024 * 1024 - 40 * 1024))  # leaves ~40 kB
    result, _ = run_kitti(tmp_path, kitti, "--output", tmpfs / "run", output={"flush_every": 1})
    assert_user_error(result, "No space left on device", str(tmpfs / "run"))
    assert "could not write" in result.stderr


# -- clean failure: user errors, bugs, --debug, Ctrl-C ----------------------------------------


def test_user_error_exits_2_with_one_line_and_debug_shows_the_traceback(tmp_path, kitti):
    config = kitti_config(kitti, tmp_path / "pipeline.toml", backend={"voxel_sise": 0.2})
    plain = dynfilter("run", config, "--output", tmp_path / "run")
    assert plain.returncode == 2 and "Traceback" not in plain.stderr
    assert plain.stderr.strip().splitlines() == [plain.stderr.strip()]  # one line
    assert plain.stderr.startswith("error: ") and "[backend] voxel_sise" in plain.stderr
    debug = dynfilter("--debug", "run", config, "--output", tmp_path / "run")
    assert debug.returncode != 0 and "Traceback" in debug.stderr
    assert "dynfilter.errors.ConfigError" in debug.stderr and "[backend] voxel_sise" in debug.stderr
    assert len(debug.stderr.splitlines()) > 10  # the whole stack


def test_a_bug_exits_1_with_a_traceback(tmp_path, kitti):
    """A programming error (injected: a stage raising ZeroDivisionError) is not dressed up as a user error."""
    config = kitti_config(kitti, tmp_path / "pipeline.toml")
    script = tmp_path / "buggy_dynfilter.py"
    script.write_text(
        "import sys\n"
        "import dynfilter.engine as engine\n"
        "def broken(frame, previous):\n"
        "    raise ZeroDivisionError('injected bug')\n"
        "engine.frame_problem = broken\n"
        "from dynfilter.cli import main\n"
        "sys.argv = ['dynfilter', *sys.argv[1:]]\n"
        "main()\n"
    )
    result = subprocess.run(
        [sys.executable, str(script), "run", str(config), "--output", str(tmp_path / "run"), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 1, result.stderr
    assert "Traceback (most recent call last)" in result.stderr and "ZeroDivisionError: injected bug" in result.stderr
    summary = summary_of(tmp_path / "run")
    assert summary["status"] == "interrupted" and "injected bug" in summary["interrupted"]


def test_ctrl_c_exits_130_and_keeps_the_outputs(tmp_path):
    import signal
    import time

    run = tmp_path / "run"
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dynfilter.cli",
            "run",
            "examples/corridor.toml",
            "--output",
            str(run),
            "--no-progress",
            *lidar_only_corridor(200, flush_every=2),
        ],
        cwd=Path(__file__).resolve().parents[1],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            trajectory = run / "trajectory.tum"
            if trajectory.is_file() and len(trajectory.read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, stderr
    assert "run interrupted by the user (Ctrl-C)" in stderr  # logged by the pipeline
    assert "Traceback" not in stderr
    summary = summary_of(run)
    # The last line says how far the run got, in the folder's own words (summary.json's frame count).
    frames = summary["frames"]
    assert (
        stderr.strip().splitlines()[-1]
        == f"interrupted after {frames} frames; the outputs in {run.absolute()} cover them"
    )
    assert summary["status"] == "interrupted" and "Ctrl-C" in summary["interrupted"]
    assert 2 <= summary["frames"] < 200
    assert len(read_trajectory(run / "trajectory.tum")[1]) == summary["frames"]
    assert sorted(read_removed(run / "removed.npz")) == list(range(summary["frames"]))


def _interrupted_in_frame_done(kitti: Path, output: Path, signals: int, after=lambda: None) -> list[str]:
    """Run on ``kitti`` with ``signals`` Ctrl-Cs sent from inside the first observer of frame 3;
    returns what ran of ``after`` (called once the signals are sent)."""
    import signal

    ran: list[str] = []

    def interrupt() -> None:
        for _ in range(signals):
            signal.raise_signal(signal.SIGINT)
        ran.append("after")
        after()

    validated = validate_config(_kitti_dict(kitti))
    observer = _AfterFrame(3, interrupt)
    validated.registry.manager.register(observer)
    try:
        with pytest.raises(KeyboardInterrupt):
            Pipeline(validated, output).run()
    finally:
        validated.registry.manager.unregister(observer)
    return ran


def test_ctrl_c_while_observers_take_a_frame_waits_for_all_of_them(kitti, tmp_path):
    # The signal lands while the first observer has frame 3 and the output writer not yet:
    # the frame is handed to every observer before the run stops, so the counts agree.
    output = tmp_path / "run"
    assert _interrupted_in_frame_done(kitti, output, signals=1) == ["after"]
    summary = summary_of(output)
    assert summary["status"] == "interrupted" and summary["frames"] == 4
    assert len(read_trajectory(output / "trajectory.tum")[1]) == 4
    assert sorted(read_removed(output / "removed.npz")) == [0, 1, 2, 3]


def test_more_ctrl_c_during_the_hand_over_are_held_too(kitti, tmp_path, caplog):
    import signal

    # Five Ctrl-C in the first observer: the frame still reaches every observer (one let through at once
    # once interrupted a bag part's sqlite set-up, and the bag was lost), then the run stops, once.
    output = tmp_path / "run"
    assert _interrupted_in_frame_done(kitti, output, signals=5) == ["after"]
    assert summary_of(output)["frames"] == 4
    assert len(read_trajectory(output / "trajectory.tum")[1]) == 4
    assert "already stopping" in caplog.text
    # And the run's handlers are the ones from before it.
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_held_signals_deliver_sigterm_to_the_handler_installed_before():
    import signal

    from dynfilter.run_signals import held_signals

    seen: list[str] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: seen.append("handler"))
    try:
        with held_signals():
            signal.raise_signal(signal.SIGTERM)
            seen.append("body finished")
        assert seen == ["body finished", "handler"]
    finally:
        signal.signal(signal.SIGTERM, previous)
