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
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from dynfilter import Option, Provider, hookimpl
from dynfilter.errors import InputError, UserError
from dynfilter.geometry import as_transform, invert, make_transform
from dynfilter.types import CameraIntrinsics, CameraView, Frame, ScanSource

from .prefetch import read_ahead
from .realsense_recording import is_realsense_recording
from .ros_messages import (
    StaticTransforms,
    camera_info_intrinsics,
    compressed_image_array,
    image_array,
    pointcloud2_arrays,
    pose_matrix,
    stamp_seconds,
)

__all__ = ["RosbagSensor", "bag_topics", "detect_topics", "open_rosbag_path", "transform_from_xyz_rpy"]

log = logging.getLogger("dynfilter.sensors")

POINTCLOUD = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
_IMAGE_TYPES = (IMAGE, COMPRESSED)
# How far (bag time, s) the stream may run past a scan before it is completed without
# waiting for a paired stream that has gone quiet.
_LOOKAHEAD = 1.0
_MAX_BUFFERED = 400


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as error:
        raise UserError("the rosbag sensor needs rosbags: pip install 'dynfilter[bags]'") from error
    return AnyReader, Stores, get_typestore


def _reader_path(path: Path) -> Path:
    """What AnyReader opens: a ``.bag`` file or a ROS 2 bag folder (also from one of its files)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def _open_reader(path: Path):
    AnyReader, Stores, get_typestore = _rosbags()
    return AnyReader([_reader_path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def bag_topics(path: Path) -> dict[str, tuple[str, int]]:
    """``{topic: (message type, message count)}`` of a bag; InputError when it cannot be read."""
    try:
        with _open_reader(path) as reader:
            topics: dict[str, tuple[str, int]] = {}
            for connection in reader.connections:
                _, count = topics.get(connection.topic, (connection.msgtype, 0))
                topics[connection.topic] = (connection.msgtype, count + connection.msgcount)
            return topics
    except UserError:
        raise
    except Exception as error:  # rosbags raises its own reader errors per format
        raise InputError(f"{path}: not a readable ROS bag ({type(error).__name__}: {error})") from error


def detect_topics(topics: dict[str, tuple[str, int]]) -> dict[str, str]:
    """Topic options guessed from a bag's topics (the one PointCloud2, the colour and depth images, ...)."""

    def only(candidates):
        return candidates[0] if len(candidates) == 1 else ""

    by_type = lambda *types: sorted(t for t, (kind, _) in topics.items() if kind in types)  # noqa: E731
    images = by_type(*_IMAGE_TYPES)
    depth = [t for t in images if "depth" in t.lower()]
    colour = [t for t in images if "depth" not in t.lower()]
    # Prefer raw over compressed when a camera publishes both.
    if len(colour) > 1:
        colour = [t for t in colour if topics[t][0] == IMAGE] or colour
    chosen = {
        "lidar_topic": only(by_type(POINTCLOUD)),
        "image_topic": only(colour),
        "depth_topic": only([t for t in depth if topics[t][0] == IMAGE] or depth),
        "odometry_topic": only(by_type(ODOMETRY)),
    }
    infos = by_type(CAMERA_INFO)
    if chosen["image_topic"]:
        namespace = chosen["image_topic"].rsplit("/", 2)[0]
        infos = [t for t in infos if t.startswith(namespace)] or infos
    chosen["camera_info_topic"] = only([t for t in infos if "depth" not in t.lower()] or infos)
    return chosen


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


class _Stream:
    """Recent messages of one paired topic, with their header stamps, for nearest-stamp lookup."""

    def __init__(self, topic: str):
        self.topic = topic
        self.items: deque[tuple[float, object]] = deque(maxlen=_MAX_BUFFERED)
        self.latest = -np.inf

    def add(self, stamp: float, message) -> None:
        self.items.append((stamp, message))
        self.latest = max(self.latest, stamp)

    def nearest(self, stamp: float, tolerance: float):
        best = None
        for item_stamp, message in self.items:
            gap = abs(item_stamp - stamp)
            if gap <= tolerance and (best is None or gap < best[0]):
                best = (gap, item_stamp, message)
        return best

    def trim(self, before: float) -> None:
        while self.items and self.items[0][0] < before:
            self.items.popleft()


