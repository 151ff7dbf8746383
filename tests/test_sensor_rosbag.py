"""Sensor ``rosbag``: real ROS 1 and ROS 2 (sqlite3, mcap) bags written with rosbags' writers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from dynfilter.errors import CorruptFrame, InputError, UserError
from dynfilter.frame_source import FrameSource
from dynfilter.geometry import invert, make_transform, yaw_transform
from dynfilter.plugins import load_registry
from dynfilter.types import CameraIntrinsics
from dynfilter_sensors import ros_messages as rm
from dynfilter_sensors.rosbag import transform_from_xyz_rpy

SCANS = 5
K = CameraIntrinsics(64, 48, 50.0, 51.0, 31.5, 23.5)
# Camera optical frame in the LiDAR frame: 10 cm up, looking along LiDAR x.
T_LIDAR_CAMERA = make_transform(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.05, 0.0, 0.1])
T_BASE_LIDAR = make_transform(translation=[0.2, 0.0, 0.4])
ODOMETRY_TIMES = 99.953 + 0.02 * np.arange(int(SCANS * 0.1 * 50) + 5)  # 50 Hz, 3 ms off the 10 ms grid


def make_sensor(**options):
    entry = load_registry().get("sensor", "rosbag")
    defaults = {o.name: o.default for o in entry.provider.options}
    return entry.provider.create({**defaults, **options})


def scan(k: int):
    rng = np.random.default_rng(k)
    points = rng.uniform(-10, 10, (300 + k, 3)).astype(np.float32)
    return (
        points,
        rng.uniform(0, 255, len(points)).astype(np.float32),
        rng.integers(0, 16, len(points)).astype(np.uint16),
        np.linspace(0, 0.1, len(points)).astype(np.float32),
    )


def colour(k: int) -> np.ndarray:
    return np.random.default_rng(100 + k).integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)


def depth_mm(k: int) -> np.ndarray:
    return np.full((K.height, K.width), 1500 + 10 * k, dtype=np.uint16)


def odometry_pose(t: float) -> np.ndarray:
    return yaw_transform(0.5 * t, 0.0, 0.1 * t)


def write_bag(
    path, kind: str, *, compressed: bool = False, image_offset: float = 0.01, tf: bool = True, cut_image: int = -1
):
    """SCANS scans at 10 Hz from t=100 s, images ``image_offset`` later, odometry at 50 Hz.

    ``cut_image``: the colour image of that scan is written cut short (it does not deserialize)."""
    typestore = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    if kind == "ros1":
        if "tf2_msgs/msg/TFMessage" not in typestore.fielddefs:  # not in rosbags' noetic store
            typestore.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        writer = Writer1(path)
        serialize = typestore.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = typestore.serialize_cdr
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    with writer:
        topics = {
            "/velodyne_points": "sensor_msgs/msg/PointCloud2",
            "/camera/color/image_raw": image_type,
            "/camera/aligned_depth_to_color/image_raw": image_type,
            "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
            "/odom": "nav_msgs/msg/Odometry",
            "/tf_static": "tf2_msgs/msg/TFMessage",
        }
        connections = {
            topic: writer.add_connection(topic, kind_, typestore=typestore) for topic, kind_ in topics.items()
        }
        messages = []
        if tf:
            messages.append(
                (
                    99.0,
                    "/tf_static",
                    rm.make_tf_message(
                        typestore,
                        99.0,
                        [
                            ("base_link", "velodyne", T_BASE_LIDAR),
                            ("velodyne", "camera_color_optical_frame", T_LIDAR_CAMERA),
                        ],
                    ),
                )
            )
        for k in range(SCANS):
            t = 100.0 + 0.1 * k
            points, intensity, ring, times = scan(k)
            messages.append(
                (t, "/velodyne_points", rm.make_pointcloud2(typestore, t, "velodyne", points, intensity, ring, times))
            )
            ti = t + image_offset
            bgr = cv2.cvtColor(colour(k), cv2.COLOR_RGB2BGR)
            image = (
                rm.make_compressed_image(typestore, ti, "camera_color_optical_frame", bgr)
                if compressed
                else rm.make_image(typestore, ti, "camera_color_optical_frame", bgr, "bgr8")
            )
            messages.append((ti, "/camera/color/image_raw", image))
            if compressed:  # compressed_depth_image_transport: a 12-byte config header, then a PNG
                depth = rm.make_compressed_image(typestore, ti, "camera_color_optical_frame", depth_mm(k))
                depth.format = "16UC1; compressedDepth png"
                depth.data = np.concatenate([np.zeros(12, np.uint8), depth.data])
            else:
                depth = rm.make_image(typestore, ti, "camera_color_optical_frame", depth_mm(k), "16UC1")
            messages.append((ti, "/camera/aligned_depth_to_color/image_raw", depth))
            messages.append(
                (ti, "/camera/color/camera_info", rm.make_camera_info(typestore, ti, "camera_color_optical_frame", K))
            )
        for j in range(len(ODOMETRY_TIMES)):
            t = ODOMETRY_TIMES[j]
            messages.append((t, "/odom", rm.make_odometry(typestore, t, "odom", "base_link", odometry_pose(t))))
        cut_at = 100.0 + 0.1 * cut_image + image_offset
        for t, topic, message in sorted(messages, key=lambda m: m[0]):
            data = serialize(message, topics[topic])
            if topic == "/camera/color/image_raw" and abs(t - cut_at) < 1e-9:
                data = data[:40]
            writer.write(connections[topic], int(round(t * 1e9)), data)
    return path


TOPICS = dict(
    lidar_topic="/velodyne_points",
    image_topic="/camera/color/image_raw",
    depth_topic="/camera/aligned_depth_to_color/image_raw",
    camera_info_topic="/camera/color/camera_info",
    odometry_topic="/odom",
)


@pytest.mark.parametrize("kind, name", [("ros1", "run.bag"), ("sqlite3", "run_db3"), ("mcap", "run_mcap")])
def test_bags_read_back(tmp_path, kind, name):
    bag = write_bag(tmp_path / name, kind)
    sensor = make_sensor(path=bag, **TOPICS)
    assert len(sensor) == SCANS
    frames = list(sensor.frames())
    assert [f.index for f in frames] == list(range(SCANS))
    for k, frame in enumerate(frames):
        points, intensity, ring, times = scan(k)
        assert frame.timestamp == pytest.approx(100.0 + 0.1 * k)
        assert np.array_equal(frame.points, points)
        assert np.array_equal(frame.intensity, intensity) and np.array_equal(frame.ring, ring)
        assert np.allclose(frame.point_times, times)
        view = frame.camera("front")
        assert np.array_equal(view.image, colour(k))
        assert view.intrinsics == K
        assert view.timestamp == pytest.approx(100.01 + 0.1 * k)
        assert view.depth[0, 0] == pytest.approx(1.5 + 0.01 * k)
        # From /tf_static: camera <- velodyne.
        assert np.allclose(view.T_camera_lidar, invert(T_LIDAR_CAMERA), atol=1e-9)
        # Nearest odometry (50 Hz) through base_link -> velodyne.
        nearest_t = ODOMETRY_TIMES[np.argmin(np.abs(ODOMETRY_TIMES - frame.timestamp))]
        assert np.allclose(frame.odometry, odometry_pose(nearest_t) @ T_BASE_LIDAR, atol=1e-6)
        assert not frame.warnings


def test_compressed_images_and_configured_extrinsics(tmp_path):
    bag = write_bag(tmp_path / "compressed.bag", "ros1", compressed=True, tf=False)
    configured = make_transform(translation=[0.0, 0.0, 0.3])
    sensor = make_sensor(path=bag, **TOPICS, T_camera_lidar=configured.ravel().tolist())
    frames = list(sensor.frames())
    assert len(frames) == SCANS
    assert np.array_equal(frames[2].cameras[0].image, colour(2))  # PNG: lossless
    assert frames[2].cameras[0].depth[3, 3] == pytest.approx(1.52)  # compressedDepth PNG
    assert np.allclose(frames[0].cameras[0].T_camera_lidar, configured)
    # Without /tf_static the odometry is taken as the LiDAR's own.
    nearest_t = ODOMETRY_TIMES[np.argmin(np.abs(ODOMETRY_TIMES - 100.0))]
    assert np.allclose(frames[0].odometry, odometry_pose(nearest_t), atol=1e-6)
    xyz_rpy = [0.05, 0.0, 0.1, -np.pi / 2, 0.0, -np.pi / 2]
    assert np.allclose(transform_from_xyz_rpy(xyz_rpy), T_LIDAR_CAMERA, atol=1e-9)
    sensor = make_sensor(path=bag, **TOPICS, camera_xyz_rpy=xyz_rpy)
    assert np.allclose(next(iter(sensor.frames())).cameras[0].T_camera_lidar, invert(T_LIDAR_CAMERA), atol=1e-9)


def test_missing_extrinsics_is_a_clear_error(tmp_path):
    bag = write_bag(tmp_path / "no_tf.bag", "ros1", tf=False)
    with pytest.raises(UserError, match="T_camera_lidar"):
        list(make_sensor(path=bag, **TOPICS).frames())


def test_images_out_of_tolerance_are_flagged(tmp_path):
    bag = write_bag(tmp_path / "late", "sqlite3", image_offset=0.08)
    frames = list(make_sensor(path=bag, **TOPICS, pair_tolerance=0.015).frames())
    assert len(frames) == SCANS
    assert all(not f.cameras and any("no image" in w for w in f.warnings) for f in frames)
    # With a wider tolerance each scan gets its own image (80 ms later, the next scan's is 20 ms earlier).
    frames = list(make_sensor(path=bag, **TOPICS, pair_tolerance=0.09).frames())
    assert [f.cameras[0].timestamp for f in frames[1:]] == pytest.approx(
        [100.0 + 0.1 * k - 0.02 for k in range(1, SCANS)]
    )


def test_missing_topic_lists_the_topics_the_bag_has(tmp_path):
    bag = write_bag(tmp_path / "run.bag", "ros1")
    with pytest.raises(InputError, match=r"no topic '/points'.*/velodyne_points \(sensor_msgs/msg/PointCloud2, 5\)"):
        make_sensor(path=bag, lidar_topic="/points")
    with pytest.raises(InputError, match="is sensor_msgs/msg/Image, expected"):
        make_sensor(path=bag, lidar_topic="/camera/color/image_raw")


def test_open_path_guesses_topics(tmp_path):
    provider = load_registry().get("sensor", "rosbag").provider
    bag1 = write_bag(tmp_path / "run.bag", "ros1")
    assert provider.open_path(bag1) == {"path": str(bag1), **TOPICS}
    bag2 = write_bag(tmp_path / "run_mcap", "mcap")
    assert provider.open_path(bag2)["path"] == str(bag2)
    mcap_file = next(bag2.glob("*.mcap"))
    assert provider.open_path(mcap_file)["path"] == str(bag2)
    sensor = make_sensor(**provider.open_path(bag2))
    assert len(list(sensor.frames())) == SCANS
    assert provider.open_path(tmp_path) is None
    not_a_bag = tmp_path / "x.bag"
    not_a_bag.write_text("nope")
    with pytest.raises(InputError, match="x.bag: not a readable ROS bag"):  # said, not passed over
        provider.open_path(not_a_bag)
    with pytest.raises(InputError, match="not a readable ROS bag"):
        make_sensor(path=not_a_bag)


def test_corrupt_scan_is_skipped(tmp_path):
    """A scan whose PointCloud2 lacks z is skipped (logged), the others come through."""
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "corrupt"
    with Writer2(path, version=9) as writer:
        connection = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=typestore)
        for k in range(3):
            message = rm.make_pointcloud2(typestore, 1.0 + k, "lidar", scan(k)[0])
            if k == 1:
                message.fields = message.fields[:2]
            writer.write(connection, int((1.0 + k) * 1e9), typestore.serialize_cdr(message, connection.msgtype))
    sensor = make_sensor(path=path)
    assert len(sensor) == 3
    with pytest.raises(CorruptFrame, match="scan 1: PointCloud2 without field") as raised:
        sensor.read(1)
    assert raised.value.index == 1
    # Any order: an earlier scan reads the bag again from its start.
    assert [sensor.read(k).index for k in (2, 0, 2)] == [2, 0, 2]
    source = FrameSource(sensor)
    assert [f.index for f in source.frames()] == [0, 2]
    assert source.skipped[0][0] == 1 and "without field(s) z" in source.skipped[0][1]
    with pytest.raises(CorruptFrame, match="without field"):
        list(FrameSource(sensor, on_corrupt_frame="error").frames())


def test_an_image_message_that_does_not_deserialize_is_a_warning(tmp_path):
    """A corrupt colour image message is named in a scan's warnings, not silently dropped."""
    bag = write_bag(tmp_path / "cut", "ros2", cut_image=2)
    frames = list(make_sensor(path=bag, **TOPICS).frames())
    assert [f.index for f in frames] == list(range(SCANS))
    notes = [w for f in frames for w in f.warnings if "cannot be deserialized" in w]
    assert notes == ["1 /camera/color/image_raw messages read with this scan cannot be deserialized; not used"]
    assert not frames[2].cameras and frames[3].cameras  # scan 2 has no image, scan 3 has its own


