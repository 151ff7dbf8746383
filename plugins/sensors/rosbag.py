"""Sensor ``rosbag``: ROS 1 ``.bag`` and ROS 2 bags (sqlite3 ``.db3`` or ``.mcap``) via ``rosbags``.

One frame per ``sensor_msgs/PointCloud2`` message on ``lidar_topic``. Each scan is
paired with the image (``Image`` or ``CompressedImage``), depth image and
``nav_msgs/Odometry`` whose header stamps are nearest to the scan's, within
``pair_tolerance`` (images) and ``odometry_tolerance``. Messages are streamed in bag
order; a scan is completed as soon as every paired stream has moved past it, so the
bag is never loaded whole.

Extrinsics: ``T_camera_lidar`` (16 numbers, row-major) or ``camera_xyz_rpy`` (the
camera optical frame's pose in the LiDAR frame: x y z in metres, roll pitch yaw in
radians, like ``static_transform_publisher``) from the config; otherwise from
``/tf_static`` between the cloud's and the image's ``frame_id``. Wheel odometry
(``T_odom_base``) becomes ``Frame.odometry = T_odom_base @ T_base_lidar`` with
``T_base_lidar`` from ``lidar_in_base_xyz_rpy``, ``/tf_static``, or identity.
Images are taken as undistorted with the ``CameraInfo`` K (or ``intrinsics``).
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from dynfilter.api import (
    CameraIntrinsics,
    CameraView,
    CorruptFrame,
    Frame,
    InputError,
    Provider,
    RecordedFrames,
    ScanSource,
    UserError,
    as_transform,
    hookimpl,
    invert,
    make_transform,
    option,
)

from .bag_files import (
    CAMERA_INFO,
    IMAGE_TYPES,
    ODOMETRY,
    POINTCLOUD,
    TF,
    TopicStream,
    bag_topics,
    detect_topics,
    open_reader,
    open_rosbag_path,
    read_messages,
    scan_count,
)
from .ros_messages import (
    StaticTransforms,
    camera_info_intrinsics,
    colour_image_rgb,
    compressed_image_array,
    image_array,
    pointcloud2_arrays,
    pose_matrix,
    stamp_seconds,
)

__all__ = ["RosbagSensor", "RosbagParams", "bag_topics", "detect_topics", "open_rosbag_path", "transform_from_xyz_rpy"]

log = logging.getLogger("dynfilter.sensors")

#: How long close() waits for a read in progress in another thread.
_CLOSE_WAIT_S = 5.0
# How far (bag time, s) the stream may run past a scan before it is completed without
# waiting for a paired stream that has gone quiet.
_LOOKAHEAD = 1.0


def transform_from_xyz_rpy(values) -> np.ndarray:
    """``x y z roll pitch yaw`` (metres, radians; fixed-axis roll, pitch, yaw) as a 4 x 4 transform."""
    values = [float(v) for v in values]
    return make_transform(Rotation.from_euler("xyz", values[3:6]).as_matrix(), values[:3])


def _extrinsics_option(name: str, values, count: int) -> np.ndarray | None:
    if not values:
        return None
    if len(values) != count:
        raise UserError(f"[sensor] {name}: expected {count} numbers, got {len(values)}")
    try:
        return (
            as_transform(np.asarray(values, dtype=np.float64).reshape(4, 4))
            if count == 16
            else transform_from_xyz_rpy(values)
        )
    except ValueError as error:
        raise UserError(f"[sensor] {name}: {error}") from None


@dataclass(frozen=True)
class RosbagParams:
    path: Path = option(
        None, "the .bag file, or the ROS 2 bag folder (or its .db3/.mcap)", required=True, must_exist=True
    )
    lidar_topic: str = option("", "sensor_msgs/PointCloud2 topic (empty = the bag's only one)")
    image_topic: str = option("", "colour Image or CompressedImage topic (empty = no camera)")
    depth_topic: str = option("", "depth image registered to the colour image (16UC1/mono16 or 32FC1)")
    camera_info_topic: str = option("", "CameraInfo of the colour camera")
    odometry_topic: str = option("", "nav_msgs/Odometry topic (wheel odometry)")
    camera_name: str = option("front", "name of the camera in frames and detections")
    pair_tolerance: float = option(0.05, "max time between a scan and its image, s", min=0.0)
    odometry_tolerance: float = option(0.1, "max time between a scan and its odometry, s", min=0.0)
    T_camera_lidar: list[float] = option(
        [], "LiDAR -> camera optical frame, 16 numbers row-major (default: from /tf_static)"
    )
    camera_xyz_rpy: list[float] = option(
        [],
        "camera optical frame in the LiDAR frame: x y z (m) roll pitch yaw (rad); alternative to T_camera_lidar",
    )
    lidar_in_base_xyz_rpy: list[float] = option(
        [],
        "LiDAR in the odometry's base frame: x y z roll pitch yaw (default: from /tf_static, else identity)",
    )
    intrinsics: list[float] = option([], "fx fy cx cy when there is no CameraInfo topic")
    depth_scale: float = option(0.001, "metres per unit of 16-bit depth images", min=0.0)


class RosbagSensor(RecordedFrames):
    """Frames from a ROS 1 or ROS 2 bag: scan ``i`` is the i-th message of the LiDAR topic.

    A bag is read in time order (a scan is paired with the image, depth and odometry
    messages around it), so ``read(i)`` goes on from the previous ``read`` (the core reads
    in order) and reads the bag again from its start only when asked for an earlier scan.
    A message of another topic that cannot be deserialized is a warning on the next scan.
    """

    def __init__(self, params: RosbagParams):
        path, lidar_topic, image_topic = params.path, params.lidar_topic, params.image_topic
        depth_topic, camera_info_topic, odometry_topic = (
            params.depth_topic,
            params.camera_info_topic,
            params.odometry_topic,
        )
        self.path = Path(path)
        if not self.path.exists():
            raise InputError(f"{self.path}: no such bag")
        self.recording_bag = self.path  # the bag every Frame.source names (the scans writer copies it through)
        self.topics = bag_topics(self.path)
        listing = ", ".join(f"{t} ({kind}, {count})" for t, (kind, count) in sorted(self.topics.items())) or "none"
        if not lidar_topic:
            lidar_topic = detect_topics(self.topics)["lidar_topic"]
            if not lidar_topic:
                raise InputError(
                    f"{self.path}: set [sensor] lidar_topic: the bag has "
                    f"{'no' if not any(k == POINTCLOUD for k, _ in self.topics.values()) else 'several'} "
                    f"PointCloud2 topics; topics: {listing}"
                )
        wanted = {
            "lidar_topic": (lidar_topic, (POINTCLOUD,)),
            "image_topic": (image_topic, IMAGE_TYPES),
            "depth_topic": (depth_topic, IMAGE_TYPES),
            "camera_info_topic": (camera_info_topic, (CAMERA_INFO,)),
            "odometry_topic": (odometry_topic, (ODOMETRY,)),
        }
        for key, (topic, types) in wanted.items():
            if not topic:
                continue
            if topic not in self.topics:
                raise InputError(f"{self.path}: no topic {topic!r} ([sensor] {key}); the bag has: {listing}")
            if self.topics[topic][0] not in types:
                raise InputError(
                    f"{self.path}: topic {topic!r} ([sensor] {key}) is {self.topics[topic][0]}, "
                    f"expected {' or '.join(types)}"
                )
        self.lidar_topic, self.image_topic, self.depth_topic = lidar_topic, image_topic, depth_topic
        # The frames read (and the progress bar's total) are the scans the bag's storage holds.
        self.scan_count, self._count_warning = scan_count(self.path, lidar_topic, self.topics[lidar_topic][1])
        self.camera_info_topic, self.odometry_topic = camera_info_topic, odometry_topic
        self.camera_name = params.camera_name
        self.pair_tolerance, self.odometry_tolerance = float(params.pair_tolerance), float(params.odometry_tolerance)
        self.depth_scale = float(params.depth_scale)
        self.configured_T_camera_lidar = _extrinsics_option("T_camera_lidar", list(params.T_camera_lidar), 16)
        if self.configured_T_camera_lidar is None:
            T_lidar_camera = _extrinsics_option("camera_xyz_rpy", list(params.camera_xyz_rpy), 6)
            self.configured_T_camera_lidar = None if T_lidar_camera is None else invert(T_lidar_camera)
        self.configured_T_base_lidar = _extrinsics_option(
            "lidar_in_base_xyz_rpy", list(params.lidar_in_base_xyz_rpy), 6
        )
        self.configured_intrinsics = list(params.intrinsics)
        if self.configured_intrinsics and len(self.configured_intrinsics) != 4:
            raise UserError(f"[sensor] intrinsics: expected fx fy cx cy, got {len(self.configured_intrinsics)} numbers")
        if image_topic and not camera_info_topic and not self.configured_intrinsics:
            raise UserError(
                f"[sensor] image_topic {image_topic!r} needs camera_info_topic or intrinsics "
                f"(fx fy cx cy); CameraInfo topics in the bag: "
                f"{', '.join(t for t, (k, _) in self.topics.items() if k == CAMERA_INFO) or 'none'}"
            )
        self.static_transforms = StaticTransforms()
        self._scans: Iterator | None = None  # the bag being read, from its start
        self._read_ahead: dict[int, Frame | CorruptFrame] = {}  # scans the stream gave before they were asked for
        self._last_read = -1
        self._reading = threading.Lock()  # read() runs in the core's reading thread, close() in the run's
        self._camera_info = None
        self._T_camera_lidar: np.ndarray | None = None
        self._T_base_lidar: np.ndarray | None = None
        self._read_static_parts()

    def __len__(self) -> int:
        return self.scan_count

    def _read_static_parts(self) -> None:
        """/tf_static and the first CameraInfo: read once, before the frames."""
        with open_reader(self.path) as reader:
            tf = [c for c in reader.connections if c.topic in ("/tf_static", "tf_static") and c.msgtype == TF]
            # (reader.messages with no connections would read every message)
            for connection, _, raw in read_messages(reader, tf, self.path) if tf else ():
                self.static_transforms.add_message(reader.deserialize(raw, connection.msgtype))
            info = [c for c in reader.connections if c.topic == self.camera_info_topic]
            for connection, _, raw in read_messages(reader, info, self.path) if info else ():
                self._camera_info = reader.deserialize(raw, connection.msgtype)
                break

    # -- frames ---------------------------------------------------------------------------------

    def read(self, index: int) -> Frame:
        """Scan ``index`` with its image, depth and odometry; CorruptFrame when the scan cannot be used,
        InputError when the bag cannot be read on from there (damaged)."""
        if not 0 <= index < len(self):
            raise IndexError(f"{self.path}: scan {index} out of range (the bag has {len(self)} scans)")
        with self._reading:
            if self._scans is None or index <= self._last_read:
                self._close_stream()
                self._scans = self._scan_stream()
            while index not in self._read_ahead:
                found = next(self._scans, None)
                if found is None:  # scans its own count lists are missing (a damaged mcap chunk reads as empty)
                    raise InputError(
                        f"{self.path}: damaged bag: its messages end before scan {index} of the {len(self)} "
                        f"it counts on {self.lidar_topic}"
                    )
                self._read_ahead[found[0]] = found[1]
            item = self._read_ahead.pop(index)
            self._last_read = index
            for earlier in [key for key in self._read_ahead if key < index]:
                del self._read_ahead[earlier]
        if index == self.scan_count - 1 and self._count_warning:  # logged once, where the recording ends
            log.warning("rosbag: %s", self._count_warning)
        if isinstance(item, CorruptFrame):
            raise item
        return item

    def close(self) -> None:
        """Close the bag. A read still running in a reading thread (a run stopped mid-frame) is given
        a few seconds; after that the bag is left to that daemon thread (closing a generator that is
        running raises)."""
        if self._reading.acquire(timeout=_CLOSE_WAIT_S):
            try:
                self._close_stream()
            finally:
                self._reading.release()

    def _close_stream(self) -> None:
        if self._scans is not None:
            self._scans.close()  # closes the bag reader
        self._scans, self._read_ahead, self._last_read = None, {}, -1

    def _scan_stream(self) -> Iterator[tuple[int, Frame | CorruptFrame]]:
        """``(scan index, frame or CorruptFrame)`` of every LiDAR message, read through the bag once."""
        streams = {
            name: TopicStream(topic)
            for name, topic in (
                ("image", self.image_topic),
                ("depth", self.depth_topic),
                ("odometry", self.odometry_topic),
            )
            if topic
        }
        tolerance = {"image": self.pair_tolerance, "depth": self.pair_tolerance, "odometry": self.odometry_tolerance}
        pending: deque[tuple[int, float, object, int]] = deque()  # (index, stamp, PointCloud2, record time ns)
        by_topic = {stream.topic: name for name, stream in streams.items()}
        index = 0
        undecodable: dict[str, int] = {}  # topic -> messages that did not deserialize since the last scan
        with open_reader(self.path) as reader:
            connections = [c for c in reader.connections if c.topic == self.lidar_topic or c.topic in by_topic]
            for connection, bag_ns, raw in read_messages(reader, connections, self.path):
                try:
                    message = reader.deserialize(raw, connection.msgtype)
                except Exception as error:  # a corrupt message: a skipped scan, or a warning on the next scan
                    if connection.topic == self.lidar_topic:
                        yield index, self._corrupt(index, f"cannot deserialize {connection.topic}: {error}")
                        index += 1
                    else:
                        log.warning(
                            "rosbag: %s: a %s message cannot be deserialized: %s", self.path, connection.topic, error
                        )
                        undecodable[connection.topic] = undecodable.get(connection.topic, 0) + 1
                    continue
                stamp = stamp_seconds(message.header.stamp)
                if connection.topic == self.lidar_topic:
                    pending.append((index, stamp, message, bag_ns))
                    index += 1
                else:
                    streams[by_topic[connection.topic]].add(stamp, message)
                bag_time = bag_ns * 1e-9
                while pending and (
                    all(s.latest > pending[0][1] + tolerance[n] for n, s in streams.items())
                    or bag_time > pending[0][1] + _LOOKAHEAD + max(tolerance.values())
                ):
                    completed = pending.popleft()
                    yield completed[0], self._complete(*completed, streams, tolerance, undecodable)
                    # Older messages can pair with no scan still to come.
                    oldest = pending[0][1] if pending else completed[1]
                    for name, stream in streams.items():
                        stream.trim(oldest - tolerance[name] - 1e-6)
            while pending:
                completed = pending.popleft()
                yield completed[0], self._complete(*completed, streams, tolerance, undecodable)

    def _corrupt(self, index: int, reason: str) -> CorruptFrame:
        return CorruptFrame(f"{self.path}: scan {index}: {reason}", index=index)

    def _complete(
        self, index: int, stamp: float, cloud, message_time_ns: int, streams, tolerance, undecodable
    ) -> Frame | CorruptFrame:
        try:
            frame = self._frame(index, stamp, cloud, message_time_ns, streams, tolerance)
        except (InputError, ValueError, cv2.error) as error:
            return self._corrupt(index, str(error))
        for topic, count in undecodable.items():
            frame.warnings.append(f"{count} {topic} messages read with this scan cannot be deserialized; not used")
        undecodable.clear()
        if index == 0 and self._count_warning:  # in summary.json, however far the run reads
            frame.warnings.append(self._count_warning)
        return frame

    def _frame(self, index: int, stamp: float, cloud, message_time_ns: int, streams, tolerance) -> Frame:
        arrays = pointcloud2_arrays(cloud)
        frame = Frame(
            index=index,
            timestamp=stamp,
            points=arrays["points"],
            intensity=arrays["intensity"],
            ring=arrays["ring"],
            point_times=arrays["point_times"],
            source=ScanSource(path=self.path, topic=self.lidar_topic, message_time_ns=int(message_time_ns)),
        )
        if "image" in streams:
            found = streams["image"].nearest(stamp, tolerance["image"])
            if found is None:
                frame.warnings.append(f"no image on {self.image_topic} within {tolerance['image']:g} s of the scan")
            else:
                frame.cameras.append(self._camera_view(found, cloud.header.frame_id, streams, stamp, tolerance, frame))
        if "odometry" in streams:
            found = streams["odometry"].nearest(stamp, tolerance["odometry"])
            if found is None:
                frame.warnings.append(
                    f"no odometry on {self.odometry_topic} within {tolerance['odometry']:g} s of the scan"
                )
            else:
                odometry = found[2]
                frame.odometry = pose_matrix(odometry.pose.pose) @ self._base_lidar(
                    odometry.child_frame_id, cloud.header.frame_id
                )
        return frame

    def _camera_view(self, found, lidar_frame_id: str, streams, stamp, tolerance, frame) -> CameraView:
        _, image_stamp, message = found
        image = colour_image_rgb(message)
        height, width = image.shape[:2]
        intrinsics = self._intrinsics(width, height)
        depth = None
        if "depth" in streams:
            depth_found = streams["depth"].nearest(image_stamp, tolerance["depth"])
            if depth_found is None:
                frame.warnings.append(f"no depth image on {self.depth_topic} within {tolerance['depth']:g} s")
            else:
                depth = self._depth(depth_found[2])
                if depth.shape != (height, width):
                    frame.warnings.append(
                        f"depth {depth.shape[1]}x{depth.shape[0]} is not registered to the "
                        f"{width}x{height} image; depth dropped"
                    )
                    depth = None
        return CameraView(
            name=self.camera_name,
            image=image,
            intrinsics=intrinsics,
            T_camera_lidar=self._camera_lidar(message.header.frame_id, lidar_frame_id).copy(),
            timestamp=image_stamp,
            depth=depth,
        )

    # -- conversions ----------------------------------------------------------------------------

    def _depth(self, message) -> np.ndarray:
        if hasattr(message, "format"):
            array = compressed_image_array(message)
        else:
            array, encoding = image_array(message)
            if encoding not in ("16UC1", "mono16", "32FC1"):
                raise InputError(f"depth image encoding {encoding!r}: expected 16UC1, mono16 or 32FC1")
        if array.dtype == np.float32:
            depth = array.copy()
        else:
            depth = array.astype(np.float32) * np.float32(self.depth_scale)
        depth[~np.isfinite(depth)] = 0.0
        return depth

    def _intrinsics(self, width: int, height: int) -> CameraIntrinsics:
        if self.configured_intrinsics:
            fx, fy, cx, cy = (float(v) for v in self.configured_intrinsics)
            return CameraIntrinsics(width, height, fx, fy, cx, cy)
        if self._camera_info is None:
            raise InputError(f"{self.path}: no CameraInfo message on {self.camera_info_topic}")
        intrinsics = camera_info_intrinsics(self._camera_info)
        if (intrinsics.width, intrinsics.height) != (width, height) and intrinsics.width:
            raise InputError(
                f"CameraInfo on {self.camera_info_topic} is for {intrinsics.width}x{intrinsics.height}, "
                f"the image is {width}x{height}"
            )
        return intrinsics

    def _camera_lidar(self, camera_frame: str, lidar_frame: str) -> np.ndarray:
        if self._T_camera_lidar is None:
            if self.configured_T_camera_lidar is not None:
                self._T_camera_lidar = self.configured_T_camera_lidar
            else:
                found = self.static_transforms.lookup(camera_frame, lidar_frame)
                if found is None:
                    raise UserError(
                        f"{self.path}: no extrinsics between the LiDAR frame {lidar_frame!r} and the "
                        f"camera frame {camera_frame!r}: /tf_static does not connect them; set "
                        f"[sensor] T_camera_lidar (16 numbers) or camera_xyz_rpy (6)"
                    )
                self._T_camera_lidar = found
        return self._T_camera_lidar

    def _base_lidar(self, base_frame: str, lidar_frame: str) -> np.ndarray:
        if self._T_base_lidar is None:
            if self.configured_T_base_lidar is not None:
                self._T_base_lidar = self.configured_T_base_lidar
            else:
                found = self.static_transforms.lookup(base_frame, lidar_frame) if base_frame else None
                if found is None:
                    log.info(
                        "rosbag: no transform %s -> %s; odometry taken as the LiDAR's own",
                        lidar_frame,
                        base_frame or "(odometry child frame)",
                    )
                    found = np.eye(4)
                self._T_base_lidar = found
        return self._T_base_lidar


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "ROS 1 .bag and ROS 2 bags (sqlite3, mcap): PointCloud2 + Image/CompressedImage + CameraInfo + Odometry"


@hookimpl
def dynfilter_providers():
    """The sensor ``rosbag``: its factory, description and options."""
    return [Provider("sensor", "rosbag", RosbagSensor, DESCRIPTION, RosbagParams, open_path=open_rosbag_path)]
