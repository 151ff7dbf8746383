"""[output.scans] folders: KITTI (with SemanticKITTI labels), PLY and PCD, read back by software we did not write
(dynfilter's kitti sensor, numpy, Open3D, KISS-ICP's own kiss_icp_pipeline)."""

from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np
import pytest

from dynfilter.config import build_provider, validate_config
from dynfilter.errors import ConfigErrors
from dynfilter.outputs import read_removed, read_trajectory
from dynfilter.pipeline import run_pipeline
from dynfilter.scans_out.labels import MOVING_PERSON, MOVING_SPEED, PERSON, STATIC, point_labels, read_label_file
from dynfilter.types import RemovalResult, TrackRecord

FRAMES = 12


def walkers_config(scans: dict, frames: int = FRAMES) -> dict:
    """The simulated walkers drive, LiDAR only; the moving-cluster filter removes the walking people."""
    return {
        "sensor": {"name": "simulated-corridor", "preset": "walkers", "frames": frames, "render_images": False},
        "removal": {"name": "none", "moving": {"enabled": True}},
        "backend": {"name": "kiss-icp"},
        "output": {"flush_every": 5, "overview": False, "scans": scans},
        "rerun": {"enabled": False},
    }


@pytest.fixture(scope="module")
def kitti_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("kitti") / "run"
    summary = run_pipeline(walkers_config({"format": "kitti", "mode": "flag"}), output_dir=run_dir)
    return run_dir, summary


def test_kitti_labels_are_semantic_kitti_and_match_removed_npz(kitti_run):
    run_dir, summary = kitti_run
    removed = read_removed(run_dir / "removed.npz")
    assert len(removed) == FRAMES and summary["points_removed"] > 1000  # the walkers were removed
    moving_frames = 0
    for index, indices in removed.items():
        raw = np.fromfile(run_dir / "scans" / "labels" / f"{index:06d}.label", dtype=np.uint32)
        scan = np.fromfile(run_dir / "scans" / "velodyne" / f"{index:06d}.bin", dtype=np.float32).reshape(-1, 4)
        assert len(raw) == len(scan)  # flag mode: every point, one label each
        labels = read_label_file(run_dir / "scans" / "labels" / f"{index:06d}.label")
        np.testing.assert_array_equal(np.flatnonzero(labels != STATIC), indices)
        # The moving filter only removes clusters it saw move: all of them are moving people.
        assert set(np.unique(labels[indices]).tolist()) <= {MOVING_PERSON}
        moving_frames += bool(len(indices))
    assert moving_frames >= FRAMES // 3  # 5 of 12: the filter needs a few scans to see a cluster move


def test_kitti_folder_reads_back_through_the_kitti_sensor(kitti_run):
    run_dir, _ = kitti_run
    sensor = build_provider("sensor", "kitti", path=run_dir / "scans")
    truth = build_provider("sensor", "simulated-corridor", preset="walkers", frames=FRAMES, render_images=False)
    times, poses = read_trajectory(run_dir / "trajectory.tum")
    read = list(sensor.frames())
    assert len(read) == FRAMES
    for frame, original, timestamp, pose in zip(read, truth.frames(), times, poses):
        np.testing.assert_array_equal(frame.points, original.points)
        np.testing.assert_array_equal(frame.intensity, original.intensity)
        assert frame.timestamp == pytest.approx(timestamp, abs=1e-9)
        # poses.txt holds dynfilter's poses; the kitti sensor reads them back as the LiDAR's (frame 0 = origin)
        np.testing.assert_allclose(frame.ground_truth.pose, np.linalg.inv(poses[0]) @ pose, atol=1e-6)


@pytest.mark.skipif(shutil.which("kiss_icp_pipeline") is None, reason="kiss-icp's command line is not installed")
def test_kiss_icp_pipeline_reads_the_kitti_folder(kitti_run, tmp_path):
    run_dir, _ = kitti_run
    environment = {**os.environ, "kiss_icp_out_dir": str(tmp_path / "kiss")}
    subprocess.run(
        ["kiss_icp_pipeline", str(run_dir / "scans" / "velodyne")],
        check=True,
        env=environment,
        capture_output=True,
        timeout=300,
    )
    (poses_file,) = (tmp_path / "kiss" / "latest").glob("*_poses.npy")
    poses = np.load(poses_file)
    assert poses.shape == (FRAMES, 4, 4)
    assert np.isfinite(poses).all()
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    # It registered the scans: the robot drives forward (+x) on the floor. (Not the distance: in the
    # straight corridor, with 15 scans, KISS-ICP sees little of the motion along the corridor.)
    assert poses[-1, 0, 3] > 0.02 and abs(poses[-1, 2, 3]) < 0.05


