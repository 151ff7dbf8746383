"""Sensor ``tum-rgbd``: a small synthetic TUM RGB-D sequence written with OpenCV."""

from __future__ import annotations

import logging
import os

import cv2
import numpy as np
import pytest

from dynfilter.errors import CorruptFrame, InputError
from dynfilter.frame_source import FrameSource
from dynfilter.geometry import T_LIDAR_CAMERA_AXES, invert, pose_to_tum, transform_points, yaw_transform
from dynfilter.plugins import load_registry
from dynfilter_sensors.tum_rgbd import associate

W, H, FRAMES = 64, 48, 6
FX, FY, CX, CY = 60.0, 61.0, 31.5, 23.5


def make_sensor(**options):
    entry = load_registry().get("sensor", "tum-rgbd")
    defaults = {o.name: o.default for o in entry.provider.options}
    return entry.provider.create({**defaults, "intrinsics": [FX, FY, CX, CY], **options})


def camera_pose(t: float) -> np.ndarray:
    """The colour camera in the mocap frame: moving along its optical axis while turning."""
    T_world_lidar = yaw_transform(2.0 + 0.3 * t, -1.0, 0.2 * t, 1.2)
    return T_world_lidar @ T_LIDAR_CAMERA_AXES


def write_sequence(root, frames: int = FRAMES):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines, truth_lines = ["# color images"], ["# depth maps"], ["# ground truth"]
    for k in range(frames):
        t_rgb, t_depth = 1305031102.0 + k / 30, 1305031102.0 + k / 30 + 0.007  # depth 7 ms after colour
        colour = np.zeros((H, W, 3), np.uint8)
        colour[:, :, 0] = 20 * k  # red channel, RGB
        cv2.imwrite(str(root / "rgb" / f"{t_rgb:.6f}.png"), cv2.cvtColor(colour, cv2.COLOR_RGB2BGR))
        depth = np.full((H, W), 5000 * (1.0 + 0.1 * k), dtype=np.uint16)  # 5000 = 1 m
        depth[:, : W // 4] = 0  # no return on the left
        cv2.imwrite(str(root / "depth" / f"{t_depth:.6f}.png"), depth)
        rgb_lines.append(f"{t_rgb:.6f} rgb/{t_rgb:.6f}.png")
        depth_lines.append(f"{t_depth:.6f} depth/{t_depth:.6f}.png")
    for j in range(frames * 4 + 4):  # 120 Hz mocap, starting before the first image
        offset = round(-0.01 + j / 120, 6)
        truth_lines.append(
            f"{1305031102.0 + offset:.6f} " + " ".join(f"{v:.12f}" for v in pose_to_tum(camera_pose(offset)))
        )
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(truth_lines) + "\n")
    return root


def test_sequence_frames_points_and_ground_truth(tmp_path):
    sensor = make_sensor(path=write_sequence(tmp_path), point_stride=1)
    assert len(sensor) == FRAMES
    frames = list(sensor.frames())
    first_lidar = camera_pose(0.007) @ invert(T_LIDAR_CAMERA_AXES)
    for k, frame in enumerate(frames):
        view = frame.camera("front")
        assert view.image[0, 0].tolist() == [20 * k, 0, 0]
        assert view.depth[0, -1] == pytest.approx(1.0 + 0.1 * k) and view.depth[0, 0] == 0
        assert (view.intrinsics.fx, view.intrinsics.cy, view.intrinsics.width) == (FX, CY, W)
        assert frame.timestamp == pytest.approx(1305031102.0 + k / 30 + 0.007)
        # The depth is the cloud, in LiDAR axes: x forward = depth.
        assert len(frame.points) == H * (W - W // 4)
        assert np.allclose(frame.points[:, 0], 1.0 + 0.1 * k, atol=1e-4)
        # Projected back through T_camera_lidar, every point lands on its own pixel.
        camera_points = transform_points(view.T_camera_lidar, frame.points)
        u = FX * camera_points[:, 0] / camera_points[:, 2] + CX
        assert u.min() == pytest.approx(W // 4, abs=1e-3) and u.max() == pytest.approx(W - 1, abs=1e-3)
        # Ground truth interpolated at the depth time, map = the first frame's "LiDAR".
        expected = invert(first_lidar) @ camera_pose(k / 30 + 0.007) @ invert(T_LIDAR_CAMERA_AXES)
        assert np.allclose(frame.ground_truth.pose, expected, atol=1e-6)
    times, poses = sensor.ground_truth_trajectory()
    assert len(times) == FRAMES * 4 + 4 and np.allclose(poses[0][:3, :3] @ poses[0][:3, :3].T, np.eye(3))


def test_association_is_one_to_one_within_the_limit():
    assert associate([0.0, 0.033, 0.066], [0.005, 0.04, 0.2], 0.02) == [(0, 0), (1, 1)]
    assert associate([0.0, 0.01], [0.006], 0.02) == [(1, 0)]


def test_corrupt_frame_is_skipped(tmp_path, caplog):
    root = write_sequence(tmp_path)
    broken = sorted((root / "depth").iterdir())[2]
    broken.write_bytes(b"not a png")
    sensor = make_sensor(path=root)
    with pytest.raises(CorruptFrame, match=broken.name):
        sensor.read(2)
    source = FrameSource(sensor)
    with caplog.at_level(logging.WARNING, logger="dynfilter.frames"):
        assert [f.index for f in source.frames()] == [0, 1, 3, 4, 5]
    assert source.skipped[0][0] == 2 and broken.name in source.skipped[0][1]
    assert broken.name in caplog.text
    broken.unlink()
    os.mkfifo(broken)  # it blocked the reader for ever
    with pytest.raises(CorruptFrame, match=broken.name + ": the depth image is a named pipe"):
        make_sensor(path=root).read(2)


def test_bad_sequences(tmp_path):
    with pytest.raises(InputError, match="rgb.txt is missing"):
        make_sensor(path=tmp_path)
    root = write_sequence(tmp_path / "seq")
    (root / "depth.txt").write_text("# nothing near\n1.0 depth/x.png\n")
    with pytest.raises(InputError, match="no colour and depth images within"):
        make_sensor(path=root)


def test_list_or_trajectory_that_is_not_a_file_is_named_not_called_missing(tmp_path):
    root = write_sequence(tmp_path / "seq")
    (root / "depth.txt").unlink()
    os.mkfifo(root / "depth.txt")  # (a FIFO would block a reader forever)
    with pytest.raises(InputError, match=r"depth.txt: the depth.txt list is a named pipe \(FIFO\), not a regular file"):
        make_sensor(path=root)
    root = write_sequence(tmp_path / "seq2")
    (root / "groundtruth.txt").unlink()
    (root / "groundtruth.txt").mkdir()
    with pytest.raises(InputError, match=r"groundtruth.txt: exists but is not a readable file \(a folder\)"):
        make_sensor(path=root)


def test_open_path(tmp_path):
    provider = load_registry().get("sensor", "tum-rgbd").provider
    root = write_sequence(tmp_path / "rgbd_dataset_freiburg1_xyz")
    assert provider.open_path(root) == {"path": str(root)}
    assert provider.open_path(tmp_path) is None
    # The folder name picks the benchmark's freiburg1 intrinsics.
    entry = load_registry().get("sensor", "tum-rgbd")
    defaults = {o.name: o.default for o in entry.provider.options}
    sensor = entry.provider.create({**defaults, "path": root})
    assert next(iter(sensor.frames())).cameras[0].intrinsics.fx == pytest.approx(517.3)