@pytest.mark.parametrize("store", [Stores.ROS1_NOETIC, Stores.ROS2_HUMBLE])
def test_message_decoding_round_trips(store):
    """Encodings and PointCloud2 layouts, through real serialization and deserialization."""
    typestore = get_typestore(store)
    serialize = typestore.serialize_ros1 if store == Stores.ROS1_NOETIC else typestore.serialize_cdr
    deserialize = typestore.deserialize_ros1 if store == Stores.ROS1_NOETIC else typestore.deserialize_cdr

    def round_trip(message):
        return deserialize(serialize(message, message.__msgtype__), message.__msgtype__)

    rng = np.random.default_rng(1)
    for array, encoding in [
        (rng.integers(0, 256, (5, 7, 3), dtype=np.uint8), "rgb8"),
        (rng.integers(0, 65535, (5, 7), dtype=np.uint16), "mono16"),
        (rng.uniform(0, 9, (5, 7)).astype(np.float32), "32FC1"),
        (rng.integers(0, 256, (5, 7, 4), dtype=np.uint8), "bgra8"),
    ]:
        decoded, found = rm.image_array(round_trip(rm.make_image(typestore, 1.0, "cam", array, encoding)))
        assert found == encoding and decoded.dtype == array.dtype and np.array_equal(decoded, array)
    # An Ouster-style cloud: uint32 nanosecond offsets in "t", "reflectivity", NaN points dropped.
    PointField = typestore.types["sensor_msgs/msg/PointField"]
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("pad", "<f4"),
            ("t", "<u4"),
            ("reflectivity", "<u2"),
            ("ring", "<u1"),
            ("pad2", "u1"),
        ]
    )
    cloud = np.zeros(4, dtype=dtype)
    cloud["x"], cloud["y"], cloud["z"] = [1, 2, np.nan, 4], [0, 1, 0, 1], [0, 0, 0, 2]
    cloud["t"], cloud["reflectivity"], cloud["ring"] = [0, 1000, 2000, 50_000_000], [5, 6, 7, 8], [0, 1, 2, 3]
    fields = [
        PointField(name=n, offset=dtype.fields[n][1], datatype=c, count=1)
        for n, c in (("x", 7), ("y", 7), ("z", 7), ("t", 6), ("reflectivity", 4), ("ring", 2))
    ]
    message = typestore.types["sensor_msgs/msg/PointCloud2"](
        header=rm.make_header(typestore, 5.0, "os_lidar"),
        height=1,
        width=4,
        fields=fields,
        is_bigendian=False,
        point_step=dtype.itemsize,
        row_step=4 * dtype.itemsize,
        data=np.frombuffer(cloud.tobytes(), np.uint8),
        is_dense=False,
    )
    arrays = rm.pointcloud2_arrays(round_trip(message))
    assert arrays["points"].tolist() == [[1, 0, 0], [2, 1, 0], [4, 1, 2]]
    assert arrays["point_times"].tolist() == pytest.approx([0.0, 1e-6, 0.05])
    assert arrays["intensity"].tolist() == [5, 6, 8] and arrays["ring"].tolist() == [0, 1, 3]
