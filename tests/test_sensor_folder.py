"""Sensor ``folder``: PLY/PCD scans written with Open3D, images and calibration files."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import open3d as o3d
import pytest

from dynfilter.errors import CorruptFrame, InputError
from dynfilter.frame_source import FrameSource
from dynfilter.geometry import make_transform
from dynfilter.plugins import load_registry

T = make_transform(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), [0.0, 0.1, -0.05])


def make_sensor(**options):
    entry = load_registry().get("sensor", "folder")
    defaults = {o.name: o.default for o in entry.provider.options}
    return entry.provider.create({**defaults, **options})


def cloud(k: int):
    rng = np.random.default_rng(k)
    return rng.uniform(-5, 5, (200 + k, 3)).astype(np.float32), rng.uniform(0, 1, 200 + k).astype(np.float32)


def write_cloud(path, points, intensity):
    tensor_cloud = o3d.t.geometry.PointCloud()
    tensor_cloud.point.positions = o3d.core.Tensor(points)
    tensor_cloud.point.intensity = o3d.core.Tensor(intensity.reshape(-1, 1))
    assert o3d.t.io.write_point_cloud(str(path), tensor_cloud)


def write_folder(root, frames: int = 4, suffix: str = ".pcd", images: bool = True, calibration: str = "toml"):
    (root / "scans").mkdir(parents=True)
    for k in range(frames):
        write_cloud(root / "scans" / f"{k:06d}{suffix}", *cloud(k))
        if images:
            (root / "images").mkdir(exist_ok=True)
            (root / "depth").mkdir(exist_ok=True)
            cv2.imwrite(str(root / "images" / f"{k:06d}.png"), np.full((30, 40, 3), (0, 0, 10 * k), np.uint8))
            cv2.imwrite(str(root / "depth" / f"{k:06d}.png"), np.full((30, 40), 2000 + k, np.uint16))
    values = {"name": "cam", "intrinsics": [40.0, 41.0, 19.5, 14.5], "T_camera_lidar": T.ravel().tolist()}
    if calibration == "toml":
        (root / "calibration.toml").write_text(
            "[camera]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in values.items()) + "\n"
        )
    elif calibration == "json":
        (root / "calibration.json").write_text(json.dumps({"camera": values}))
    (root / "times.txt").write_text("".join(f"{10 + 0.1 * k:.3f}\n" for k in range(frames)))
    return root


@pytest.mark.parametrize("suffix, calibration", [(".pcd", "toml"), (".ply", "json")])
def test_folder_reads_clouds_images_and_calibration(tmp_path, suffix, calibration):
    sensor = make_sensor(path=write_folder(tmp_path, suffix=suffix, calibration=calibration))
    assert len(sensor) == 4
    frames = list(sensor.frames())
    for k, frame in enumerate(frames):
        points, intensity = cloud(k)
        assert np.array_equal(frame.points, points) and np.allclose(frame.intensity, intensity)
        assert frame.timestamp == pytest.approx(10 + 0.1 * k)
        view = frame.camera("cam")
        assert view.image[0, 0].tolist() == [10 * k, 0, 0]
        assert (view.intrinsics.fx, view.intrinsics.fy, view.intrinsics.width, view.intrinsics.height) == (
            40,
            41,
            40,
            30,
        )
        assert np.allclose(view.T_camera_lidar, T)
        assert view.depth[3, 3] == pytest.approx((2000 + k) / 1000)


def test_points_only_and_open_path(tmp_path):
    root = write_folder(tmp_path / "plain", images=False, calibration="none")
    frames = list(make_sensor(path=root).frames())
    assert len(frames) == 4 and all(not f.cameras for f in frames)
    provider = load_registry().get("sensor", "folder").provider
    assert provider.open_path(root) == {"path": str(root)}
    assert provider.open_path(tmp_path / "plain" / "scans") == {"path": str(tmp_path / "plain" / "scans")}
    (tmp_path / "empty").mkdir()
    assert provider.open_path(tmp_path / "empty") is None


def test_truncated_file_is_skipped(tmp_path, caplog):
    root = write_folder(tmp_path, suffix=".ply", images=False, calibration="none")
    bad = root / "scans" / "000001.ply"
    bad.write_bytes(bad.read_bytes()[:-100])
    sensor = make_sensor(path=root)
    with pytest.raises(CorruptFrame, match="000001.ply.*truncated PLY") as raised:
        sensor.read(1)
    assert raised.value.index == 1
    source = FrameSource(sensor)
    with caplog.at_level(logging.WARNING, logger="dynfilter.frames"):
        assert [f.index for f in source.frames()] == [0, 2, 3]
    assert "truncated PLY" in source.skipped[0][1] and "000001.ply" in caplog.text
    bad_pcd_root = write_folder(tmp_path / "pcd", images=False, calibration="none")
    bad = bad_pcd_root / "scans" / "000002.pcd"
    bad.write_bytes(bad.read_bytes()[:-10])
    source = FrameSource(make_sensor(path=bad_pcd_root))
    assert [f.index for f in source.frames()] == [0, 1, 3]
    assert source.skipped[0][0] == 2 and "truncated PCD" in source.skipped[0][1]


def test_bad_folders(tmp_path):
    with pytest.raises(InputError, match="no .ply or .pcd"):
        make_sensor(path=tmp_path)
    root = write_folder(tmp_path / "a", calibration="none")
    with pytest.raises(InputError, match="needs a calibration"):
        make_sensor(path=root)
    root = write_folder(tmp_path / "b")
    (root / "images" / "000002.png").unlink()
    with pytest.raises(InputError, match=r"3 images for 4 scans \(missing 000002\)"):
        make_sensor(path=root)
    root = write_folder(tmp_path / "c")
    (root / "calibration.toml").write_text("[camera]\nintrinsics = [1, 2, 3, 4]\nT_camera_lidar = [1, 0, 0]\n")
    with pytest.raises(InputError, match="T_camera_lidar must be 16 numbers"):
        make_sensor(path=root)
