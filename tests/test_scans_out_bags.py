"""[output.scans] bags: ROS 1 and ROS 2 (sqlite3, mcap) bags with IMU, images, tf and odometry, filtered and
read back with rosbags: every non-LiDAR message byte-identical, every scan its header, fields and points
minus exactly removed.npz's; a generated bag from a non-bag input; KISS-ICP's own pipeline on a filtered bag."""

from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np
import pytest
import tomli_w
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from dynfilter.config import build_provider
from dynfilter.errors import UserError
from dynfilter.outputs import read_removed
from dynfilter.pipeline import run_pipeline
from dynfilter.scans_out.pointcloud2 import DYNAMIC_FIELD
from dynfilter.types import CameraIntrinsics
from dynfilter_sensors import ros_messages as rm

FRAMES = 10
LIDAR = "/velodyne_points"
NAN_EVERY = 97  # a non-finite point every so often, as organised clouds have: the sensor skips them
K = CameraIntrinsics(32, 24, 30.0, 30.0, 15.5, 11.5)


@pytest.fixture(scope="module")
def walker_frames():
    sensor = build_provider("sensor", "simulated-corridor", preset="walkers", frames=FRAMES, render_images=False)
    return list(sensor.frames())


def typestore_for(kind: str):
    typestore = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in typestore.fielddefs:
        typestore.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return typestore


def imu(typestore, seconds: float, k: int):
    types = typestore.types
    return types["sensor_msgs/msg/Imu"](
        header=rm.make_header(typestore, seconds, "imu_link"),
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=np.sin(0.01 * k), w=np.cos(0.01 * k)),
        orientation_covariance=np.zeros(9),
        angular_velocity=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.02),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=types["geometry_msgs/msg/Vector3"](x=0.1 * k, y=0.0, z=9.81),
        linear_acceleration_covariance=np.zeros(9),
    )


def write_input_bag(path, kind: str, frames):
    """The walkers scans (with NaN points) + 100 Hz IMU, camera images and info, odometry, /tf, /tf_static."""
    typestore = typestore_for(kind)
    if kind == "ros1":
        writer, serialize = Writer1(path), typestore.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer2(path, version=9, storage_plugin=plugin), typestore.serialize_cdr
    topics = {
        LIDAR: "sensor_msgs/msg/PointCloud2",
        "/imu/data": "sensor_msgs/msg/Imu",
        "/camera/image_raw": "sensor_msgs/msg/Image",
        "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/odom": "nav_msgs/msg/Odometry",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/tf_static": "tf2_msgs/msg/TFMessage",
    }
    rng = np.random.default_rng(7)
    messages = [
        (
            frames[0].timestamp - 0.5,
            "/tf_static",
            rm.make_tf_message(typestore, 0.5, [("velodyne", "camera", np.eye(4))]),
        )
    ]
    for frame in frames:
        t = frame.timestamp
        points = np.insert(frame.points, np.arange(0, len(frame.points), NAN_EVERY), np.nan, axis=0)
        keep = np.isfinite(points[:, 0])
        intensity = np.zeros(len(points), np.float32)
        intensity[keep] = frame.intensity
        ring = np.zeros(len(points), np.uint16)
        ring[keep] = frame.ring
        times = np.zeros(len(points), np.float32)
        times[keep] = frame.point_times
        cloud = rm.make_pointcloud2(typestore, t, "velodyne", points, intensity, ring, times)
        messages.append((t + 0.004, LIDAR, cloud))  # recorded 4 ms after its stamp, as a driver publishes
        image = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
        messages.append((t + 0.01, "/camera/image_raw", rm.make_image(typestore, t + 0.01, "camera", image, "rgb8")))
        messages.append((t + 0.01, "/camera/camera_info", rm.make_camera_info(typestore, t + 0.01, "camera", K)))
        messages.append((t + 0.002, "/odom", rm.make_odometry(typestore, t, "odom", "velodyne", frame.odometry)))
        messages.append((t + 0.003, "/tf", rm.make_tf_message(typestore, t, [("odom", "velodyne", frame.odometry)])))
    for k in range(int(FRAMES * 10) + 20):  # IMU from before the first scan to after the last
        t = frames[0].timestamp - 0.1 + 0.01 * k
        messages.append((t, "/imu/data", imu(typestore, t, k)))
    with writer:
        connections = {
            topic: writer.add_connection(topic, kind_, typestore=typestore) for topic, kind_ in topics.items()
        }
        for t, topic, message in sorted(messages, key=lambda m: m[0]):
            writer.write(connections[topic], int(round(t * 1e9)), serialize(message, topics[topic]))
    return path


def bag_messages(path, kind: str):
    """[(connection, record time, raw bytes)] in bag order, read with rosbags' own reader."""
    with (Reader1 if kind == "ros1" else Reader2)(path) as reader:
        return [(c, t, bytes(raw)) for c, t, raw in reader.messages()]


