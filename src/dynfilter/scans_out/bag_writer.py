"""Filtered scans as a ROS bag (ROS 1 ``.bag``, ROS 2 sqlite3 or mcap), through ``rosbags``.

From a bag (the frames' :class:`~dynfilter.types.ScanSource` names it): every connection of
the input bag is declared again as it was (message definition, hash, caller id, latching,
QoS), and every message is copied in bag order, byte for byte, except the LiDAR topic's:
each scan's ``PointCloud2`` (found by its record time, ``ScanSource.message_time_ns``) is
rewritten with the removed points dropped or flagged (:mod:`.pointcloud2`), same record
time. A LiDAR message no frame came from (a corrupt scan the sensor or the pipeline
skipped) is dropped: it was never filtered, and a filtered bag must not hand the people
in it to the SLAM. After the last frame the rest of the input is copied (its non-LiDAR
messages), unless the run stopped early (interrupted, or ``--max-frames``).
The output is in the input's family (ROS 1 from ROS 1, ROS 2 sqlite3 or mcap from ROS 2).

From any other input: ``lidar_topic`` (``PointCloud2``: x y z, intensity, time, ring as the
frame has them, plus ``dynamic`` in flag mode), ``/tf_static`` with each camera's
extrinsics (``frame_id`` -> ``<camera>_optical``), and with ``images = true`` each camera's
``/<camera>/image_raw`` (rgb8) and ``/<camera>/camera_info``. Record times are the frames'
timestamps.

Written in parts, merged at the end (:mod:`.bag_parts`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError, UserError
from ..geometry import invert
from ..types import FrameResult
from .bag_parts import MCAP, ROS1, SQLITE3, BagParts, ConnectionSpec, open_bag_reader, parts_folder, remove_bag
from .columns import scan_columns
from .pointcloud2 import build_cloud, header, rewrite_cloud

__all__ = ["BagScansWriter", "input_storage", "present_bag", "check_bag_family", "POINTCLOUD2"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


def input_storage(path: Path) -> str:
    """The storage of a recorded bag: ``ros1`` (a .bag file), ``mcap`` or ``sqlite3`` (a ROS 2 bag folder)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".bag":
        return ROS1
    folder = path if path.is_dir() else path.parent
    return MCAP if any(folder.glob("*.mcap")) or any(folder.glob("*.mcap.zstd")) else SQLITE3


def _typestore(storage: str):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if storage == ROS1:
        typestore = get_typestore(Stores.ROS1_NOETIC)
        if TF_MESSAGE not in typestore.fielddefs:  # not in rosbags' noetic store
            typestore.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_MESSAGE))
        return typestore
    return get_typestore(Stores.ROS2_HUMBLE)


def present_bag(path: Path, *, resuming: bool, overwrite: bool) -> list[Path]:
    """The bag and parts at ``path`` that a run replaces (with ``overwrite``); a UserError when another
    run's are there and neither ``resuming`` nor ``overwrite``, or when what is there is not a bag (a
    user's folder or file is never deleted, whatever the flags). An empty folder is no bag: it goes."""
    present = [p for p in (path, parts_folder(path)) if os.path.lexists(p)]
    if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
        return present  # (rosbags writes a new folder: an empty one is removed, and nothing is lost)
    if path in present and not _is_bag(path):
        raise UserError(
            f"[output.scans] path {path}: holds something that is not a ROS bag "
            f"({_what_is_there(path)}); "
            f"dynfilter replaces only a bag there, even with --overwrite: choose another path"
        )
    if present and not resuming and not overwrite:
        raise UserError(
            f"[output.scans] path {path} holds another run's bag; use --overwrite to replace it, "
            f"--resume to continue that run, or another path"
        )
    return [] if resuming else present


def _what_is_there(path: Path) -> str:
    if path.is_symlink():
        return "a symbolic link"
    return "a folder without metadata.yaml" if path.is_dir() else "a file without the #ROSBAG V2.0 header"


def _is_bag(path: Path) -> bool:
    """A ROS 2 bag folder (its metadata.yaml) or a ROS 1 bag file (its header), not a link to one."""
    if path.is_symlink():
        return False
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    try:
        with path.open("rb") as handle:
            return handle.read(13) == b"#ROSBAG V2.0\n"
    except OSError:
        return False


