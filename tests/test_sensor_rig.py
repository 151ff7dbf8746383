"""Sensor ``rig``: a VLP-16 pcap playback + an L515 .db3 playback + a wheel-odometry file."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import numpy as np
import pytest

from dynfilter.config import validate_config
from dynfilter.errors import ConfigError
from dynfilter.geometry import invert, pose_to_tum, yaw_transform
from dynfilter.types import CameraIntrinsics
from dynfilter_sensors import velodyne_packets as vp
from dynfilter_sensors.realsense_recording import record_software_device
from dynfilter_sensors.rosbag import transform_from_xyz_rpy

REPO = Path(__file__).resolve().parents[1]
CAMERA_XYZ_RPY = [0.10, 0.0, -0.15, -np.pi / 2, 0.0, -np.pi / 2]
LIDAR_IN_BASE = [0.0, 0.0, 0.6, 0.0, 0.0, 0.0]
K = CameraIntrinsics(48, 36, 40.0, 40.0, 23.5, 17.5)
CAMERA_FRAMES = 4


def base_pose(t: float) -> np.ndarray:
    return yaw_transform(0.4 * t, 0.05 * t, 0.2 * t)


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A recorded run: 3 LiDAR rotations from t = 1.0 s, L515 frames at 10 Hz from 1.0 s, odometry at 50 Hz."""
    folder = tmp_path_factory.mktemp("robot_run")
    packets = vp.simulated_packets(rotations=3, start_time_us=1_000_000.0)
    vp.write_pcap(folder / "vlp16.pcap", packets)
    depths = [np.full((K.height, K.width), 8000 + 400 * k, np.uint16) for k in range(CAMERA_FRAMES)]
    colours = [np.full((K.height, K.width, 3), (30 * k, 60, 90), np.uint8) for k in range(CAMERA_FRAMES)]
    record_software_device(
        folder / "l515.db3", depths, colours, depth_intrinsics=K, color_intrinsics=K, fps=10, start_ms=1000.0
    )
    times = 0.9 + 0.02 * np.arange(40)
    (folder / "odometry.txt").write_text(
        "".join(f"{t:.6f} " + " ".join(f"{v:.12f}" for v in pose_to_tum(base_pose(t))) + "\n" for t in times)
    )
    return folder


def rig_config(folder: Path, **camera_extra) -> dict:
    return {
        "sensor": {
            "name": "rig",
            "base_dir": str(folder),
            "pair_tolerance": 0.02,
            "lidar": {"name": "vlp16", "path": "vlp16.pcap"},
            "cameras": [
                {
                    "name": "l515",
                    "path": "l515.db3",
                    "camera_name": "front",
                    "point_stride": 1,
                    "camera_xyz_rpy": CAMERA_XYZ_RPY,
                    **camera_extra,
                }
            ],
            "odometry": {"path": "odometry.txt", "lidar_in_base_xyz_rpy": LIDAR_IN_BASE},
        }
    }


def build(config: dict):
    return validate_config(config).stages["sensor"].build()


def test_rig_pairs_lidar_camera_and_odometry(run_folder):
    sensor = build(rig_config(run_folder))
    frames = list(sensor.frames())
    assert len(frames) >= 3
    T_camera_lidar = invert(transform_from_xyz_rpy(CAMERA_XYZ_RPY))
    T_base_lidar = transform_from_xyz_rpy(LIDAR_IN_BASE)
    paired = 0
    for frame in frames:
        assert 20000 < len(frame.points) < 30000  # the VLP-16's points, not the camera's
        assert np.allclose(frame.odometry, base_pose(frame.timestamp) @ T_base_lidar, atol=1e-4)
        k = int(round((frame.timestamp - 1.0) / 0.1))
        if k < CAMERA_FRAMES:
            view = frame.camera("front")
            paired += 1
            assert abs(view.timestamp - frame.timestamp) <= 0.02
            assert view.image[0, 0].tolist() == [30 * k, 60, 90]
            assert view.depth[5, 5] == pytest.approx((8000 + 400 * k) * 0.00025, abs=1e-4)
            assert np.allclose(view.T_camera_lidar, T_camera_lidar)
            assert view.intrinsics == K
    assert paired >= 3


def test_camera_out_of_time_is_flagged(run_folder):
    frames = list(build(rig_config(run_folder, time_offset=0.05)).frames())
    assert frames and all(not f.cameras for f in frames)
    assert all(any("no frame of sensor.cameras[0]" in w for w in f.warnings) for f in frames)