def filter_config(bag, scans: dict) -> dict:
    return {
        "sensor": {"name": "rosbag", "path": str(bag), "lidar_topic": LIDAR, "odometry_topic": "/odom"},
        "removal": {"name": "none", "moving": {"enabled": True}},
        "backend": {"name": "kiss-icp"},
        "output": {"flush_every": 4, "overview": False, "evaluate": False, "scans": scans},
        "rerun": {"enabled": False},
    }


def finite_rows(cloud, typestore) -> np.ndarray:
    arrays = rm.pointcloud2_arrays(cloud)  # the sensor's reading: the finite points, in order
    data = np.frombuffer(bytes(cloud.data), dtype=np.uint8).reshape(-1, cloud.point_step)
    x = data[:, :4].copy().view("<f4")[:, 0]
    rows = np.flatnonzero(np.isfinite(x))
    assert len(rows) == len(arrays["points"])
    return rows


@pytest.mark.parametrize(
    ("kind", "name", "mode"), [("ros1", "in.bag", "drop"), ("sqlite3", "in_db3", "flag"), ("mcap", "in_mcap", "drop")]
)
def test_bag_round_trip(tmp_path, walker_frames, kind, name, mode):
    bag = write_input_bag(tmp_path / name, kind, walker_frames)
    out = tmp_path / ("out.bag" if kind == "ros1" else "out")
    run_dir = tmp_path / "run"
    summary = run_pipeline(filter_config(bag, {"format": "rosbag", "path": str(out), "mode": mode}), output_dir=run_dir)
    assert summary["frames"] == FRAMES and summary["points_removed"] > 500
    assert not out.with_name(out.name + ".parts").exists()  # merged into one bag
    if kind != "ros1":
        assert (out / "metadata.yaml").is_file() and any(out.glob("*.mcap" if kind == "mcap" else "*.db3"))
    removed = read_removed(run_dir / "removed.npz")
    typestore = typestore_for(kind)
    deserialize = typestore.deserialize_ros1 if kind == "ros1" else typestore.deserialize_cdr
    source, written = bag_messages(bag, kind), bag_messages(out, kind)

    def others(messages):
        return [(c.topic, c.msgtype, t, raw) for c, t, raw in messages if c.topic != LIDAR]

    assert others(written) == others(source)  # every non-LiDAR message, byte for byte, in order
    connections = {(c.topic, c.msgtype, c.digest) for c, _, _ in source}
    assert {(c.topic, c.msgtype, c.digest) for c, _, _ in written} == connections
    scans_in = [(t, raw) for c, t, raw in source if c.topic == LIDAR]
    scans_out = [(t, raw) for c, t, raw in written if c.topic == LIDAR]
    assert [t for t, _ in scans_out] == [t for t, _ in scans_in]
    for index, ((_, raw_in), (_, raw_out)) in enumerate(zip(scans_in, scans_out)):
        cloud_in = deserialize(raw_in, "sensor_msgs/msg/PointCloud2")
        cloud_out = deserialize(raw_out, "sensor_msgs/msg/PointCloud2")
        assert cloud_out.header == cloud_in.header
        assert cloud_out.is_bigendian == cloud_in.is_bigendian
        rows_in = np.frombuffer(bytes(cloud_in.data), dtype=np.uint8).reshape(-1, cloud_in.point_step)
        rows_out = np.frombuffer(bytes(cloud_out.data), dtype=np.uint8).reshape(-1, cloud_out.point_step)
        removed_rows = finite_rows(cloud_in, typestore)[removed[index]]
        if mode == "drop":
            assert cloud_out.fields == cloud_in.fields and cloud_out.point_step == cloud_in.point_step
            np.testing.assert_array_equal(rows_out, np.delete(rows_in, removed_rows, axis=0))
        else:
            assert cloud_out.fields[:-1] == cloud_in.fields
            dynamic = cloud_out.fields[-1]
            assert (dynamic.name, dynamic.offset, dynamic.datatype) == (DYNAMIC_FIELD, cloud_in.point_step, 2)
            np.testing.assert_array_equal(rows_out[:, : cloud_in.point_step], rows_in)
            np.testing.assert_array_equal(np.flatnonzero(rows_out[:, dynamic.offset]), removed_rows)
        assert (
            cloud_out.width * cloud_out.height == len(rows_out)
            and cloud_out.row_step == cloud_out.width * cloud_out.point_step
        )


