"""ROS messages <-> numpy, for messages deserialized by ``rosbags`` (ROS 1 and ROS 2 alike).

Decoders: ``sensor_msgs/PointCloud2`` (x y z and optional intensity, ring, per-point
time), ``Image`` (rgb8/bgr8/rgba8/bgra8/mono8/mono16/16UC1/32FC1), ``CompressedImage``
(JPEG/PNG, and ``compressedDepth`` PNG), ``CameraInfo``, ``nav_msgs/Odometry``,
``geometry_msgs/Transform`` and ``tf2_msgs/TFMessage`` (a static transform tree).
Encoders build the same messages from arrays (for tests and for converting data into
bags). ROS 1 field names (``K``, ``D``) and ROS 2 ones (``k``, ``d``) are both read.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dynfilter.api import CameraIntrinsics, InputError, invert, make_transform

__all__ = [
    "stamp_seconds",
    "colour_image_rgb",
    "pointcloud2_arrays",
    "image_array",
    "compressed_image_array",
    "camera_info_intrinsics",
    "pose_matrix",
    "transform_matrix",
    "StaticTransforms",
    "make_header",
    "make_pointcloud2",
    "make_image",
    "make_compressed_image",
    "make_camera_info",
    "make_odometry",
    "make_tf_message",
]

# sensor_msgs/PointField datatypes.
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_INTENSITY_NAMES = ("intensity", "reflectivity", "i")
_RING_NAMES = ("ring", "channel", "laser_id")
_TIME_NAMES = ("time", "t", "timestamp", "offset_time", "time_offset")


def stamp_seconds(stamp) -> float:
    """A ``builtin_interfaces/Time`` (ROS 1 times come as the same type from rosbags) in seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def pointcloud2_arrays(message) -> dict[str, np.ndarray | None]:
    """``points`` (N x 3 float32), ``intensity``, ``ring`` (uint16), ``point_times`` (s, relative
    to the header stamp) of a PointCloud2; points with a non-finite coordinate are dropped."""
    fields = {field.name: field for field in message.fields}
    missing = [axis for axis in "xyz" if axis not in fields]
    if missing:
        raise InputError(f"PointCloud2 without field(s) {', '.join(missing)} (it has {', '.join(fields)})")
    endian = ">" if message.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name, field in fields.items():
        if field.datatype not in _POINTFIELD_DTYPES or field.count != 1:
            continue
        names.append(name)
        formats.append(endian + _POINTFIELD_DTYPES[field.datatype])
        offsets.append(field.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": message.point_step})
    data = np.asarray(message.data, dtype=np.uint8)
    count = int(message.width) * int(message.height)
    if message.height > 1 and message.row_step != message.width * message.point_step:
        # Rows are padded: drop the padding before reinterpreting.
        rows = data[: message.row_step * message.height].reshape(message.height, message.row_step)
        data = np.ascontiguousarray(rows[:, : message.width * message.point_step]).ravel()
    if data.size < count * message.point_step:
        raise InputError(f"PointCloud2 data has {data.size} bytes for {count} points of {message.point_step}")
    cloud = np.frombuffer(data[: count * message.point_step].tobytes(), dtype=dtype)
    points = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float32)
    valid = np.all(np.isfinite(points), axis=1)
    result: dict[str, np.ndarray | None] = {"points": np.ascontiguousarray(points[valid])}
    result["intensity"] = _first_field(cloud, _INTENSITY_NAMES, valid, np.float32)
    result["ring"] = _first_field(cloud, _RING_NAMES, valid, np.uint16)
    times = None
    for name in _TIME_NAMES:
        if name in cloud.dtype.names:
            raw = cloud[name][valid]
            if np.issubdtype(raw.dtype, np.integer):
                times = raw.astype(np.float64) * 1e-9  # Ouster-style nanoseconds since the stamp
            else:
                times = raw.astype(np.float64)
                if times.size and np.nanmax(np.abs(times)) > 1e6:  # absolute times (e.g. Hesai)
                    times = times - stamp_seconds(message.header.stamp)
            break
    result["point_times"] = times
    return result


def _first_field(cloud, names, valid, dtype):
    for name in names:
        if name in cloud.dtype.names:
            return np.ascontiguousarray(cloud[name][valid]).astype(dtype)
    return None


_ENCODINGS = {  # encoding -> (numpy dtype, channels)
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "8UC3": ("u1", 3),
    "mono16": ("u2", 1),
    "16UC1": ("u2", 1),
    "32FC1": ("f4", 1),
}


def image_array(message) -> tuple[np.ndarray, str]:
    """A sensor_msgs/Image as an array (H x W [x C], its own dtype) and its encoding."""
    encoding = message.encoding
    if encoding not in _ENCODINGS:
        raise InputError(f"image encoding {encoding!r} is not supported ({', '.join(_ENCODINGS)})")
    kind, channels = _ENCODINGS[encoding]
    dtype = np.dtype(kind).newbyteorder(">" if message.is_bigendian else "<")
    row_bytes = message.width * channels * dtype.itemsize
    data = np.asarray(message.data, dtype=np.uint8)
    if data.size < message.step * message.height or message.step < row_bytes:
        raise InputError(f"image data has {data.size} bytes, expected {message.step} x {message.height}")
    rows = data[: message.step * message.height].reshape(message.height, message.step)[:, :row_bytes]
    array = np.ascontiguousarray(rows).view(dtype).reshape(message.height, message.width, channels)
    array = array.astype(dtype.newbyteorder("="))
    return (array[..., 0] if channels == 1 else array), encoding