@pytest.mark.parametrize(("suffix", "mode"), [("ply", "drop"), ("pcd", "flag")])
def test_ply_pcd_folders_read_by_open3d_with_every_field(tmp_path, suffix, mode):
    import open3d as o3d

    frames = 6
    run_dir = tmp_path / "run"
    run_pipeline(walkers_config({"format": suffix, "mode": mode}, frames=frames), output_dir=run_dir)
    removed = read_removed(run_dir / "removed.npz")
    truth = build_provider("sensor", "simulated-corridor", preset="walkers", frames=frames, render_images=False)
    times = np.loadtxt(run_dir / "scans" / "times.txt")
    for frame, timestamp in zip(truth.frames(), times):
        assert timestamp == pytest.approx(frame.timestamp)
        cloud = o3d.t.io.read_point_cloud(str(run_dir / "scans" / f"{frame.index:06d}.{suffix}"))
        kept = np.ones(len(frame.points), dtype=bool)
        kept[removed[frame.index]] = False
        rows = np.flatnonzero(kept) if mode == "drop" else np.arange(len(frame.points))
        np.testing.assert_array_equal(cloud.point.positions.numpy(), frame.points[rows])
        np.testing.assert_array_equal(cloud.point["intensity"].numpy().ravel(), frame.intensity[rows])
        np.testing.assert_array_equal(cloud.point["time"].numpy().ravel(), frame.point_times[rows].astype(np.float32))
        np.testing.assert_array_equal(cloud.point["ring"].numpy().ravel(), frame.ring[rows])
        if mode == "flag":
            np.testing.assert_array_equal(np.flatnonzero(cloud.point["dynamic"].numpy().ravel()), removed[frame.index])
        else:
            assert "dynamic" not in cloud.point


def test_person_labels_moving_only_where_the_removal_measured_motion():
    def track(number, points, speed):
        zero = np.zeros(3)
        return TrackRecord(number, "person", zero, zero, np.array([speed, 0.0, 0.0]), np.array(points), 3, 0, True)

    tracks = [track(1, [1, 2], 1.1), track(2, [5, 6], 0.5 * MOVING_SPEED)]  # walking, standing
    removal = RemovalResult(np.array([1, 2, 5, 6, 8]), tracks=tracks)
    labels = point_labels(10, removal)
    assert labels.dtype == np.uint32
    np.testing.assert_array_equal(
        labels, [STATIC, MOVING_PERSON, MOVING_PERSON, STATIC, STATIC, PERSON, PERSON, STATIC, PERSON, STATIC]
    )


def test_scans_table_errors_name_the_table_and_key():
    with pytest.raises(ConfigErrors) as error:
        run_pipeline(walkers_config({"format": "las", "mdoe": "flag"}))
    text = str(error.value)
    assert "[output.scans] format" in text and "'kitti'" in text
    assert "[output.scans] mdoe" in text and "did you mean 'mode'" in text


@pytest.mark.parametrize("where", ["the input", "its parent"])
def test_filtered_scans_never_go_where_the_recording_is_read(kitti_run, tmp_path, where):
    """``dynfilter filter rec --output rec --overwrite`` replaced the recording's own scans (or a bag's
    folder): refused before anything is read or written, the recording byte for byte as it was."""
    from dynfilter.errors import ConfigError
    from dynfilter.scans_out.filter_command import filter_recording

    recording = tmp_path / "parent" / "recording"
    shutil.copytree(kitti_run[0] / "scans", recording)
    before = {p.relative_to(recording): p.read_bytes() for p in recording.rglob("*") if p.is_file()}
    output = {"the input": recording, "its parent": recording.parent}[where]
    with pytest.raises(ConfigError, match=r"the recording read by \[sensor\] path") as raised:
        filter_recording(recording, output, overwrite=True, run_dir=tmp_path / "run", progress=False)
    assert "[output.scans] path" in str(raised.value)
    after = {p.relative_to(recording): p.read_bytes() for p in recording.rglob("*") if p.is_file()}
    assert after == before
    assert not (tmp_path / "run").exists()


def test_a_rigs_recordings_are_checked_too_and_a_folder_beside_them_is_fine(kitti_run, tmp_path):
    """The rig's LiDAR recording is in a sub-table (relative to base_dir): it was not checked, and
    ``--overwrite`` rewrote its scans; an output inside base_dir (beside the recordings) was refused."""
    from dynfilter.errors import ConfigError

    shutil.copytree(kitti_run[0] / "scans", tmp_path / "lidar_rec")
    rig = {"name": "rig", "base_dir": str(tmp_path), "lidar": {"name": "kitti", "path": "lidar_rec"}}

    def config(output):
        return {"sensor": rig, "output": {"scans": {"format": "kitti", "path": str(output)}}}

    with pytest.raises(ConfigError, match=r"is the recording read by \[sensor\] lidar.path = "):
        validate_config(config(tmp_path / "lidar_rec"))
    validate_config(config(tmp_path / "filtered"))  # inside base_dir, beside the recording