def test_sub_tables_are_validated_like_sensor_tables(run_folder):
    config = rig_config(run_folder)
    config["sensor"]["lidar"]["prot"] = 2368
    with pytest.raises(ConfigError, match=r"\[sensor.lidar\] prot.*did you mean 'port'"):
        build(config)
    config = rig_config(run_folder)
    del config["sensor"]["cameras"][0]["camera_xyz_rpy"]
    with pytest.raises(ConfigError, match=r"\[sensor.cameras\[0\]\] camera_xyz_rpy: a rig camera needs"):
        build(config)
    config = rig_config(run_folder)
    config["sensor"]["cameras"][0]["name"] = "l51"
    with pytest.raises(ConfigError, match="did you mean 'l515'"):
        build(config)
    config = rig_config(run_folder)
    config["sensor"]["odometry"]["path"] = "missing.txt"
    with pytest.raises(ConfigError, match=r"\[sensor.odometry\] path: path does not exist"):
        build(config)
    config = rig_config(run_folder)
    config["sensor"]["cameras"][0]["on_corrupt_frame"] = "error"
    with pytest.raises(ConfigError, match=r"\[sensor.cameras\[0\]\] on_corrupt_frame: .*moved to the \[pipeline\]"):
        build(config)


def test_example_robot_config_validates(run_folder, tmp_path):
    """examples/robot.toml builds a rig once its recordings exist (here: the synthetic run)."""
    raw = tomllib.loads((REPO / "examples" / "robot.toml").read_text())
    raw = copy.deepcopy(raw)
    (tmp_path / "robot_run").symlink_to(run_folder, target_is_directory=True)
    raw["sensor"]["base_dir"] = str(tmp_path)
    config = validate_config(raw, base_dir=tmp_path)
    assert config.stages["detector"].entry.name == "yolo"
    sensor = config.stages["sensor"].build()
    frame = next(iter(sensor.frames()))
    assert frame.camera("front").image.shape == (K.height, K.width, 3)
    assert frame.odometry is not None


def test_frame_count_is_the_lidars_when_known(run_folder, tmp_path):
    # A pcap's scan count is not known ahead: no __len__ (the progress bar shows no total).
    assert not hasattr(build(rig_config(run_folder)), "__len__")
    kitti = write_small_kitti(tmp_path)
    config = {"sensor": {"name": "rig", "lidar": {"name": "kitti", "path": str(kitti), "images": False}}}
    assert len(build(config)) == 2


def write_small_kitti(root: Path) -> Path:
    (root / "velodyne").mkdir(parents=True)
    for k in range(2):
        np.zeros((10, 4), np.float32).tofile(root / "velodyne" / f"{k:06d}.bin")
    row = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])
    (root / "calib.txt").write_text(f"P2: 100 0 50 0 0 100 50 0 0 0 1 0\nTr: {row}\n")
    return root


def test_corrupt_camera_and_lidar_frames_are_reported_not_dropped(tmp_path):
    from test_sensor_folder import write_folder

    from dynfilter.frame_source import FrameSource

    lidar = write_folder(tmp_path / "lidar", images=False, calibration="none")
    camera = write_folder(tmp_path / "camera")
    (camera / "images" / "000002.png").write_bytes(b"not a png")
    config = {
        "sensor": {
            "name": "rig",
            "pair_tolerance": 0.02,
            "lidar": {"name": "folder", "path": str(lidar)},
            "cameras": [{"name": "folder", "path": str(camera), "camera_xyz_rpy": CAMERA_XYZ_RPY}],
        }
    }
    sensor = build(config)
    assert len(sensor) == 4
    frames = list(FrameSource(sensor).frames())
    assert [f.index for f in frames] == [0, 1, 2, 3]
    notes = [(f.index, w) for f in frames for w in f.warnings]
    skipped = [(index, w) for index, w in notes if "skipped" in w]
    assert len(skipped) == 1 and "frame 2 of sensor.cameras[0] skipped" in skipped[0][1]
    assert "000002.png" in skipped[0][1]
    assert (2, "no frame of sensor.cameras[0] within 0.02 s of the scan") in notes
    assert [len(f.cameras) for f in frames] == [1, 1, 0, 1]
    # Any order: an earlier scan reads the cameras again from their start.
    assert sensor.read(3).cameras and sensor.read(0).cameras[0].timestamp == pytest.approx(10.0)
    # A corrupt LiDAR scan is the LiDAR sensor's CorruptFrame: skipped and counted by the core.
    scan = lidar / "scans" / "000001.pcd"
    scan.write_bytes(scan.read_bytes()[:-10])
    source = FrameSource(build(config))
    assert [f.index for f in source.frames()] == [0, 2, 3]
    assert source.skipped[0][0] == 1 and "000001.pcd" in source.skipped[0][1]