def compressed_image_array(message) -> np.ndarray:
    """A sensor_msgs/CompressedImage decoded by OpenCV (BGR colour, or 16-bit depth unchanged)."""
    import cv2

    data = np.asarray(message.data, dtype=np.uint8).tobytes()
    if "compresseddepth" in message.format.lower():
        # compressed_depth_image_transport prepends a 12-byte config header to the PNG.
        start = data.find(b"\x89PNG")
        if start < 0:
            raise InputError(f"compressedDepth image without a PNG payload (format {message.format!r})")
        data = data[start:]
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"cannot decode the compressed image (format {message.format!r})")
    return image


def _field(message, *names):
    for name in names:
        if hasattr(message, name):
            return getattr(message, name)
    raise AttributeError(names[0])


def camera_info_intrinsics(message) -> CameraIntrinsics:
    """Pinhole intrinsics of a CameraInfo (``K``; images are taken to be undistorted)."""
    K = np.asarray(_field(message, "k", "K"), dtype=np.float64).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"CameraInfo has no focal length (K = {K.ravel().tolist()})")
    return CameraIntrinsics.from_matrix(K, int(message.width), int(message.height))


def pose_matrix(pose) -> np.ndarray:
    """A geometry_msgs/Pose as a 4 x 4 transform."""
    q = pose.orientation
    return make_transform(
        Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), [pose.position.x, pose.position.y, pose.position.z]
    )


def transform_matrix(transform) -> np.ndarray:
    """A geometry_msgs/Transform as a 4 x 4 transform."""
    q = transform.rotation
    return make_transform(
        Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(),
        [transform.translation.x, transform.translation.y, transform.translation.z],
    )


