"""Sensor ``rig``: a LiDAR, one or more cameras and wheel odometry combined into frames.

The rig builds its parts from other sensor plugins (through the registry, validated
with the same rules as a ``[sensor]`` table) and pairs them in time::

    [sensor]
    name = "rig"
    base_dir = "."            # relative paths in the sub-tables are relative to this
    pair_tolerance = 0.05     # s: a camera frame farther than this from a scan is not used

    [sensor.lidar]            # any sensor; its frames give the points
    name = "vlp16"
    path = "run/vlp16.pcap"
    time_offset = 0.0         # s, added to this source's timestamps (clock alignment)

    [[sensor.cameras]]        # any sensor whose frames carry camera views (l515, tum-rgbd, ...)
    name = "l515"
    path = "run/l515.db3"
    camera_name = "front"
    camera_xyz_rpy = [0.1, 0.0, 0.2, -1.5708, 0.0, -1.5708]  # or T_camera_lidar = [16 numbers]
    time_offset = 0.0

    [sensor.odometry]         # wheel odometry, T_odom_base, interpolated at each scan
    path = "run/odometry.txt" # TUM format: t x y z qx qy qz qw (or a ROS bag: format = "rosbag", topic)
    lidar_in_base_xyz_rpy = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0]

Extrinsics: ``camera_xyz_rpy`` is the camera's optical frame in the rig's LiDAR frame
(x y z metres, roll pitch yaw radians), ``T_camera_lidar`` the 16 numbers of the LiDAR
-> camera transform. They replace whatever the camera sensor assumed (an RGB-D camera
on its own treats itself as the LiDAR). Each scan gets, per camera, the camera frame
nearest in time within ``pair_tolerance``; a scan without one carries a warning.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from dynfilter.api import (
    GROUND_ROBOT,
    MOVED_SENSOR_KEY,
    MOVED_SENSOR_MESSAGE,
    CameraView,
    ConfigError,
    CorruptFrame,
    Frame,
    FrameSource,
    InputError,
    Provider,
    RecordedFrames,
    UserError,
    as_transform,
    hookimpl,
    invert,
    is_recorded,
    option,
    options_of,
    sensor_items,
    validate_options,
)

from .rosbag import transform_from_xyz_rpy
from .tum_rgbd import interpolate_pose, read_trajectory

__all__ = [
    "RigSensor",
    "RecordedRigSensor",
    "RigParams",
    "WheelOdometryParams",
    "RigCamera",
    "WheelOdometry",
    "open_rig",
    "build_sub_sensor",
]

log = logging.getLogger("dynfilter.sensors")

#: How long close() waits for a read in progress in another thread.
_CLOSE_WAIT_S = 5.0
#: Keys of a sub-table that belong to the rig, not to the sub-sensor.
_RIG_KEYS = ("name", "time_offset", "T_camera_lidar", "camera_xyz_rpy")


@dataclass(frozen=True)
class WheelOdometryParams:
    """The ``[sensor.odometry]`` sub-table."""

    path: Path = option(
        None,
        "wheel odometry: a TUM trajectory file (t x y z qx qy qz qw) or a ROS bag",
        required=True,
        must_exist=True,
    )
    format: Literal["tum", "rosbag"] = option("tum", "the file's format")
    topic: str = option("/odom", "rosbag: the nav_msgs/Odometry topic")
    lidar_in_base_xyz_rpy: list[float] = option(
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "the LiDAR in the odometry's base frame: x y z (m) roll pitch yaw (rad)"
    )
    max_gap: float = option(0.2, "no odometry for a scan farther than this from any sample, s", min=0.0)
    time_offset: float = option(0.0, "added to the odometry's timestamps, s")


def _table(kind: str) -> str:
    return f"sensor.{kind}"


def build_sub_sensor(values: dict, *, table: str, base_dir: Path):
    """Build one sensor from its sub-table (``name`` + that sensor's options), validated."""
    from dynfilter.api import load_registry

    if not isinstance(values, dict):
        raise ConfigError(f"expected a table, got {type(values).__name__}", table=table)
    name = values.get("name")
    if not isinstance(name, str):
        raise ConfigError("missing key 'name' (which sensor to use)", table=table, key="name")
    if name == "rig":
        raise ConfigError("a rig cannot contain a rig", table=table, key="name")
    try:
        entry = load_registry().get("sensor", name)
    except UserError as error:
        raise ConfigError(str(error), table=table, key="name") from None
    own = {key: value for key, value in values.items() if key not in _RIG_KEYS}
    if MOVED_SENSOR_KEY in own and MOVED_SENSOR_KEY not in {option.name for option in entry.provider.options}:
        raise ConfigError(MOVED_SENSOR_MESSAGE, table=table, key=MOVED_SENSOR_KEY)
    options = validate_options(
        entry.provider.options,
        own,
        source="rig",
        table=table,
        base_dir=base_dir,
        owner=f"sensor {name!r}",
        extra_keys=_RIG_KEYS,
    )
    return entry.provider.create(options)


def _extrinsics(values: dict, table: str) -> np.ndarray | None:
    """``T_camera_lidar`` of a camera sub-table, or None when neither key is set."""
    if "T_camera_lidar" in values and "camera_xyz_rpy" in values:
        raise ConfigError("set T_camera_lidar or camera_xyz_rpy, not both", table=table, key="T_camera_lidar")
    try:
        if "T_camera_lidar" in values:
            numbers = [float(v) for v in values["T_camera_lidar"]]
            if len(numbers) != 16:
                raise ValueError(f"expected 16 numbers (row-major 4 x 4), got {len(numbers)}")
            return as_transform(np.reshape(numbers, (4, 4)))
        if "camera_xyz_rpy" in values:
            numbers = [float(v) for v in values["camera_xyz_rpy"]]
            if len(numbers) != 6:
                raise ValueError(f"expected 6 numbers (x y z roll pitch yaw), got {len(numbers)}")
            return invert(transform_from_xyz_rpy(numbers))
    except (TypeError, ValueError) as error:
        key = "T_camera_lidar" if "T_camera_lidar" in values else "camera_xyz_rpy"
        raise ConfigError(str(error), table=table, key=key) from None
    return None


def _offset(values: dict, table: str) -> float:
    offset = values.get("time_offset", 0.0)
    if isinstance(offset, bool) or not isinstance(offset, (int, float)):
        raise ConfigError(f"expected a number (seconds), got {offset!r}", table=table, key="time_offset")
    return float(offset)


class WheelOdometry:
    """Wheel odometry ``T_odom_base`` samples, interpolated at any time and moved to the LiDAR."""

    def __init__(self, params: WheelOdometryParams):
        path, format = Path(params.path), params.format
        if format == "tum":
            times, poses = read_trajectory(path)
        else:
            times, poses = self._read_bag(path, params.topic)
        if not len(times):
            raise InputError(f"{path}: no odometry samples")
        order = np.argsort(times)
        self.times, self.poses = times[order] + float(params.time_offset), poses[order]
        self.T_base_lidar = transform_from_xyz_rpy(params.lidar_in_base_xyz_rpy)
        self.max_gap = float(params.max_gap)

    @staticmethod
    def _read_bag(path: Path, topic: str):
        from .bag_files import bag_topics, open_reader
        from .ros_messages import pose_matrix, stamp_seconds

        topics = bag_topics(path)
        if topic not in topics:
            raise InputError(
                f"{path}: no topic {topic!r}; the bag has: "
                f"{', '.join(f'{t} ({k})' for t, (k, _) in sorted(topics.items()))}"
            )
        times, poses = [], []
        with open_reader(path) as reader:
            connections = [c for c in reader.connections if c.topic == topic]
            for connection, _, raw in reader.messages(connections=connections):
                message = reader.deserialize(raw, connection.msgtype)
                times.append(stamp_seconds(message.header.stamp))
                poses.append(pose_matrix(message.pose.pose))
        return np.array(times), np.array(poses).reshape(-1, 4, 4)

    def at(self, t: float) -> np.ndarray | None:
        """``T_odom_lidar`` at time ``t``, or None outside the samples."""
        pose = interpolate_pose(self.times, self.poses, t, self.max_gap)
        return None if pose is None else pose @ self.T_base_lidar


class _CameraSource:
    """One camera sensor's frames, read ahead just far enough to pair each scan."""

    def __init__(self, sensor, table: str, T_camera_lidar: np.ndarray | None, offset: float):
        self.sensor, self.table = sensor, table
        self.T_camera_lidar, self.offset = T_camera_lidar, offset
        # The core's policy for the camera's corrupt frames: skipped, and reported on the next scan.
        self.source = FrameSource(sensor, name=table)
        self.frames = self.source.frames()
        self.reported_skips = 0
        self.buffer: deque[tuple[float, list[CameraView]]] = deque()
        self.exhausted = False

    def new_skips(self) -> list[tuple[int, str]]:
        """Camera frames skipped as corrupt since the last call."""
        skips = self.source.skipped[self.reported_skips :]
        self.reported_skips = len(self.source.skipped)
        return skips

    def close(self) -> None:
        self.frames.close()

    def _read(self) -> bool:
        for frame in self.frames:
            if frame.cameras:
                self.buffer.append((frame.timestamp + self.offset, frame.cameras))
                return True
        self.exhausted = True
        return False

    def nearest(self, t: float, tolerance: float) -> tuple[float, list[CameraView]] | None:
        while self.buffer and self.buffer[0][0] < t - tolerance:
            self.buffer.popleft()  # too old for this scan and every later one
        while (not self.buffer or self.buffer[-1][0] <= t + tolerance) and not self.exhausted:
            self._read()
            while self.buffer and self.buffer[0][0] < t - tolerance:
                self.buffer.popleft()
        candidates = [item for item in self.buffer if abs(item[0] - t) <= tolerance]
        return min(candidates, key=lambda item: abs(item[0] - t)) if candidates else None

    def views(self, found: tuple[float, list[CameraView]]) -> list[CameraView]:
        stamp, views = found
        result = []
        for view in views:
            result.append(
                CameraView(
                    name=view.name,
                    image=view.image,
                    intrinsics=view.intrinsics,
                    T_camera_lidar=(view.T_camera_lidar if self.T_camera_lidar is None else self.T_camera_lidar).copy(),
                    timestamp=view.timestamp + self.offset,
                    depth=view.depth,
                    gt_instance_ids=view.gt_instance_ids,
                )
            )
        return result


@dataclass
class RigCamera:
    """One camera of a rig: its sensor, its extrinsics to the rig's LiDAR and its clock offset."""

    sensor: object
    T_camera_lidar: np.ndarray
    time_offset: float = 0.0
    label: str = "camera"


class RigSensor:
    """A LiDAR, cameras and odometry in one frame stream (see the module docstring).

    Built from sensor objects (``open_rig`` builds them from a config); frames are the
    LiDAR's, with each camera's nearest frame and the odometry at the scan's time. With a
    live (or streamed) LiDAR the rig is a :class:`~dynfilter.providers.LiveSensor`: a
    corrupt LiDAR frame is passed on as the LiDAR gave it (a CorruptFrame), for the core.
    A camera frame that is corrupt is skipped and reported in the next scan's warnings.
    """

    platform = GROUND_ROBOT  # a wheeled robot on one floor: backends default to planar

    def __init__(
        self,
        lidar,
        cameras: list[RigCamera],
        odometry: WheelOdometry | None,
        lidar_time_offset: float,
        pair_tolerance: float,
    ):
        self.lidar = lidar
        self.cameras = list(cameras)
        self.odometry = odometry
        self.lidar_offset = float(lidar_time_offset)
        self.pair_tolerance = float(pair_tolerance)
        self._sources: list[_CameraSource] | None = None

    @property
    def recording_bag(self):
        """The LiDAR's bag, when it is read from one (its Frame.source passes through the rig)."""
        return getattr(self.lidar, "recording_bag", None)

    def frames(self) -> Iterator[Frame | CorruptFrame]:
        self._restart_cameras()
        for scan in sensor_items(self.lidar):
            yield scan if isinstance(scan, CorruptFrame) else self._combined(scan)

    def _restart_cameras(self) -> None:
        """Read the cameras from their start (the first scan, or a scan before the last one)."""
        self._close_cameras()
        self._sources = [
            _CameraSource(camera.sensor, camera.label, camera.T_camera_lidar, camera.time_offset)
            for camera in self.cameras
        ]

    def _combined(self, scan: Frame) -> Frame:
        t = scan.timestamp + self.lidar_offset
        frame = Frame(
            index=scan.index,
            timestamp=t,
            points=scan.points,
            cameras=list(scan.cameras),
            intensity=scan.intensity,
            ring=scan.ring,
            point_times=scan.point_times,
            odometry=scan.odometry,
            ground_truth=scan.ground_truth,
            warnings=list(scan.warnings),
            source=scan.source,  # the LiDAR's packets or bag message: the relay and the bag writer need them
        )
        for source in self._sources:
            found = source.nearest(t, self.pair_tolerance)
            for index, reason in source.new_skips():
                frame.warnings.append(f"frame {index} of {source.table} skipped: {reason}")
            if found is None:
                frame.warnings.append(f"no frame of {source.table} within {self.pair_tolerance:g} s of the scan")
            else:
                frame.cameras.extend(source.views(found))
        if self.odometry is not None:
            frame.odometry = self.odometry.at(t)
            if frame.odometry is None:
                frame.warnings.append(f"no wheel odometry within {self.odometry.max_gap:g} s of the scan")
        return frame

    def _close_cameras(self) -> None:
        for source in self._sources or ():
            source.close()
        self._sources = None

    def close(self) -> None:
        self._close_cameras()
        for sensor in [self.lidar] + [camera.sensor for camera in self.cameras]:
            close = getattr(sensor, "close", None)
            if close is not None:
                close()


class RecordedRigSensor(RecordedFrames, RigSensor):
    """A rig whose LiDAR is a recorded sensor: a recorded sensor too, of the LiDAR's length.

    ``read(i)`` is the LiDAR's ``read(i)`` (its CorruptFrame passes through) with the
    cameras paired: they are read forwards with the scans, from their start again when a
    scan before the last one is asked for.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._last_read = -1
        self._reading = threading.Lock()  # read() runs in the core's reading thread, close() in the run's

    def __len__(self) -> int:
        return len(self.lidar)

    def read(self, index: int) -> Frame:
        with self._reading:
            if self._sources is None or index <= self._last_read:
                self._restart_cameras()
            self._last_read = index
            return self._combined(self.lidar.read(index))

    def close(self) -> None:
        # A read still running in the reading thread (a run stopped mid-frame) is given a few seconds;
        # after that its camera readers are left to that daemon thread (closing a running generator raises).
        if self._reading.acquire(timeout=_CLOSE_WAIT_S):
            try:
                super().close()
            finally:
                self._reading.release()


@dataclass(frozen=True)
class RigParams:
    lidar: dict = option({}, "[sensor.lidar]: name = a sensor, its options, time_offset", required=True)
    cameras: list[dict] = option(
        [], "[[sensor.cameras]]: name = a sensor, its options, camera_xyz_rpy or T_camera_lidar, time_offset"
    )
    odometry: dict = option(
        {},
        "[sensor.odometry]: path (TUM file or ROS bag), format, topic, lidar_in_base_xyz_rpy, max_gap, time_offset",
    )
    base_dir: Path | None = option(
        None,
        'folder the sub-tables\' relative paths start from ("." = the '
        "config file's folder; default: the working directory)",
    )
    pair_tolerance: float = option(0.05, "max time between a scan and a camera frame, s", min=0.0)


def open_rig(params: RigParams) -> RigSensor:
    """The provider's factory: build the parts from their sub-tables, validated like ``[sensor]`` tables."""
    lidar, cameras, odometry, base_dir = params.lidar, params.cameras, params.odometry, params.base_dir
    base_dir = Path(base_dir) if base_dir not in (None, "") else Path.cwd()
    if not lidar:
        raise ConfigError(
            "missing table [sensor.lidar] (the sensor whose frames give the points)", table="sensor", key="lidar"
        )
    lidar_sensor = build_sub_sensor(lidar, table=_table("lidar"), base_dir=base_dir)
    rig_cameras = []
    for number, values in enumerate(cameras or ()):
        table = f"sensor.cameras[{number}]"
        sensor = build_sub_sensor(values, table=table, base_dir=base_dir)
        T_camera_lidar = _extrinsics(values, table)
        if T_camera_lidar is None:
            raise ConfigError(
                "a rig camera needs its extrinsics to the LiDAR: camera_xyz_rpy = [x, y, z, "
                "roll, pitch, yaw] or T_camera_lidar = [16 numbers]",
                table=table,
                key="camera_xyz_rpy",
            )
        rig_cameras.append(RigCamera(sensor, T_camera_lidar, _offset(values, table), table))
    wheel_odometry = None
    if odometry:
        if not isinstance(odometry, dict):
            raise ConfigError("expected a table", table=_table("odometry"))
        options = validate_options(
            options_of(WheelOdometryParams), odometry, source="rig", table=_table("odometry"), base_dir=base_dir
        )
        wheel_odometry = WheelOdometry(WheelOdometryParams(**options))
    kind = RecordedRigSensor if is_recorded(lidar_sensor) else RigSensor
    return kind(lidar_sensor, rig_cameras, wheel_odometry, _offset(lidar, _table("lidar")), params.pair_tolerance)


@hookimpl
def dynfilter_providers():
    """The sensor ``rig``: its factory, description and options."""
    return [
        Provider(
            "sensor",
            "rig",
            open_rig,
            "a LiDAR + cameras + wheel odometry from other sensors, with extrinsics and time pairing "
            "(the paper's VLP-16 + L515 robot)",
            RigParams,
        ),
    ]