class RosbagSensor:
    """Frames from a ROS 1 or ROS 2 bag; ``skipped`` lists ``(index, reason)`` of corrupt scans."""

    def __init__(
        self,
        *,
        path: Path,
        lidar_topic: str = "",
        image_topic: str = "",
        depth_topic: str = "",
        camera_info_topic: str = "",
        odometry_topic: str = "",
        camera_name: str = "front",
        pair_tolerance: float = 0.05,
        odometry_tolerance: float = 0.1,
        T_camera_lidar: list[float] = (),
        camera_xyz_rpy: list[float] = (),
        lidar_in_base_xyz_rpy: list[float] = (),
        intrinsics: list[float] = (),
        depth_scale: float = 0.001,
        on_corrupt_frame: str = "skip",
    ):
        self.path = Path(path)
        if not self.path.exists():
            raise InputError(f"{self.path}: no such bag")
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
            "image_topic": (image_topic, _IMAGE_TYPES),
            "depth_topic": (depth_topic, _IMAGE_TYPES),
            "camera_info_topic": (camera_info_topic, (CAMERA_INFO,)),
            "odometry_topic": (odometry_topic, (ODOMETRY,)),
        }
        for option, (topic, types) in wanted.items():
            if not topic:
                continue
            if topic not in self.topics:
                raise InputError(f"{self.path}: no topic {topic!r} ([sensor] {option}); the bag has: {listing}")
            if self.topics[topic][0] not in types:
                raise InputError(
                    f"{self.path}: topic {topic!r} ([sensor] {option}) is {self.topics[topic][0]}, "
                    f"expected {' or '.join(types)}"
                )
        self.lidar_topic, self.image_topic, self.depth_topic = lidar_topic, image_topic, depth_topic
        self.camera_info_topic, self.odometry_topic = camera_info_topic, odometry_topic
        self.camera_name = camera_name
        self.pair_tolerance, self.odometry_tolerance = float(pair_tolerance), float(odometry_tolerance)
        self.depth_scale = float(depth_scale)
        self.on_corrupt_frame = on_corrupt_frame
        self.configured_T_camera_lidar = _extrinsics_option("T_camera_lidar", list(T_camera_lidar), 16)
        if self.configured_T_camera_lidar is None:
            T_lidar_camera = _extrinsics_option("camera_xyz_rpy", list(camera_xyz_rpy), 6)
            self.configured_T_camera_lidar = None if T_lidar_camera is None else invert(T_lidar_camera)
        self.configured_T_base_lidar = _extrinsics_option("lidar_in_base_xyz_rpy", list(lidar_in_base_xyz_rpy), 6)
        self.configured_intrinsics = list(intrinsics)
        if self.configured_intrinsics and len(self.configured_intrinsics) != 4:
            raise UserError(f"[sensor] intrinsics: expected fx fy cx cy, got {len(self.configured_intrinsics)} numbers")
        if image_topic and not camera_info_topic and not self.configured_intrinsics:
            raise UserError(
                f"[sensor] image_topic {image_topic!r} needs camera_info_topic or intrinsics "
                f"(fx fy cx cy); CameraInfo topics in the bag: "
                f"{', '.join(t for t, (k, _) in self.topics.items() if k == CAMERA_INFO) or 'none'}"
            )
        self.skipped: list[tuple[int, str]] = []
        self.static_transforms = StaticTransforms()
        self._camera_info = None
        self._T_camera_lidar: np.ndarray | None = None
        self._T_base_lidar: np.ndarray | None = None
        self._read_static_parts()

    def __len__(self) -> int:
        return self.topics[self.lidar_topic][1]

    def _read_static_parts(self) -> None:
        """/tf_static and the first CameraInfo: read once, before the frames."""
        with _open_reader(self.path) as reader:
            tf = [c for c in reader.connections if c.topic in ("/tf_static", "tf_static") and c.msgtype == TF]
            # (reader.messages with no connections would read every message)
            for connection, _, raw in reader.messages(connections=tf) if tf else ():
                self.static_transforms.add_message(reader.deserialize(raw, connection.msgtype))
            info = [c for c in reader.connections if c.topic == self.camera_info_topic]
            for connection, _, raw in reader.messages(connections=info) if info else ():
                self._camera_info = reader.deserialize(raw, connection.msgtype)
                break

    # -- frames ---------------------------------------------------------------------------------

    @read_ahead  # decoded in a background thread, a frame or two ahead of the pipeline
    def frames(self) -> Iterator[Frame]:
        streams = {
            name: _Stream(topic)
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
        with _open_reader(self.path) as reader:
            connections = [c for c in reader.connections if c.topic == self.lidar_topic or c.topic in by_topic]
            for connection, bag_ns, raw in reader.messages(connections=connections):
                try:
                    message = reader.deserialize(raw, connection.msgtype)
                except Exception as error:  # a corrupt message: a skipped scan or a missing image
                    if connection.topic == self.lidar_topic:
                        self._skip(index, f"cannot deserialize {connection.topic}: {error}")
                        index += 1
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
                    frame = self._complete(*completed, streams, tolerance)
                    if frame is not None:
                        yield frame
                    # Older messages can pair with no scan still to come.
                    oldest = pending[0][1] if pending else completed[1]
                    for name, stream in streams.items():
                        stream.trim(oldest - tolerance[name] - 1e-6)
            while pending:
                frame = self._complete(*pending.popleft(), streams, tolerance)
                if frame is not None:
                    yield frame

    def _skip(self, index: int, reason: str) -> None:
        if self.on_corrupt_frame == "error":
            raise InputError(f"{self.path}: scan {index}: {reason}")
        log.warning("rosbag: skipping scan %d of %s: %s", index, self.path, reason)
        self.skipped.append((index, reason))

    def _complete(self, index: int, stamp: float, cloud, message_time_ns: int, streams, tolerance) -> Frame | None:
        try:
            return self._frame(index, stamp, cloud, message_time_ns, streams, tolerance)
        except (InputError, ValueError, cv2.error) as error:
            self._skip(index, str(error))
            return None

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
        image = self._colour(message)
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

    @staticmethod
    def _colour(message) -> np.ndarray:
        if hasattr(message, "format"):  # CompressedImage: OpenCV decodes to BGR
            image = compressed_image_array(message)
            if image.ndim == 2:
                return cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_GRAY2RGB)
            return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        array, encoding = image_array(message)
        conversions = {
            "rgb8": None,
            "8UC3": None,
            "bgr8": cv2.COLOR_BGR2RGB,
            "rgba8": cv2.COLOR_RGBA2RGB,
            "bgra8": cv2.COLOR_BGRA2RGB,
            "mono8": cv2.COLOR_GRAY2RGB,
            "8UC1": cv2.COLOR_GRAY2RGB,
        }
        if encoding not in conversions:
            raise InputError(f"colour image encoding {encoding!r} is not supported ({', '.join(conversions)})")
        code = conversions[encoding]
        return array.copy() if code is None else cv2.cvtColor(array, code)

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