def test_non_bag_input_gets_a_bag_with_the_scans_tf_static_and_images(tmp_path):
    out = tmp_path / "generated"
    config = {
        "sensor": {
            "name": "simulated-corridor",
            "preset": "walkers",
            "frames": 4,
            "image_width": 64,
            "image_height": 48,
        },
        "detector": {"name": "ground-truth"},
        "backend": {"name": "kiss-icp"},
        "output": {
            "overview": False,
            "evaluate": False,
            "scans": {"format": "rosbag", "path": str(out), "images": True},
        },
        "rerun": {"enabled": False},
    }
    run_pipeline(config, output_dir=tmp_path / "run")
    removed = read_removed(tmp_path / "run" / "removed.npz")
    typestore = typestore_for("sqlite3")
    messages = bag_messages(out, "sqlite3")
    topics = [c.topic for c, _, _ in messages]
    assert topics.count("/points") == 4 and topics.count("/tf_static") == 1
    assert topics.count("/front/image_raw") == 4 and topics.count("/front/camera_info") == 4
    sensor = build_provider("sensor", "simulated-corridor", preset="walkers", frames=4, image_width=64, image_height=48)
    clouds = [typestore.deserialize_cdr(raw, c.msgtype) for c, _, raw in messages if c.topic == "/points"]
    for frame, cloud in zip(sensor.frames(), clouds):
        arrays = rm.pointcloud2_arrays(cloud)
        np.testing.assert_array_equal(arrays["points"], np.delete(frame.points, removed[frame.index], axis=0))
        np.testing.assert_array_equal(arrays["ring"], np.delete(frame.ring, removed[frame.index]))
        assert (
            rm.stamp_seconds(cloud.header.stamp) == pytest.approx(frame.timestamp) and cloud.header.frame_id == "lidar"
        )
    (tf,) = [typestore.deserialize_cdr(raw, c.msgtype) for c, _, raw in messages if c.topic == "/tf_static"]
    transform = tf.transforms[0]
    assert (transform.header.frame_id, transform.child_frame_id) == ("lidar", "front_optical")
    T_lidar_camera = np.linalg.inv(frame.cameras[0].T_camera_lidar)
    np.testing.assert_allclose(rm.transform_matrix(transform.transform), T_lidar_camera, atol=1e-9)
    info = [typestore.deserialize_cdr(raw, c.msgtype) for c, _, raw in messages if c.topic == "/front/camera_info"][0]
    assert rm.camera_info_intrinsics(info) == frame.cameras[0].intrinsics


@pytest.mark.skipif(shutil.which("kiss_icp_pipeline") is None, reason="kiss-icp's command line is not installed")
def test_kiss_icp_pipeline_reads_the_filtered_ros2_bag(tmp_path, walker_frames):
    bag = write_input_bag(tmp_path / "in", "sqlite3", walker_frames)
    out = tmp_path / "out"
    run_pipeline(filter_config(bag, {"format": "rosbag", "path": str(out)}), output_dir=tmp_path / "run")
    environment = {**os.environ, "kiss_icp_out_dir": str(tmp_path / "kiss")}
    subprocess.run(
        ["kiss_icp_pipeline", "--topic", LIDAR, str(out)], check=True, env=environment, capture_output=True, timeout=300
    )
    (poses_file,) = (tmp_path / "kiss" / "latest").glob("*_poses.npy")
    poses = np.load(poses_file)
    assert poses.shape == (FRAMES, 4, 4) and np.isfinite(poses).all()
    assert poses[-1, 0, 3] > 0.01 and abs(poses[-1, 2, 3]) < 0.05  # forward, on the floor


