"""Sensor ``l515``: a real librealsense .db3 recording (software device + recorder), played back."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from dynfilter.errors import InputError
from dynfilter.geometry import make_transform
from dynfilter.plugins import load_registry
from dynfilter.types import CameraIntrinsics
from dynfilter_sensors.realsense_recording import is_realsense_recording, record_software_device

W, H, FRAMES = 96, 72, 10
DEPTH_SCALE = 0.00025  # the L515's depth unit
K = CameraIntrinsics(W, H, 80.0, 80.0, 47.5, 35.5)


def make_sensor(**options):
    entry = load_registry().get("sensor", "l515")
    defaults = {o.name: o.default for o in entry.provider.options}
    return entry.provider.create({**defaults, **options})


def scene(k: int):
    """A wall whose left half is 1 m away and right half 2 m, moving 5 cm per frame; a random texture."""
    depth_m = np.where(np.arange(W)[None, :] < W // 2, 1.0, 2.0) + 0.05 * k
    depth = np.broadcast_to(np.round(depth_m / DEPTH_SCALE), (H, W)).astype(np.uint16)
    color = np.random.default_rng(k).integers(0, 256, (H, W, 3), dtype=np.uint8)
    return depth, color


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    folder = tmp_path_factory.mktemp("realsense")
    depths, colors = zip(*(scene(k) for k in range(FRAMES)))
    same = record_software_device(
        folder / "same.db3", list(depths), list(colors), depth_intrinsics=K, color_intrinsics=K, depth_scale=DEPTH_SCALE
    )
    # Colour camera 5 cm to the right of the depth camera: alignment must shift the depth edge.
    shifted = record_software_device(
        folder / "shifted.db3",
        list(depths),
        list(colors),
        depth_intrinsics=K,
        color_intrinsics=K,
        depth_scale=DEPTH_SCALE,
        T_color_depth=make_transform(translation=[-0.05, 0.0, 0.0]),
    )
    return {"same": same, "shifted": shifted, "colors": colors}


def test_playback_frame_count_images_and_intrinsics(recordings):
    sensor = make_sensor(path=recordings["same"], point_stride=1)
    assert len(sensor) == FRAMES
    frames = list(sensor.frames())
    assert [f.index for f in frames] == list(range(FRAMES))
    assert sensor.depth_scale == pytest.approx(DEPTH_SCALE)
    assert np.allclose(np.diff([f.timestamp for f in frames]), 1 / 30, atol=1e-6)
    for k, frame in enumerate(frames):
        view = frame.camera("front")
        assert view.intrinsics == K
        assert np.array_equal(view.image, recordings["colors"][k])  # uncompressed recording: exact
        # Aligned depth (same geometry): the wall at 1 m / 2 m, moving 5 cm per frame.
        assert view.depth.dtype == np.float32
        assert view.depth[H // 2, 10] == pytest.approx(1.0 + 0.05 * k, abs=1e-3)
        assert view.depth[H // 2, W - 10] == pytest.approx(2.0 + 0.05 * k, abs=1e-3)


def test_depth_is_the_point_cloud_in_lidar_axes(recordings):
    frame = next(iter(make_sensor(path=recordings["same"], point_stride=1).frames()))
    points = frame.points
    assert points.dtype == np.float32 and len(points) > 0.9 * W * H
    # x forward = optical depth; y left = -x right; z up = -y down.
    assert set(np.round(np.unique(points[:, 0]), 3)) <= {1.0, 2.0}
    near = points[:, 0] < 1.5
    assert points[near, 1].min() > 0  # the near half is on the image's left = the LiDAR's +y side
    view = frame.cameras[0]
    from dynfilter.projection import project_points

    projection = project_points(points, view.T_camera_lidar, view.intrinsics)
    assert projection.in_image.all()
    coarse = make_sensor(path=recordings["same"], point_stride=2)
    assert abs(len(next(iter(coarse.frames())).points) - len(points) / 4) < 0.05 * len(points)


def test_depth_is_aligned_to_the_colour_camera(recordings):
    frame = next(iter(make_sensor(path=recordings["shifted"]).frames()))
    row = frame.camera("front").depth[H // 2]
    # Unaligned, the 1 m -> 2 m edge is at column 48. The colour camera 5 cm to the right sees
    # the 1 m part shifted by f * b / z = 80 * 0.05 / 1 = 4 px left, the 2 m part by 2 px.
    near_columns = np.flatnonzero(np.isclose(row, 1.0, atol=1e-3))
    far_columns = np.flatnonzero(np.isclose(row, 2.0, atol=1e-3))
    assert abs(near_columns.max() - (W // 2 - 1 - 4)) <= 1
    assert abs(far_columns.min() - (W // 2 - 2)) <= 1


def test_open_path_and_bad_input(recordings, tmp_path):
    provider = load_registry().get("sensor", "l515").provider
    assert provider.open_path(recordings["same"]) == {"path": str(recordings["same"])}
    assert is_realsense_recording(recordings["same"])
    other = tmp_path / "other.db3"
    with sqlite3.connect(other) as connection:
        connection.execute("CREATE TABLE topics (id INTEGER, name TEXT, type TEXT)")
        connection.execute("INSERT INTO topics VALUES (1, '/points', 'sensor_msgs/msg/PointCloud2')")
    assert provider.open_path(other) is None
    with pytest.raises(InputError, match="not a RealSense recording"):
        make_sensor(path=other)
    with pytest.raises(InputError, match="no such"):
        make_sensor(path=tmp_path / "missing.db3")


def test_max_frames(recordings):
    sensor = make_sensor(path=recordings["same"], max_frames=4)
    assert len(sensor) == 4 and len(list(sensor.frames())) == 4


def test_a_depth_frame_without_its_colour_frame_is_a_counted_warning(tmp_path):
    # The colour frame of depth frame 3 was never recorded: depth frame 3 cannot be paired.
    depths, colors = zip(*(scene(k) for k in range(FRAMES)))
    path = record_software_device(
        tmp_path / "gap.db3",
        list(depths),
        list(colors),
        depth_intrinsics=K,
        color_intrinsics=K,
        depth_scale=DEPTH_SCALE,
        missing_color=(3,),
    )
    frames = list(make_sensor(path=path).frames())
    assert len(frames) == FRAMES - 1  # frame 3 dropped, not silently:
    notes = [(f.index, w) for f in frames for w in f.warnings]
    assert notes == [(3, "1 depth frames without a colour frame within the pair tolerance dropped")]
    # The frame after the gap is depth frame 4 (the wall 4 x 5 cm farther), with its own colour image.
    assert frames[3].camera("front").depth[H // 2, 10] == pytest.approx(1.0 + 0.05 * 4, abs=1e-3)
    assert np.array_equal(frames[3].camera("front").image, colors[4])