def test_a_bag_storage_with_a_folder_format_is_refused_and_alone_asks_for_a_bag(kitti_run, tmp_path):
    """``--storage mcap --format kitti`` wrote a KITTI folder, the flag ignored without a word."""
    from dynfilter.errors import UserError
    from dynfilter.scans_out.filter_command import filter_config

    recording = kitti_run[0] / "scans"
    with pytest.raises(UserError, match="--storage mcap is a bag's storage: it needs --format rosbag"):
        filter_config(recording, tmp_path / "out", format_="kitti", storage="mcap")
    assert filter_config(recording, tmp_path / "out", storage="mcap")["output"]["scans"]["format"] == "rosbag"


def test_a_bag_path_ending_in_dot_bag_is_a_ros1_bag(tmp_path):
    """``--format rosbag --output out.bag`` from a non-bag input wrote a sqlite3 folder named out.bag,
    which rosbags (and ROS tools) then read as a ROS 1 bag and could not open."""
    from dynfilter.errors import ConfigError

    out = tmp_path / "out.bag"
    run_pipeline(walkers_config({"format": "rosbag", "path": str(out)}, frames=3), output_dir=tmp_path / "run")
    assert out.is_file() and len(build_provider("sensor", "rosbag", path=out)) == 3
    with pytest.raises(ConfigError, match=r"\[output.scans\] path: a ROS 2 bag \(mcap\) is a folder"):
        validate_config(walkers_config({"format": "rosbag", "storage": "mcap", "path": str(out)}))


def test_a_scans_path_that_is_a_file_or_holds_the_run_is_refused_before_the_run(tmp_path):
    from dynfilter.errors import UserError

    afile = tmp_path / "afile"
    afile.write_text("a user's file")
    for path, message in (
        (afile, r"path .*afile is a file; expected a folder"),
        (afile / "sub", r"cannot create it: .*afile is a file, not a folder"),
    ):
        with pytest.raises(UserError, match=message):
            run_pipeline(walkers_config({"format": "kitti", "path": str(path)}, frames=2), output_dir=tmp_path / "r")
        assert not (tmp_path / "r").exists()
    # The scans around the run folder: --overwrite would have deleted the run's folder with the user's files.
    nest = tmp_path / "nest"
    nest.mkdir()
    (nest / "keep.txt").write_text("mine")
    for scans in ({"format": "rosbag", "path": str(nest)}, {"format": "kitti", "path": str(nest)}):
        with pytest.raises(UserError, match=r"holds the run folder .*nest/run: the scans and the run's outputs"):
            run_pipeline(walkers_config(scans, frames=2), output_dir=nest / "run", overwrite=True)
    assert [p.name for p in nest.iterdir()] == ["keep.txt"]


def test_overwrite_replaces_only_what_the_writer_writes(tmp_path):
    from dynfilter.errors import UserError

    # A folder (or file) that is no bag is never deleted for a bag, even with --overwrite.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("mine")
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    for path, what in ((mine, "a folder without metadata.yaml"), (notes, "a file without the #ROSBAG V2.0 header")):
        scans = {"format": "rosbag", "storage": "ros1" if path == notes else "sqlite3", "path": str(path)}
        with pytest.raises(UserError, match=rf"holds something that is not a ROS bag \({what}\)"):
            run_pipeline(walkers_config(scans, frames=2), output_dir=tmp_path / "r", overwrite=True)
    assert (mine / "keep.txt").read_text() == "mine" and notes.read_text() == "mine"
    # An empty folder is no one's bag: the bag is written there.
    empty = tmp_path / "empty"
    empty.mkdir()
    run_pipeline(walkers_config({"format": "rosbag", "path": str(empty)}, frames=2), output_dir=tmp_path / "r1")
    assert (empty / "metadata.yaml").is_file()
    # A PLY folder: the six-digit scans are the writer's; 2024_site_map.ply is the user's.
    plys = tmp_path / "plys"
    plys.mkdir()
    (plys / "2024_site_map.ply").write_text("mine")
    run_pipeline(walkers_config({"format": "ply", "path": str(plys)}, frames=2), output_dir=tmp_path / "r2")
    run_pipeline(
        walkers_config({"format": "ply", "path": str(plys)}, frames=2), output_dir=tmp_path / "r3", overwrite=True
    )
    assert sorted(p.name for p in plys.iterdir()) == ["000000.ply", "000001.ply", "2024_site_map.ply", "times.txt"]