def test_a_ros2_bag_is_not_written_as_ros1_and_the_error_names_the_key(tmp_path, walker_frames):
    bag = write_input_bag(tmp_path / "in", "sqlite3", walker_frames[:2])
    scans = {"format": "rosbag", "storage": "ros1", "path": str(tmp_path / "out.bag")}
    with pytest.raises(UserError, match=r"\[output.scans\] storage = 'ros1'.*ROS 2 bag"):
        run_pipeline(filter_config(bag, scans), output_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists()  # refused before the run started, not at its first frame
    config = tmp_path / "rig.toml"  # from a config file, the error names it
    config.write_text(tomli_w.dumps(filter_config(bag, scans)))
    with pytest.raises(UserError, match=rf"^{config}: \[output.scans\] storage = 'ros1'"):
        run_pipeline(config, output_dir=tmp_path / "run")


def test_another_runs_scans_are_refused_unless_overwritten(tmp_path, walker_frames):
    bag = write_input_bag(tmp_path / "in", "sqlite3", walker_frames[:3])
    scans = {"format": "kitti", "path": str(tmp_path / "kitti")}
    run_pipeline(filter_config(bag, scans), output_dir=tmp_path / "first")
    (tmp_path / "kitti" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="holds scans of another run"):
        run_pipeline(filter_config(bag, scans), output_dir=tmp_path / "second")
    assert not (tmp_path / "second").exists()  # refused before the run started: no run folder
    run_pipeline(filter_config(bag, scans), output_dir=tmp_path / "third", overwrite=True)
    assert (tmp_path / "kitti" / "notes.txt").read_text() == "mine"  # only the writer's own files go
    assert len(list((tmp_path / "kitti" / "velodyne").glob("*.bin"))) == 3


def test_another_runs_bag_is_refused_before_the_run_starts(tmp_path, walker_frames):
    bag = write_input_bag(tmp_path / "in", "sqlite3", walker_frames[:2])
    scans = {"path": str(tmp_path / "filtered")}  # format auto: a bag, from a bag
    run_pipeline(filter_config(bag, scans), output_dir=tmp_path / "first")
    assert (tmp_path / "filtered" / "metadata.yaml").is_file()
    with pytest.raises(UserError, match="holds another run's bag"):
        run_pipeline(filter_config(bag, scans), output_dir=tmp_path / "second")
    assert not (tmp_path / "second").exists()


def test_an_organised_padded_cloud_keeps_its_shape_in_flag_mode():
    from dynfilter.scans_out.pointcloud2 import rewrite_cloud
    from dynfilter.types import Frame

    typestore = typestore_for("sqlite3")
    points = np.arange(24, dtype=np.float32).reshape(8, 3)
    points[[1, 6]] = np.nan  # two rows of the 2 x 4 grid without a return
    dense = rm.make_pointcloud2(typestore, 1.0, "lidar", points, np.arange(8, dtype=np.float32))
    rows = np.frombuffer(bytes(dense.data), np.uint8).reshape(2, 4 * dense.point_step)
    padded = np.hstack([rows, np.full((2, 5), 0xEE, np.uint8)]).ravel()  # 5 bytes of row padding
    cloud = type(dense)(**{**dense.__dict__, "height": 2, "width": 4, "row_step": rows.shape[1] + 5, "data": padded})
    frame = Frame(index=0, timestamp=1.0, points=points[np.isfinite(points[:, 0])])
    flagged = rewrite_cloud(typestore, cloud, frame, np.array([0, 4]), "flag")  # frame points 0, 4: rows 0, 5
    assert (flagged.height, flagged.width, flagged.row_step) == (2, 4, 4 * flagged.point_step)
    out = np.asarray(flagged.data).reshape(8, flagged.point_step)
    np.testing.assert_array_equal(out[:, dense.point_step], [1, 0, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(out[:, : dense.point_step], rows.reshape(8, dense.point_step))
    dropped = rewrite_cloud(typestore, cloud, frame, np.array([0, 4]), "drop")
    assert (dropped.height, dropped.width) == (1, 6)
    kept = np.asarray(dropped.data).reshape(6, dense.point_step)
    np.testing.assert_array_equal(kept, np.delete(rows.reshape(8, dense.point_step), [0, 5], axis=0))


@pytest.mark.parametrize("storage", ["sqlite3", "ros1"])
def test_a_part_whose_set_up_fails_leaves_the_earlier_parts_to_the_merge(tmp_path, monkeypatch, storage):
    # A Ctrl-C inside a new part's sqlite set-up (or a full disk there) left a half-open writer as the
    # current part; rosbags cannot close it, so the merge at the end failed and the whole bag was lost.
    from rosbags.typesys import Stores, get_typestore

    from dynfilter.scans_out import bag_parts
    from dynfilter.scans_out.bag_parts import BagParts, ConnectionSpec, open_bag_reader

    store = get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE)
    message = store.types["std_msgs/msg/String"](data="kept")
    data = (
        store.serialize_ros1(message, "std_msgs/msg/String")
        if storage == "ros1"
        else store.serialize_cdr(message, "std_msgs/msg/String")
    )
    path = tmp_path / ("out.bag" if storage == "ros1" else "out")
    parts = BagParts(path, storage, [ConnectionSpec("/chatter", "std_msgs/msg/String")], store)
    parts.write(0, 1_000, data)
    parts.flush()  # part 0: one whole bag
    real = bag_parts._open_writer

    def interrupted_in_open(*args):
        writer = real(*args)

        def open_():  # as a Ctrl-C in the middle of rosbags' Writer.open: nothing usable set up
            raise KeyboardInterrupt

        writer.open = open_
        return writer

    monkeypatch.setattr(bag_parts, "_open_writer", interrupted_in_open)
    with pytest.raises(KeyboardInterrupt):
        parts.write(0, 2_000, data)
    monkeypatch.setattr(bag_parts, "_open_writer", real)
    parts.merge()
    with open_bag_reader(path, storage) as reader:
        assert [timestamp for _, timestamp, _ in reader.messages()] == [1_000]
    assert not path.with_name(path.name + ".parts").exists()
