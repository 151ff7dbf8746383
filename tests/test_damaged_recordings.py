"""Recordings damaged on disk: a label file of random bytes, garbage inside a bag, a bag's metadata
announcing scans it does not hold, and simulated images too large to allocate.

Each damage is built here from a real recording (a copy of a shared KITTI-style folder, or a bag
written with rosbags' own writers), and read by the real sensors and the real command line:
a damaged frame is skipped, a recording damaged from some point on stops the run with a
one-line error naming it (the frames before it keep their outputs), a value that cannot work
is rejected by the config's validation.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import tempfile

import numpy as np
import pytest
from reliability_helpers import invoke, write_kitti_folder
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore
from test_bad_input import assert_user_error

from dynfilter.config import build_provider, validate_config
from dynfilter.errors import ConfigError, InputError
from dynfilter.frame_source import FrameSource
from dynfilter_sensors import ros_messages as rm

NOT_TEXT = b"\xff\xfe" + np.random.default_rng(3).bytes(2998)  # never UTF-8: 0xff is no UTF-8 byte


def summary_of(run) -> dict:
    return json.loads((run / "summary.json").read_text())


# -- 1. KITTI text files that are not text -------------------------------------------------------


def test_a_label_file_of_random_bytes_leaves_its_frame_without_labels(tmp_path, shared_dir):
    """Labels are for evaluation: a damaged one is a warning, and the scan is still filtered (a
    ``dynfilter filter`` output must not lose it)."""
    folder = shutil.copytree(shared_dir / "data" / "argoverse_kitti_peds", tmp_path / "argoverse")
    label = folder / "label_2" / "000001.txt"
    label.write_bytes(NOT_TEXT)
    result = invoke("run", "--input", folder, "--output", tmp_path / "run", "--no-progress")
    assert result.returncode == 0, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr
    summary = summary_of(tmp_path / "run")
    assert summary["frames"] == 3 and not summary["skipped_frames"]
    [warning] = [w for w in summary["warnings"] if w["frame"] == 1 and str(label) in w["warning"]]
    assert (
        "not a UTF-8 text label file" in warning["warning"] and "without its ground-truth labels" in warning["warning"]
    )


def _raw_layout(root):
    """A KITTI raw folder (velodyne_points/data/, velodyne_points/timestamps.txt) from an odometry one."""
    (root / "velodyne_points").mkdir()
    (root / "velodyne").rename(root / "velodyne_points" / "data")
    (root / "times.txt").unlink()
    return {"path": root}, root / "velodyne_points" / "timestamps.txt"


def _tracking_layout(root):
    """A KITTI tracking folder (velodyne/0000/, calib/0000.txt, label_02/0000.txt) from an odometry one."""
    (root / "velodyne").rename(root / "scans")
    (root / "velodyne").mkdir()
    (root / "scans").rename(root / "velodyne" / "0000")
    for name in ("calib", "label_02"):
        (root / name).mkdir()
    (root / "calib.txt").rename(root / "calib" / "0000.txt")
    return {"path": root, "sequence": "0000"}, root / "label_02" / "0000.txt"


@pytest.mark.parametrize(
    "layout, what",
    [
        (lambda root: ({"path": root}, root / "poses.txt"), "pose file"),
        (_raw_layout, "timestamps file"),
        (_tracking_layout, "label file"),
    ],
)
def test_a_sequence_file_of_random_bytes_is_an_error_naming_it(tmp_path, layout, what):
    options, damaged = layout(write_kitti_folder(tmp_path / "kitti", 3, images=False))
    damaged.write_bytes(NOT_TEXT)
    with pytest.raises(InputError, match=f"not a UTF-8 text {what}") as raised:
        build_provider("sensor", "kitti", **options)
    assert str(damaged) in str(raised.value)


# -- 2. and 3. ROS bags --------------------------------------------------------------------------


def scan_points(k: int, count: int) -> np.ndarray:
    return np.random.default_rng(k).uniform(-10, 10, (count, 3)).astype(np.float32)


def write_bag(path, kind: str, scans: int, points: int):
    """``scans`` PointCloud2 messages on /points at 10 Hz: a ROS 1 .bag, or a ROS 2 sqlite3 or mcap bag
    (``kind`` + ``"+zstd"``: its storage file zstd-compressed whole, ``x.db3.zstd``)."""
    typestore = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    if kind == "ros1":
        writer, serialize = Writer1(path), typestore.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if kind.startswith("mcap") else StoragePlugin.SQLITE3
        writer, serialize = Writer2(path, version=9, storage_plugin=plugin), typestore.serialize_cdr
        if kind.endswith("+zstd"):
            writer.set_compression(CompressionMode.FILE, CompressionFormat.ZSTD)
    with writer:
        connection = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=typestore)
        for k in range(scans):
            t = 100.0 + 0.1 * k
            message = rm.make_pointcloud2(typestore, t, "lidar", scan_points(k, points))
            writer.write(connection, int(round(t * 1e9)), serialize(message, connection.msgtype))
    return path


def bag_config(tmp_path, bag):
    config = tmp_path / "pipeline.toml"
    config.write_text(f'[sensor]\nname = "rosbag"\npath = "{bag}"\n[rerun]\nenabled = false\n')
    return config


@pytest.mark.parametrize("reader", ["tum list file", "folder calibration", "tracking boxes"])
def test_other_text_files_of_random_bytes_are_errors_naming_them(tmp_path, reader):
    """The same damage for the other readers of text files (they raised UnicodeDecodeError)."""
    from dynfilter.image_detection import load_kitti_tracking_boxes
    from dynfilter_sensors.folder import read_folder_calibration
    from dynfilter_sensors.tum_rgbd import read_file_list

    path = tmp_path / {"tum list file": "rgb.txt", "folder calibration": "calib.toml"}.get(reader, "0000.txt")
    path.write_bytes(NOT_TEXT)
    read = {
        "tum list file": read_file_list,
        "folder calibration": read_folder_calibration,
        "tracking boxes": lambda p: load_kitti_tracking_boxes(p, [0]),
    }[reader]
    with pytest.raises(InputError, match=rf"{path.name}: not a UTF-8 text .* \(byte 0 cannot be decoded\); expected"):
        read(path)


@pytest.mark.parametrize("kind", ["sqlite3", "ros1", "mcap"])
def test_garbage_in_the_middle_of_a_bag_stops_the_run_there(tmp_path, kind):
    bag = write_bag(tmp_path / ("run.bag" if kind == "ros1" else "run"), kind, scans=12, points=30000)
    storage = bag if kind == "ros1" else next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    data = bytearray(storage.read_bytes())
    # 200 kB of garbage over scan 6: inside its data for sqlite3 (the overflow pages of that one row),
    # from 100 kB before its end into the records after it in a .bag or .mcap (inside the data they
    # would only change point values).
    body = scan_points(6, 30000).tobytes()
    at = data.find(body[100_000:100_064] if kind == "sqlite3" else body[-100_000:-99_936])
    assert at > 0
    data[at : at + 200_000] = np.random.default_rng(7).bytes(200_000)
    storage.write_bytes(bytes(data))

    run = tmp_path / "out"
    result = invoke("run", bag_config(tmp_path, bag), "--output", run, "--no-progress")
    assert_user_error(result, str(bag), "damaged bag")
    if kind == "sqlite3":
        assert "CorruptError: database disk image is malformed" in result.stderr
    # Stopped at the damage, the frames before it in the outputs, as for any stopped run.
    summary = summary_of(run)
    assert not summary["complete"] and "damaged bag" in summary["interrupted"]
    assert 1 <= summary["frames"] < 12
    assert len((run / "trajectory.tum").read_text().splitlines()) == summary["frames"]


@pytest.mark.parametrize("kind", ["sqlite3", "mcap", "sqlite3+zstd", "mcap+zstd"])
def test_a_metadata_message_count_larger_than_the_bag_is_not_trusted(tmp_path, kind, caplog):
    """Also for a compressed bag: its storage is decompressed to count it (it stopped with "damaged bag")."""
    bag = write_bag(tmp_path / "run", kind, scans=8, points=2000)
    metadata = bag / "metadata.yaml"
    text = metadata.read_text()
    assert "message_count: 8" in text
    metadata.write_text(text.replace("message_count: 8", "message_count: 99999"))

    sensor = build_provider("sensor", "rosbag", path=bag)
    assert len(sensor) == 8 and len(FrameSource(sensor)) == 8  # the progress bar's total, and resume's
    sensor.close()
    run = tmp_path / "out"
    with caplog.at_level(logging.WARNING):
        result = invoke("run", "--input", bag, "--output", run, "--no-progress")
    assert result.returncode == 0, (result.returncode, result.stderr)
    summary = summary_of(run)
    assert summary["complete"] and summary["frames"] == 8 and summary["skipped_frames"] == []
    said = [r.getMessage() for r in caplog.records if "although its metadata announces" in r.getMessage()]
    assert len(said) == 1, said
    assert f"{bag}: the bag holds 8 scans on /points although its metadata announces 99999" in said[0]
    assert [w["warning"] for w in summary["warnings"]] == [said[0].removeprefix("rosbag: ")]


def test_a_stray_storage_file_beside_a_bag_is_not_counted_as_its(tmp_path):
    """Another bag's .db3 copied into a bag's folder: counted with the bag's (5 scans for 3), then
    "damaged bag: its messages end before scan 3"; rosbags reads only the files metadata.yaml lists."""
    bag = write_bag(tmp_path / "run", "sqlite3", scans=3, points=500)
    other = write_bag(tmp_path / "other", "sqlite3", scans=2, points=500)
    shutil.copy(next(other.glob("*.db3")), bag / "stray.db3")
    sensor = build_provider("sensor", "rosbag", path=bag)
    assert len(sensor) == 3 and [frame.index for frame in sensor.frames()] == [0, 1, 2]
    sensor.close()


# -- 4. simulated images ------------------------------------------------------------------------------


@pytest.mark.parametrize("sensor", ["simulated-corridor", "simulated-world"])
def test_a_simulated_image_larger_than_any_camera_is_rejected_by_the_config(sensor):
    with pytest.raises(ConfigError) as raised:
        validate_config({"sensor": {"name": sensor, "image_width": 200000, "image_height": 200000}})
    message = str(raised.value)
    assert "[sensor] image_width: expected a value <= 8192, got 200000" in message
    assert "[sensor] image_height: expected a value <= 8192, got 200000" in message
    validate_config({"sensor": {"name": sensor, "image_width": 8192, "image_height": 8192}})


def test_a_simulated_camera_offset_beyond_seconds_is_rejected_by_the_config():
    """1e300 ms was accepted: the images of another age of the universe, and 25 points removed instead of ~1164."""
    with pytest.raises(ConfigError, match=r"\[sensor\] camera_time_offset_ms: expected a value <= 10000"):
        validate_config({"sensor": {"name": "simulated-corridor", "camera_time_offset_ms": 1e300}})
    validate_config({"sensor": {"name": "simulated-corridor", "camera_time_offset_ms": -250.0}})


def test_input_that_is_a_damaged_bag_says_what_is_wrong_with_it(tmp_path):
    """``--input`` on a damaged bag said only "not a format any sensor recognises"."""
    bag = write_bag(tmp_path / "bag", "sqlite3", 3, 500)
    (bag / "metadata.yaml").write_bytes(NOT_TEXT)
    result = invoke("run", "--input", bag, "--output", tmp_path / "run", "--no-progress")
    assert_user_error(result, str(bag), "not a readable ROS bag")
    (bag / "metadata.yaml").unlink()
    result = invoke("run", "--input", bag, "--output", tmp_path / "run", "--no-progress")
    assert_user_error(result, str(bag), "holds ROS 2 storage files", "but no metadata.yaml")


def test_text_files_saved_with_a_byte_order_mark_read(tmp_path):
    """Windows editors write a BOM: a calibration.toml or times.txt with one was refused."""
    from dynfilter.api import read_text_lines
    from dynfilter_sensors.kitti_formats import read_times

    times = tmp_path / "times.txt"
    times.write_bytes(b"\xef\xbb\xbf0.0\n0.1\n")
    assert read_times(times).tolist() == [0.0, 0.1]
    assert read_text_lines(times, "times file", "seconds") == ["0.0", "0.1"]


@pytest.mark.parametrize("kind", ["sqlite3+zstd", "mcap+zstd"])
def test_a_compressed_bag_is_decompressed_once_per_process(tmp_path, monkeypatch, kind):
    """rosbags decompresses a file-compressed bag into the temporary folder at each open: run --input
    did it nine times (the format guess; the topics, counts, /tf_static and scans of the sensor built to
    look for cameras, then of the run's). Now once, and the run is the uncompressed bag's."""
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    trajectories = {}
    for name in (kind, kind.removesuffix("+zstd")):
        bag = write_bag(tmp_path / name, name, scans=5, points=3000)
        run = tmp_path / f"out-{name}"
        result = invoke("run", "--input", bag, "--output", run, "--no-progress", "--set", "rerun.enabled=false")
        assert result.returncode == 0, (result.returncode, result.stderr)
        trajectories[name] = (run / "trajectory.tum").read_text()
    assert len(trajectories[kind].splitlines()) == 5 and len(set(trajectories.values())) == 1
    assert [path.name.startswith("dynfilter-bag-") for path in scratch.iterdir()] == [True]  # (nothing else left)
    # The same bag written again with other scans is not read from the old copy, which is removed.
    shutil.rmtree(tmp_path / kind)
    sensor = build_provider("sensor", "rosbag", path=write_bag(tmp_path / kind, kind, scans=7, points=500))
    assert len(sensor) == 7 and len(list(FrameSource(sensor).frames())) == 7
    sensor.close()
    assert len(list(scratch.glob("dynfilter-bag-*"))) == 1  # (the old copy removed)


def test_a_full_temporary_folder_while_a_compressed_bag_is_read_is_an_error_naming_it(tmp_path, monkeypatch):
    from test_bad_input import _mount_tmpfs

    bag = write_bag(tmp_path / "run", "sqlite3+zstd", scans=4, points=60_000)
    scratch = tmp_path / "tmp"
    if not _mount_tmpfs(scratch, "size=256k"):
        pytest.skip("needs root and mount -t tmpfs")
    try:
        monkeypatch.setattr(tempfile, "tempdir", str(scratch))
        result = invoke("run", "--input", bag, "--output", tmp_path / "out", "--no-progress")
        assert_user_error(result, f"{bag}: cannot decompress the bag to read it (No space left on device")
        assert "TMPDIR" in result.stderr and "Traceback" not in result.stderr
        assert list(scratch.iterdir()) == []  # the partial copy is not left behind
    finally:
        subprocess.run(["umount", "-l", str(scratch)], capture_output=True)


def test_a_full_temporary_folder_while_a_compressed_bag_is_copied_is_an_error_naming_it(tmp_path, monkeypatch):
    """rosbags decompresses a file-compressed bag into the temporary folder for each reader: the sensor's
    copy fits, the scans writer's second one does not (a traceback, exit 1, before)."""
    from test_bad_input import _mount_tmpfs

    bag = write_bag(tmp_path / "run", "sqlite3+zstd", scans=4, points=60_000)
    unpacked = sum(f.stat().st_size for f in bag.iterdir()) * 1.05  # (random points hardly compress)
    scratch = tmp_path / "tmp"
    if not _mount_tmpfs(scratch, f"size={int(unpacked * 1.5)}"):
        pytest.skip("needs root and mount -t tmpfs")
    try:
        monkeypatch.setattr(tempfile, "tempdir", str(scratch))
        result = invoke("filter", bag, "--output", tmp_path / "filtered", "--run-dir", tmp_path / "r", "--no-progress")
        assert_user_error(result, f"{bag}: cannot open the bag to copy it through (No space left on device")
        assert "Traceback" not in result.stderr
    finally:
        subprocess.run(["umount", "-l", str(scratch)], capture_output=True)
