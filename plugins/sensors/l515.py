"""Sensor ``l515``: an Intel RealSense L515 (or any RealSense RGB-D camera), live or recorded.

Depth and colour come through ``pyrealsense2``; depth is aligned to colour with
``rs.align(rs.stream.color)``, so ``CameraView.depth`` is registered to the colour
image and both share the colour intrinsics. Intrinsics and the depth scale are read
from the device (or the recording).

Playback: ``path`` is a RealSense recording -- ROS 2 ``.db3`` (what librealsense 2.59
writes) or an older ROS 1 ``.bag`` where the library still reads it -- played with
real time off, so no frame is dropped however slow the pipeline is.

**The depth is the point cloud.** With no LiDAR, ``Frame.points`` are the camera's
depth points rotated into the LiDAR axis convention (x forward = optical axis z,
y left = -x right, z up = -y down): the camera is the "LiDAR", its optical frame is
``T_camera_lidar`` (a pure rotation) away. ``point_stride`` keeps every n-th row and
column of the aligned depth image. The ``rig`` sensor combines the camera with a
real LiDAR and replaces ``T_camera_lidar`` with the rig's extrinsics.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dynfilter.api import (
    GROUND_ROBOT,
    T_LIDAR_CAMERA_AXES,
    CameraIntrinsics,
    CameraView,
    CorruptFrame,
    Frame,
    InputError,
    Provider,
    UserError,
    depth_to_points,
    hookimpl,
    invert,
    option,
    transform_points,
)

from .realsense_recording import import_pyrealsense2, is_realsense_recording

__all__ = [
    "L515Sensor",
    "L515Params",
    "L515Recording",
    "open_l515",
    "recording_frame_count",
    "open_l515_path",
]

log = logging.getLogger("dynfilter.sensors")


_COLOR_CONVERSIONS = {
    "rgb8": None,
    "bgr8": cv2.COLOR_BGR2RGB,
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    "yuyv": cv2.COLOR_YUV2RGB_YUYV,
    "y8": cv2.COLOR_GRAY2RGB,
}


def _intrinsics(profile) -> CameraIntrinsics:
    value = profile.as_video_stream_profile().get_intrinsics()
    return CameraIntrinsics(
        int(value.width), int(value.height), float(value.fx), float(value.fy), float(value.ppx), float(value.ppy)
    )


@dataclass(frozen=True)
class L515Params:
    path: Path | None = option(
        None, "a RealSense recording (.db3, or an older .bag) to play back; unset = live", must_exist=True
    )
    serial: str = option("", "live: serial number of the camera to use (empty = the first one)")
    depth_width: int = option(640, "live: depth stream width", min=1)
    depth_height: int = option(480, "live: depth stream height", min=1)
    color_width: int = option(1280, "live: colour stream width", min=1)
    color_height: int = option(720, "live: colour stream height", min=1)
    fps: int = option(30, "live: frames per second", min=1)
    camera_name: str = option("front", "name of the camera in frames and detections")
    min_depth: float = option(0.1, "depth below this is no return, m", min=0.0)
    max_depth: float = option(9.0, "depth beyond this is no return, m", min=0.0)
    point_stride: int = option(2, "point cloud from every n-th row and column of the depth", min=1)
    max_frames: int = option(0, "stop after this many frames (0 = all)", min=0)
    timeout: float = option(5.0, "seconds without a frame before the sensor stops", min=0.1)
    pair_tolerance_ms: float = option(
        0.0, "playback: max depth/colour time difference, ms (0 = half a frame period)", min=0.0
    )


class L515Sensor:
    """RGB-D frames from a RealSense camera (live) or a RealSense recording (``path``).

    A :class:`~dynfilter.providers.LiveSensor` in playback too: librealsense plays a
    recording forwards only, and depth and colour frames are paired as they arrive
    (an unpaired frame is dropped and counted in the next frame's warnings), so frame
    ``i`` is only known once the frames before it have been played. A frameset that
    cannot be used is yielded as a :class:`~dynfilter.errors.CorruptFrame`.
    """

    platform = GROUND_ROBOT  # a wheeled robot on one floor: backends default to planar

    def __init__(self, params: L515Params):
        path = params.path
        self.rs = import_pyrealsense2()
        self.path = Path(path) if path not in (None, "") else None
        if self.path is not None:
            if not self.path.is_file():
                raise InputError(f"{self.path}: no such RealSense recording")
            if not is_realsense_recording(self.path):
                raise InputError(
                    f"{self.path}: not a RealSense recording (expected a librealsense .db3 or .bag "
                    f"with /file_version and /device_0/... topics)"
                )
        self.serial = params.serial
        self.depth_size = (int(params.depth_width), int(params.depth_height))
        self.color_size = (int(params.color_width), int(params.color_height))
        self.fps = int(params.fps)
        self.camera_name = params.camera_name
        self.min_depth, self.max_depth = float(params.min_depth), float(params.max_depth)
        self.point_stride = max(1, int(params.point_stride))
        self.max_frames = int(params.max_frames)
        self.timeout = float(params.timeout)
        self.pair_tolerance_ms = float(params.pair_tolerance_ms)
        self._unpaired = {"depth": 0, "colour": 0}  # playback: frames dropped without a partner, not yet reported
        self.T_camera_lidar = invert(T_LIDAR_CAMERA_AXES)
        self.depth_scale: float | None = None
        self.intrinsics: CameraIntrinsics | None = None

    def frames(self) -> Iterator[Frame]:
        source = self._playback_framesets() if self.path is not None else self._live_framesets()
        align = self.rs.align(self.rs.stream.color)
        index = 0
        for frameset in source:
            try:
                frame = self._frame(index, align.process(frameset) if frameset.get_color_frame() else frameset)
            except InputError as error:
                yield CorruptFrame(f"{self.path or 'l515'}: frame {index}: {error}", index=index)
                index += 1
                continue
            self._note_unpaired(frame)
            yield frame
            index += 1
            if self.max_frames and index >= self.max_frames:
                break
        close = getattr(source, "close", None)
        if close is not None:
            close()

    def _playback_framesets(self) -> Iterator:
        """Framesets of a recording, read sensor by sensor with real time off.

        The pipeline's syncer drops the first frames of a recording played faster than
        real time, so the sensors are read directly and depth/colour paired here by
        timestamp, then joined into framesets (a processing block) for ``rs.align``.
        """
        rs = self.rs
        try:
            device = rs.context().load_device(str(self.path))
        except RuntimeError as error:
            raise InputError(f"{self.path}: librealsense cannot open the recording ({error})") from error
        playback = device.as_playback()
        playback.set_real_time(False)
        sensors, arrived = [], queue.Queue()

        def on_frame(frame):
            frame.keep()
            arrived.put(frame)

        streams = {}
        for sensor in device.query_sensors():
            profiles = [
                p for p in sensor.get_stream_profiles() if p.stream_type() in (rs.stream.depth, rs.stream.color)
            ]
            if profiles:
                sensors.append((sensor, profiles))
                for profile in profiles:
                    streams[profile.stream_type()] = profile
                if sensor.is_depth_sensor():
                    self.depth_scale = float(sensor.as_depth_sensor().get_depth_scale())
        if rs.stream.depth not in streams:
            raise InputError(
                f"{self.path}: the recording has no depth stream "
                f"(streams: {', '.join(s.name for s in streams) or 'none'})"
            )
        # Starting a sensor starts the playback: hold it until every sensor listens.
        playback.pause()
        for sensor, profiles in sensors:
            sensor.open(profiles)
            sensor.start(on_frame)
        playback.resume()
        period_ms = 1000.0 / max(1, streams[rs.stream.depth].fps())
        tolerance = self.pair_tolerance_ms or period_ms / 2
        joined = rs.frame_queue(4, keep_frames=True)
        pair: list = []
        joiner = rs.processing_block(lambda frame, source: source.frame_ready(source.allocate_composite_frame(pair)))
        joiner.start(joined)
        pending = {rs.stream.depth: [], rs.stream.color: []}
        paused = False
        try:
            while True:
                try:
                    frame = arrived.get(timeout=self.timeout)
                except queue.Empty:
                    if playback.current_status() != rs.playback_status.stopped:
                        log.warning("l515: %s gave no frame for %.1f s; stopping", self.path, self.timeout)
                    break
                # Bounded memory: hold the playback while the pipeline is behind.
                if not paused and arrived.qsize() > 30:
                    playback.pause()
                    paused = True
                elif paused and arrived.qsize() < 10:
                    playback.resume()
                    paused = False
                pending[frame.get_profile().stream_type()].append(frame)
                if rs.stream.color not in streams:  # a depth-only recording
                    yield self._join(joiner, joined, pair, [pending[rs.stream.depth].pop()])
                    continue
                yield from self._pair(pending, tolerance, joiner, joined, pair)
                if playback.current_status() == rs.playback_status.stopped and arrived.empty():
                    break
        finally:
            for sensor, _ in sensors:
                try:
                    sensor.stop()
                    sensor.close()
                except RuntimeError:
                    pass

    def _pair(self, pending, tolerance, joiner, joined, pair):
        """Yield framesets of depth/colour frames closer than ``tolerance`` ms; drop stale ones."""
        rs = self.rs
        depths, colors = pending[rs.stream.depth], pending[rs.stream.color]
        while depths and colors:
            depth, color = depths[0], colors[0]
            gap = depth.get_timestamp() - color.get_timestamp()
            if abs(gap) <= tolerance:
                depths.pop(0)
                colors.pop(0)
                yield self._join(joiner, joined, pair, [depth, color])
            elif gap > 0:  # the colour frame is older than any depth frame still to come
                log.warning("l515: colour frame at %.1f ms has no depth frame; dropped", color.get_timestamp())
                self._unpaired["colour"] += 1
                colors.pop(0)
            else:
                log.warning("l515: depth frame at %.1f ms has no colour frame; dropped", depth.get_timestamp())
                self._unpaired["depth"] += 1
                depths.pop(0)

    def _note_unpaired(self, frame: Frame) -> None:
        """Frames dropped for want of a partner since the last frame: a warning on this one (counted)."""
        for stream, count in self._unpaired.items():
            if count:
                partner = "colour" if stream == "depth" else "depth"
                frame.warnings.append(
                    f"{count} {stream} frames without a {partner} frame within the pair tolerance dropped"
                )
        self._unpaired = dict.fromkeys(self._unpaired, 0)

    @staticmethod
    def _join(joiner, joined, pair, frames):
        pair[:] = frames
        joiner.invoke(frames[0])
        return joined.wait_for_frame(5000).as_frameset()

    # -- live -----------------------------------------------------------------------------------

    def _live_framesets(self) -> Iterator:
        rs = self.rs
        pipeline, config = rs.pipeline(), rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.depth, *self.depth_size, rs.format.z16, self.fps)
        config.enable_stream(rs.stream.color, *self.color_size, rs.format.rgb8, self.fps)
        try:
            profile = pipeline.start(config)
        except RuntimeError as error:
            raise UserError(
                f"l515: cannot start the RealSense camera{' ' + self.serial if self.serial else ''} "
                f"({error}); is it connected (USB 3) and are the stream sizes supported?"
            ) from error
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        try:
            while True:
                ok, frameset = pipeline.try_wait_for_frames(int(self.timeout * 1000))
                if not ok:
                    log.warning("l515: no frames for %.1f s; stopping", self.timeout)
                    return
                yield frameset
        finally:
            pipeline.stop()

    # -- frames ---------------------------------------------------------------------------------

    def _frame(self, index: int, frameset) -> Frame:
        depth_frame, color_frame = frameset.get_depth_frame(), frameset.get_color_frame()
        if not depth_frame:
            raise InputError("frameset without a depth frame")
        timestamp = depth_frame.get_timestamp() / 1000.0
        depth = np.asanyarray(depth_frame.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        depth[(depth < self.min_depth) | (depth > self.max_depth)] = 0.0
        intrinsics = _intrinsics(depth_frame.get_profile())
        cameras = []
        if color_frame:
            image = np.asanyarray(color_frame.get_data())
            fmt = color_frame.get_profile().format().name
            if fmt not in _COLOR_CONVERSIONS:
                raise InputError(f"colour format {fmt} is not supported ({', '.join(_COLOR_CONVERSIONS)})")
            image = image.copy() if _COLOR_CONVERSIONS[fmt] is None else cv2.cvtColor(image, _COLOR_CONVERSIONS[fmt])
            color_intrinsics = _intrinsics(color_frame.get_profile())
            if depth.shape != image.shape[:2]:
                raise InputError(
                    f"aligned depth is {depth.shape[1]}x{depth.shape[0]}, colour {image.shape[1]}x{image.shape[0]}"
                )
            intrinsics = color_intrinsics
            cameras.append(
                CameraView(
                    name=self.camera_name,
                    image=image,
                    intrinsics=intrinsics,
                    T_camera_lidar=self.T_camera_lidar.copy(),
                    timestamp=color_frame.get_timestamp() / 1000.0,
                    depth=depth,
                )
            )
        self.intrinsics = intrinsics
        points = self.depth_points(depth, intrinsics)
        return Frame(index=index, timestamp=timestamp, points=points, cameras=cameras)

    def depth_points(self, depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
        """The depth image as N x 3 float32 points in the LiDAR axis convention."""
        mask = None
        if self.point_stride > 1:
            mask = np.zeros(depth.shape, dtype=bool)
            mask[:: self.point_stride, :: self.point_stride] = True
        points_camera, _ = depth_to_points(depth, intrinsics, mask)
        return transform_points(T_LIDAR_CAMERA_AXES, points_camera)


class L515Recording(L515Sensor):
    """An L515 recording whose frame count is known (a ``.db3``): the same sensor with ``__len__``."""

    def __init__(self, params: L515Params):
        super().__init__(params)
        self.frame_count = recording_frame_count(self.path)

    def __len__(self) -> int:
        return self.frame_count if not self.max_frames else min(self.frame_count, self.max_frames)


def recording_frame_count(path: Path | None) -> int | None:
    """Depth frames in a ``.db3`` recording (counted in its sqlite index), None if unknown."""
    if path in (None, "") or Path(path).suffix.lower() != ".db3" or not Path(path).is_file():
        return None
    import sqlite3

    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as connection:
            rows = connection.execute(
                "SELECT t.name, COUNT(*) FROM messages m JOIN topics t ON m.topic_id = t.id "
                "WHERE t.name LIKE '/device_0/sensor_%/Depth_0/image/data%' GROUP BY t.name"
            ).fetchall()
    except sqlite3.Error:
        return None
    return int(rows[0][1]) if len(rows) == 1 else None


def open_l515(params: L515Params) -> L515Sensor:
    """The provider's factory: an :class:`L515Recording` (with ``__len__``) when the count is known."""
    if recording_frame_count(params.path) is not None:
        return L515Recording(params)
    return L515Sensor(params)


def open_l515_path(path: Path) -> dict | None:
    """``{"path": ...}`` for a RealSense recording (``.db3``/``.bag``), otherwise None."""
    return {"path": str(path)} if is_realsense_recording(Path(path)) else None


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = (
    "Intel RealSense L515 RGB-D camera via pyrealsense2: live, or .db3/.bag recordings; depth is the point cloud"
)


@hookimpl
def dynfilter_providers():
    """The sensor ``l515``: its factory, description and options."""
    return [Provider("sensor", "l515", open_l515, DESCRIPTION, L515Params, open_path=open_l515_path)]
