"""RealSense recordings: recognise them, and write them from arrays with pyrealsense2 itself.

librealsense 2.59 records ROS 2 ``.db3`` (sqlite3) files; older versions wrote ROS 1
``.bag`` files. Both carry ``/file_version`` and ``/device_0/...`` topics, which is how
they are told apart from ordinary ROS bags.

:func:`record_software_device` makes a real recording without a camera: a
``rs.software_device`` with a depth and a colour sensor, fed frame by frame, recorded
by ``rs.recorder``. Tests use it, and so can anyone converting RGB-D data for the
``l515`` sensor.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from dynfilter.api import CameraIntrinsics, UserError

__all__ = ["is_realsense_recording", "record_software_device", "import_pyrealsense2"]


def import_pyrealsense2():
    """pyrealsense2, or a UserError saying how to install it."""
    try:
        import pyrealsense2 as rs
    except ImportError as error:  # an optional dependency ("hardware" extra)
        raise UserError("the l515 sensor needs pyrealsense2: pip install 'dynfilter[hardware]'") from error
    return rs


def _db3_topics(path: Path) -> set[str]:
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as connection:
            return {row[0] for row in connection.execute("SELECT name FROM topics")}
    except sqlite3.Error:
        return set()


def _bag1_topics(path: Path) -> set[str]:
    try:
        from rosbags.rosbag1 import Reader
    except ImportError:
        return set()
    try:
        with Reader(path) as reader:
            return set(reader.topics)
    except Exception:  # not a readable ROS 1 bag
        return set()


def is_realsense_recording(path: Path) -> bool:
    """True for a librealsense recording (ROS 2 ``.db3`` or ROS 1 ``.bag``)."""
    path = Path(path)
    if not path.is_file():
        return False
    suffix = path.suffix.lower()
    if suffix == ".db3":
        topics = _db3_topics(path)
    elif suffix == ".bag":
        topics = _bag1_topics(path)
    else:
        return False
    return "/file_version" in topics and any(t.startswith("/device_0/") for t in topics)


def _rs_intrinsics(rs, intrinsics: CameraIntrinsics):
    result = rs.intrinsics()
    result.width, result.height = intrinsics.width, intrinsics.height
    result.fx, result.fy, result.ppx, result.ppy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    result.model = rs.distortion.none
    result.coeffs = [0.0] * 5
    return result


def record_software_device(
    path: Path,
    depth_frames: list[np.ndarray],
    color_frames: list[np.ndarray],
    *,
    depth_intrinsics: CameraIntrinsics,
    color_intrinsics: CameraIntrinsics,
    depth_scale: float = 0.00025,
    T_color_depth: np.ndarray | None = None,
    fps: int = 30,
    start_ms: float = 1000.0,
    compress: bool = False,
    device_name: str = "Intel RealSense L515",
    missing_color: tuple[int, ...] = (),
) -> Path:
    """Record depth (H x W uint16, in ``depth_scale`` units) and colour (H x W x 3 uint8 RGB) frames.

    Frame ``k`` of both streams gets the timestamp ``start_ms + k * 1000 / fps``
    (milliseconds, hardware clock). ``T_color_depth`` (4 x 4, metres) is registered as
    the depth-to-colour extrinsics. The colour frames numbered in ``missing_color`` are not
    recorded (a camera that dropped them). Writes a ``.db3`` with librealsense 2.59.
    """
    rs = import_pyrealsense2()
    path = Path(path)
    if len(depth_frames) != len(color_frames):
        raise ValueError("one colour frame per depth frame")
    T_color_depth = np.eye(4) if T_color_depth is None else np.asarray(T_color_depth, dtype=np.float64)

    device = rs.software_device()
    device.register_info(rs.camera_info.name, device_name)
    depth_sensor = device.add_sensor("Depth")
    color_sensor = device.add_sensor("Color")
    depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_scale))

    def stream(kind, uid, intrinsics, bpp, fmt):
        description = rs.video_stream()
        description.type, description.index, description.uid = kind, 0, uid
        description.width, description.height = intrinsics.width, intrinsics.height
        description.fps, description.bpp, description.fmt = fps, bpp, fmt
        description.intrinsics = _rs_intrinsics(rs, intrinsics)
        return description

    depth_profile = depth_sensor.add_video_stream(
        stream(rs.stream.depth, 0, depth_intrinsics, 2, rs.format.z16)
    ).as_video_stream_profile()
    color_profile = color_sensor.add_video_stream(
        stream(rs.stream.color, 1, color_intrinsics, 3, rs.format.rgb8)
    ).as_video_stream_profile()
    extrinsics = rs.extrinsics()
    extrinsics.rotation = [float(v) for v in T_color_depth[:3, :3].T.ravel()]  # librealsense: column-major
    extrinsics.translation = [float(v) for v in T_color_depth[:3, 3]]
    depth_profile.register_extrinsics_to(color_profile, extrinsics)

    recorder = rs.recorder(str(path), device, compress)
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    # The frames go to the recorder; the queues only keep the sensors' callbacks busy.
    depth_queue, color_queue = rs.frame_queue(len(depth_frames) + 1), rs.frame_queue(len(color_frames) + 1)
    depth_sensor.start(depth_queue)
    color_sensor.start(color_queue)
    keep_alive = []  # librealsense reads the pixels after on_video_frame returns
    for index, (depth, color) in enumerate(zip(depth_frames, color_frames)):
        stamp = start_ms + index * 1000.0 / fps
        for sensor, profile, pixels, bpp in (
            (depth_sensor, depth_profile, np.ascontiguousarray(depth, np.uint16), 2),
            (color_sensor, color_profile, np.ascontiguousarray(color, np.uint8), 3),
        ):
            if sensor is color_sensor and index in missing_color:
                continue
            keep_alive.append(pixels)
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.bpp = bpp
            frame.stride = bpp * pixels.shape[1]
            frame.timestamp = stamp
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = index
            frame.profile = profile
            sensor.on_video_frame(frame)
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    recorder.pause()
    del recorder  # the file is complete once the recorder is gone
    return path