class StaticTransforms:
    """A static TF tree: ``add`` TransformStamped messages, ask ``lookup(target, source)``."""

    def __init__(self):
        self.parent: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)

    def add_message(self, message) -> None:
        for stamped in message.transforms:
            self.parent[stamped.child_frame_id.lstrip("/")] = (
                stamped.header.frame_id.lstrip("/"),
                transform_matrix(stamped.transform),
            )

    def _to_root(self, frame: str) -> tuple[list[str], np.ndarray]:
        """The chain from ``frame`` up to its root and ``T_root_frame``."""
        chain, transform = [frame], np.eye(4)
        while frame in self.parent and len(chain) < 100:
            frame, T_parent_child = self.parent[frame][0], self.parent[frame][1]
            transform = T_parent_child @ transform
            chain.append(frame)
        return chain, transform

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """``T_target_source``, or None when the two frames are not connected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return np.eye(4)
        target_chain, T_root_target = self._to_root(target)
        source_chain, T_root_source = self._to_root(source)
        if target_chain[-1] != source_chain[-1]:
            return None
        return invert(T_root_target) @ T_root_source

    def __bool__(self) -> bool:
        return bool(self.parent)


# -- encoders ---------------------------------------------------------------------------------


def _time(typestore, seconds: float):
    Time = typestore.types["builtin_interfaces/msg/Time"]
    sec = int(np.floor(seconds))
    return Time(sec=sec, nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


def make_header(typestore, seconds: float, frame_id: str, seq: int = 0):
    """A std_msgs/Header (with ``seq`` for ROS 1 typestores)."""
    Header = typestore.types["std_msgs/msg/Header"]
    if "seq" in typestore.fielddefs["std_msgs/msg/Header"][1][0]:
        return Header(seq=seq, stamp=_time(typestore, seconds), frame_id=frame_id)
    return Header(stamp=_time(typestore, seconds), frame_id=frame_id)


def make_pointcloud2(
    typestore,
    seconds: float,
    frame_id: str,
    points: np.ndarray,
    intensity: np.ndarray | None = None,
    ring: np.ndarray | None = None,
    times: np.ndarray | None = None,
):
    """A dense PointCloud2 with float32 x y z [intensity], uint16 [ring], float32 [time]."""
    PointField = typestore.types["sensor_msgs/msg/PointField"]
    columns = [("x", "<f4", 7), ("y", "<f4", 7), ("z", "<f4", 7)]
    if intensity is not None:
        columns.append(("intensity", "<f4", 7))
    if ring is not None:
        columns.append(("ring", "<u2", 4))
    if times is not None:
        columns.append(("time", "<f4", 7))
    dtype = np.dtype([(name, kind) for name, kind, _ in columns])
    cloud = np.zeros(len(points), dtype=dtype)
    cloud["x"], cloud["y"], cloud["z"] = np.asarray(points, dtype=np.float32).T
    for name, values in (("intensity", intensity), ("ring", ring), ("time", times)):
        if values is not None:
            cloud[name] = values
    fields = [PointField(name=name, offset=dtype.fields[name][1], datatype=code, count=1) for name, _, code in columns]
    return typestore.types["sensor_msgs/msg/PointCloud2"](
        header=make_header(typestore, seconds, frame_id),
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=dtype.itemsize,
        row_step=dtype.itemsize * len(points),
        data=np.frombuffer(cloud.tobytes(), dtype=np.uint8),
        is_dense=True,
    )


def make_image(typestore, seconds: float, frame_id: str, array: np.ndarray, encoding: str):
    """A sensor_msgs/Image of ``array`` (H x W [x C]) with the given encoding."""
    array = np.ascontiguousarray(array)
    height, width = array.shape[:2]
    step = array.strides[0]
    return typestore.types["sensor_msgs/msg/Image"](
        header=make_header(typestore, seconds, frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=np.frombuffer(array.tobytes(), dtype=np.uint8),
    )


def make_compressed_image(typestore, seconds: float, frame_id: str, bgr: np.ndarray, fmt: str = "png"):
    """A sensor_msgs/CompressedImage (PNG or JPEG) of a BGR (or 16-bit) image."""
    import cv2

    ok, encoded = cv2.imencode(f".{fmt}", bgr)
    assert ok
    return typestore.types["sensor_msgs/msg/CompressedImage"](
        header=make_header(typestore, seconds, frame_id), format=fmt, data=encoded.ravel()
    )


def make_camera_info(typestore, seconds: float, frame_id: str, intrinsics: CameraIntrinsics):
    """A sensor_msgs/CameraInfo of undistorted pinhole intrinsics."""
    CameraInfo = typestore.types["sensor_msgs/msg/CameraInfo"]
    names = [name for name, _ in typestore.fielddefs["sensor_msgs/msg/CameraInfo"][1]]
    upper = "K" in names
    K = intrinsics.matrix
    P = np.hstack([K, np.zeros((3, 1))])
    RegionOfInterest = typestore.types["sensor_msgs/msg/RegionOfInterest"]
    values = {
        "header": make_header(typestore, seconds, frame_id),
        "height": intrinsics.height,
        "width": intrinsics.width,
        "distortion_model": "plumb_bob",
        ("D" if upper else "d"): np.zeros(5),
        ("K" if upper else "k"): K.ravel(),
        ("R" if upper else "r"): np.eye(3).ravel(),
        ("P" if upper else "p"): P.ravel(),
        "binning_x": 0,
        "binning_y": 0,
        "roi": RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    }
    return CameraInfo(**values)


def _pose_parts(typestore, transform: np.ndarray):
    quaternion = Rotation.from_matrix(transform[:3, :3]).as_quat()
    Quaternion = typestore.types["geometry_msgs/msg/Quaternion"]
    return transform[:3, 3], Quaternion(x=quaternion[0], y=quaternion[1], z=quaternion[2], w=quaternion[3])


def make_odometry(typestore, seconds: float, frame_id: str, child_frame_id: str, pose: np.ndarray):
    """A nav_msgs/Odometry with ``pose`` (4 x 4, child in frame_id) and zero twist."""
    types = typestore.types
    translation, quaternion = _pose_parts(typestore, pose)
    Point, Vector3 = types["geometry_msgs/msg/Point"], types["geometry_msgs/msg/Vector3"]
    pose_message = types["geometry_msgs/msg/PoseWithCovariance"](
        pose=types["geometry_msgs/msg/Pose"](
            position=Point(x=translation[0], y=translation[1], z=translation[2]), orientation=quaternion
        ),
        covariance=np.zeros(36),
    )
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](
            linear=Vector3(x=0.0, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=0.0)
        ),
        covariance=np.zeros(36),
    )
    return types["nav_msgs/msg/Odometry"](
        header=make_header(typestore, seconds, frame_id), child_frame_id=child_frame_id, pose=pose_message, twist=twist
    )


def make_tf_message(typestore, seconds: float, transforms: list[tuple[str, str, np.ndarray]]):
    """A tf2_msgs/TFMessage of ``(parent, child, T_parent_child)`` transforms."""
    types = typestore.types
    stamped = []
    for parent, child, transform in transforms:
        translation, quaternion = _pose_parts(typestore, transform)
        stamped.append(
            types["geometry_msgs/msg/TransformStamped"](
                header=make_header(typestore, seconds, parent),
                child_frame_id=child,
                transform=types["geometry_msgs/msg/Transform"](
                    translation=types["geometry_msgs/msg/Vector3"](
                        x=translation[0], y=translation[1], z=translation[2]
                    ),
                    rotation=quaternion,
                ),
            )
        )
    return types["tf2_msgs/msg/TFMessage"](transforms=stamped)


def colour_image_rgb(message) -> np.ndarray:
    """An ``Image`` or ``CompressedImage`` message as H x W x 3 uint8 RGB (InputError for other encodings)."""
    import cv2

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