def check_bag_family(storage: str, input_path: Path, output_path: Path | None = None) -> None:
    """A bag is copied through within its family: a UserError when ``storage`` is not the input's
    (``output_path``: the bag's path, when it ends in ``.bag``, which is what made auto choose ROS 1)."""
    family = input_storage(input_path)
    if (family == ROS1) != (storage == ROS1):
        why = f" (auto: the path {output_path} ends in .bag)" if output_path is not None else ""
        raise UserError(
            f"[output.scans] storage = {storage!r}{why}: the input {input_path} is a "
            f"{'ROS 1' if family == ROS1 else 'ROS 2'} bag; a bag is copied through within its family "
            f"(storage = {'ros1' if family == ROS1 else 'sqlite3 or mcap'}, or auto)"
        )


class BagScansWriter:
    def __init__(self, path: Path, *, storage: str, mode: str, options: dict, resuming: bool, overwrite: bool):
        self.path, self.storage, self.mode, self.options = Path(path), storage, mode, options
        self.parts_dir = parts_folder(self.path)
        for existing in present_bag(self.path, resuming=resuming, overwrite=overwrite):
            remove_bag(existing)
        if resuming:  # rebuilt from the run's first frame: the replayed frames, then the new ones
            remove_bag(self.parts_dir)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.typestore = _typestore(storage)
        self._serialize = self.typestore.serialize_ros1 if storage == ROS1 else self.typestore.serialize_cdr
        self._deserialize = self.typestore.deserialize_ros1 if storage == ROS1 else self.typestore.deserialize_cdr
        self.parts: BagParts | None = None
        self._copy = None  # the input bag's message stream, when copying a bag through
        self._pending = None
        self._frames = 0

    # -- start --------------------------------------------------------------------------------
    def _start(self, result: FrameResult) -> None:
        source = result.frame.source
        if source is not None and source.path is not None and source.message_time_ns is not None:
            self._start_copy(Path(source.path), source.topic)
        else:
            self._start_generated(result)

    def _start_copy(self, input_path: Path, topic: str) -> None:
        family = input_storage(input_path)
        if family != ROS1 and input_path.is_file():  # a ROS 2 bag named by its .db3 / .mcap file
            input_path = input_path.parent
        check_bag_family(self.storage, input_path)
        self.input_path = input_path
        self._reader = open_bag_reader(input_path, family)
        try:
            self._reader.open()
        except OSError as error:  # e.g. a full disk: rosbags decompresses a compressed bag to a temporary file
            raise InputError(
                f"{input_path}: cannot open the bag to copy it through ({error.strerror or error}; a compressed "
                f"bag is decompressed into {tempfile.gettempdir()}, TMPDIR chooses another folder)"
            ) from error
        connections = list(self._reader.connections)
        self.lidar_topic = topic
        self._spec_of = {connection.id: index for index, connection in enumerate(connections)}
        self.parts = BagParts(self.path, self.storage, [ConnectionSpec.of(c) for c in connections], self.typestore)
        self._copy = iter(self._reader.messages(connections=connections))

    def _start_generated(self, result: FrameResult) -> None:
        self.lidar_topic = self.options["lidar_topic"]
        specs = [ConnectionSpec(self.lidar_topic, POINTCLOUD2)]
        self._cameras = [view.name for view in result.frame.cameras]
        if self._cameras:
            specs.append(ConnectionSpec("/tf_static", TF_MESSAGE, latching=1 if self.storage == ROS1 else None))
        if self.options["images"]:
            for name in self._cameras:
                specs.append(ConnectionSpec(f"/{name}/image_raw", "sensor_msgs/msg/Image"))
                specs.append(ConnectionSpec(f"/{name}/camera_info", "sensor_msgs/msg/CameraInfo"))
        self.parts = BagParts(self.path, self.storage, specs, self.typestore)

    # -- frames -------------------------------------------------------------------------------
    def write(self, result: FrameResult) -> None:
        if self.parts is None:
            self._start(result)
        if self._copy is not None:
            self._write_copied(result)
        else:
            self._write_generated(result)
        self._frames += 1

    def _next(self):
        if self._pending is not None:
            item, self._pending = self._pending, None
            return item
        return next(self._copy, None)

    def _write_copied(self, result: FrameResult) -> None:
        """Copy the input up to this frame's scan (other scans dropped), then the rewritten scan."""
        wanted = int(result.frame.source.message_time_ns)
        while True:
            item = self._next()
            if item is None or item[1] > wanted:
                raise InputError(
                    f"{self.input_path}: no {self.lidar_topic} message recorded at {wanted} ns for frame "
                    f"{result.frame.index} (the scans must come from this bag, in order)"
                )
            connection, timestamp, data = item
            if connection.topic != self.lidar_topic:
                self.parts.write(self._spec_of[connection.id], timestamp, data)
            elif timestamp == wanted:
                message = self._deserialize(data, connection.msgtype)
                cloud = rewrite_cloud(self.typestore, message, result.frame, result.removal.removed, self.mode)
                self.parts.write(self._spec_of[connection.id], timestamp, self._serialize(cloud, connection.msgtype))
                return
            # else: a scan no frame came from (skipped): dropped

    def _write_generated(self, result: FrameResult) -> None:
        frame = result.frame
        stamp = int(round(float(frame.timestamp) * 1e9))
        frame_id = self.options["frame_id"]
        cloud = build_cloud(self.typestore, stamp, frame_id, scan_columns(result, self.mode).columns, seq=frame.index)
        if self._frames == 0 and self._cameras:
            self.parts.write(1, stamp, self._serialize(self._tf_static(frame, stamp, frame_id), TF_MESSAGE))
        self.parts.write(0, stamp, self._serialize(cloud, POINTCLOUD2))
        if self.options["images"]:
            for number, view in enumerate(frame.cameras):
                index = 2 + 2 * number
                view_stamp = int(round(float(view.timestamp) * 1e9))
                optical = f"{view.name}_optical"
                self.parts.write(
                    index, view_stamp, self._serialize(self._image(view, view_stamp, optical), "sensor_msgs/msg/Image")
                )
                info = self._camera_info(view, view_stamp, optical)
                self.parts.write(index + 1, view_stamp, self._serialize(info, "sensor_msgs/msg/CameraInfo"))

    # -- generated messages ---------------------------------------------------------------------
    def _tf_static(self, frame, stamp: int, frame_id: str):
        from scipy.spatial.transform import Rotation

        types = self.typestore.types
        stamped = []
        for view in frame.cameras:
            T_lidar_camera = invert(np.asarray(view.T_camera_lidar, dtype=np.float64))
            x, y, z, w = Rotation.from_matrix(T_lidar_camera[:3, :3]).as_quat()
            transform = types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](*map(float, T_lidar_camera[:3, 3])),
                rotation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
            )
            stamped.append(
                types["geometry_msgs/msg/TransformStamped"](
                    header=header(self.typestore, stamp, frame_id),
                    child_frame_id=f"{view.name}_optical",
                    transform=transform,
                )
            )
        return types[TF_MESSAGE](transforms=stamped)

    def _image(self, view, stamp: int, frame_id: str):
        image = np.ascontiguousarray(view.image, dtype=np.uint8)
        height, width = image.shape[:2]
        return self.typestore.types["sensor_msgs/msg/Image"](
            header=header(self.typestore, stamp, frame_id),
            height=height,
            width=width,
            encoding="rgb8",
            is_bigendian=0,
            step=width * 3,
            data=image.ravel(),
        )

    def _camera_info(self, view, stamp: int, frame_id: str):
        intrinsics = view.intrinsics
        K = intrinsics.matrix
        values = {
            "header": header(self.typestore, stamp, frame_id),
            "height": intrinsics.height,
            "width": intrinsics.width,
            "distortion_model": "plumb_bob",
            "d": np.zeros(5),
            "k": K.ravel(),
            "r": np.eye(3).ravel(),
            "p": np.hstack([K, np.zeros((3, 1))]).ravel(),
            "binning_x": 0,
            "binning_y": 0,
            "roi": self.typestore.types["sensor_msgs/msg/RegionOfInterest"](0, 0, 0, 0, False),
        }
        names = [name for name, _ in self.typestore.fielddefs["sensor_msgs/msg/CameraInfo"][1]]
        return self.typestore.types["sensor_msgs/msg/CameraInfo"](**{name: values[name.lower()] for name in names})

    # -- end ------------------------------------------------------------------------------------
    def flush(self) -> None:
        if self.parts is not None:
            self.parts.flush()

    def close(self, *, copy_rest: bool) -> None:
        """Finish the bag: the rest of the input's non-LiDAR messages if ``copy_rest``, then merge the parts."""
        if self.parts is None:
            return
        if self._copy is not None and copy_rest:
            while (item := self._next()) is not None:
                connection, timestamp, data = item
                if connection.topic != self.lidar_topic:
                    self.parts.write(self._spec_of[connection.id], timestamp, data)
        self.parts.merge()
        if self._copy is not None:
            self._reader.close()