def open_rosbag_path(path: Path) -> dict | None:
    """Options for a ROS bag (``.bag``, a ROS 2 bag folder, or its ``.db3``/``.mcap``), else None.

    RealSense recordings are left to the ``l515`` sensor. The topics are guessed.
    """
    path = Path(path)
    if path.is_file() and is_realsense_recording(path):
        return None
    is_bag = (
        (path.is_file() and path.suffix.lower() == ".bag")
        or (path.is_dir() and (path / "metadata.yaml").is_file())
        or (path.is_file() and path.suffix.lower() in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file())
    )
    if not is_bag:
        return None
    try:
        topics = bag_topics(path)
    except (InputError, UserError):
        return None
    chosen = detect_topics(topics)
    if not chosen["lidar_topic"]:
        return None
    if chosen["image_topic"] and not chosen["camera_info_topic"]:
        chosen["image_topic"] = chosen["depth_topic"] = ""
    return {"path": str(_reader_path(path)), **{k: v for k, v in chosen.items() if v}}


@hookimpl
def dynfilter_providers():
    return [
        Provider(
            "sensor",
            "rosbag",
            RosbagSensor,
            "ROS 1 .bag and ROS 2 bags (sqlite3, mcap): PointCloud2 + Image/CompressedImage + CameraInfo + Odometry",
            (
                Option(
                    "path",
                    Path,
                    None,
                    "the .bag file, or the ROS 2 bag folder (or its .db3/.mcap)",
                    required=True,
                    must_exist=True,
                ),
                Option("lidar_topic", str, "", "sensor_msgs/PointCloud2 topic (empty = the bag's only one)"),
                Option("image_topic", str, "", "colour Image or CompressedImage topic (empty = no camera)"),
                Option("depth_topic", str, "", "depth image registered to the colour image (16UC1/mono16 or 32FC1)"),
                Option("camera_info_topic", str, "", "CameraInfo of the colour camera"),
                Option("odometry_topic", str, "", "nav_msgs/Odometry topic (wheel odometry)"),
                Option("camera_name", str, "front", "name of the camera in frames and detections"),
                Option("pair_tolerance", float, 0.05, "max time between a scan and its image, s", min=0.0),
                Option("odometry_tolerance", float, 0.1, "max time between a scan and its odometry, s", min=0.0),
                Option(
                    "T_camera_lidar",
                    list[float],
                    [],
                    "LiDAR -> camera optical frame, 16 numbers row-major (default: from /tf_static)",
                ),
                Option(
                    "camera_xyz_rpy",
                    list[float],
                    [],
                    "camera optical frame in the LiDAR frame: x y z (m) "
                    "roll pitch yaw (rad); alternative to T_camera_lidar",
                ),
                Option(
                    "lidar_in_base_xyz_rpy",
                    list[float],
                    [],
                    "LiDAR in the odometry's base frame: x y z roll "
                    "pitch yaw (default: from /tf_static, else identity)",
                ),
                Option("intrinsics", list[float], [], "fx fy cx cy when there is no CameraInfo topic"),
                Option("depth_scale", float, 0.001, "metres per unit of 16-bit depth images", min=0.0),
                Option(
                    "on_corrupt_frame",
                    str,
                    "skip",
                    "a corrupt scan: skip it (logged) or stop",
                    choices=("skip", "error"),
                ),
            ),
            open_path=open_rosbag_path,
        )
    ]
