"""ROS bag files through ``rosbags``: open one (ROS 1 ``.bag``, ROS 2 sqlite3 or mcap), list its topics,
guess which topics a sensor should read, and hold a topic's recent messages for pairing by stamp."""

from __future__ import annotations

import atexit
import shutil
import tempfile
import threading
from collections import deque
from pathlib import Path

import numpy as np

from dynfilter.api import InputError, UserError

from .realsense_recording import is_realsense_recording

__all__ = [
    "open_reader",
    "reader_path",
    "bag_topics",
    "storage_counts",
    "open_rosbag_path",
    "scan_count",
    "read_messages",
    "detect_topics",
    "POINTCLOUD",
    "IMAGE",
    "COMPRESSED",
    "CAMERA_INFO",
    "ODOMETRY",
    "TF",
    "IMAGE_TYPES",
    "TopicStream",
]

#: Messages of one topic held while waiting for the scans they may pair with.
MAX_BUFFERED = 400

POINTCLOUD = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
IMAGE_TYPES = (IMAGE, COMPRESSED)


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as error:
        raise UserError("the rosbag sensor needs rosbags: pip install 'dynfilter[bags]'") from error
    return AnyReader, Stores, get_typestore


def reader_path(path: Path) -> Path:
    """What AnyReader opens: a ``.bag`` file or a ROS 2 bag folder (also from one of its files)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def open_reader(path: Path):
    return _any_reader([unpacked_bag(reader_path(path))])


#: The decompressed copies of file-compressed ROS 2 bags made in this process: {(bag, its files' state): copy}.
_UNPACKED: dict[tuple, Path] = {}
_UNPACKING = threading.Lock()


def unpacked_bag(path: Path) -> Path:
    """What rosbags opens for ``path`` (a ``.bag`` file or a ROS 2 bag folder): the bag itself, or for a
    file-compressed ROS 2 bag (``x.db3.zstd``, ``x.mcap.zstd``) its decompressed copy in the temporary
    folder, made once per process and removed at exit. rosbags' reader decompresses the whole bag into
    the temporary folder at each open, and a run opens its bag four to nine times (topics, counts,
    /tf_static, the scans; the format guess of ``--input`` and ``filter`` once more). A bag whose files
    change gets a new copy."""
    listing = _compressed_listing(path)
    if listing is None:
        return path
    metadata, files = listing
    try:
        key = (str(path.resolve()),) + tuple(_file_state(file) for file in [path / "metadata.yaml", *files])
    except OSError:  # a file gone meanwhile: rosbags' own error names it
        return path
    with _UNPACKING:
        copy = _UNPACKED.get(key)
        if copy is None or not copy.is_dir():
            for older in [known for known in _UNPACKED if known[0] == key[0]]:  # the bag as it was before
                shutil.rmtree(_UNPACKED.pop(older), ignore_errors=True)
            copy = _unpack(path, metadata, files)
            _UNPACKED[key] = copy
    return copy


def _bag_metadata(folder: Path) -> tuple[dict, list[str]] | None:
    """A ROS 2 bag folder's metadata (its ``rosbag2_bagfile_information``) and the storage files it
    lists; None without a metadata.yaml that parses (the reader says what is wrong with it)."""
    metadata_file = folder / "metadata.yaml"
    if not metadata_file.is_file():
        return None
    try:
        from ruamel.yaml import YAML

        metadata = YAML(typ="safe").load(metadata_file.read_text())["rosbag2_bagfile_information"]
        return metadata, [str(name) for name in metadata["relative_file_paths"]]
    except Exception:  # noqa: BLE001 -- not for this function to judge
        return None


def _compressed_listing(path: Path) -> tuple[dict, list[Path]] | None:
    """A file-compressed ROS 2 bag's metadata and storage files; None for any other bag."""
    listing = _bag_metadata(path)
    if listing is None:
        return None
    metadata, names = listing
    if str(metadata.get("compression_mode") or "").lower() != "file":
        return None
    if str(metadata.get("compression_format") or "").lower() != "zstd":
        return None
    if any(Path(name).name != name for name in names):  # (the copy is flat: no "../" out of it)
        return None
    files = [path / name for name in names]
    if not all(file.name.lower().endswith(".zstd") and file.is_file() for file in files):
        return None  # (a listed file missing or not compressed: rosbags' own error names it)
    return metadata, files


def _file_state(file: Path) -> tuple:
    state = file.stat()
    return file.name, state.st_size, state.st_mtime_ns


def _unpack(path: Path, metadata: dict, files: list[Path]) -> Path:
    """The decompressed copy of a file-compressed bag: its storage files decompressed, its metadata
    saying so (no compression, the files' names without ``.zstd``)."""
    from ruamel.yaml import YAML

    copy = Path(tempfile.mkdtemp(prefix="dynfilter-bag-"))
    atexit.register(shutil.rmtree, copy, True)
    try:
        for file in files:
            _decompressed(file, copy)
        unpacked = dict(metadata, compression_format="", compression_mode="")
        unpacked["relative_file_paths"] = [_without_zstd(file.name) for file in files]
        if isinstance(metadata.get("files"), list):
            unpacked["files"] = [
                dict(entry, path=_without_zstd(str(entry.get("path", "")))) for entry in metadata["files"]
            ]
        with (copy / "metadata.yaml").open("w") as out:
            YAML(typ="safe").dump({"rosbag2_bagfile_information": unpacked}, out)
    except OSError as error:  # e.g. a full temporary folder
        shutil.rmtree(copy, ignore_errors=True)
        raise InputError(
            f"{path}: cannot decompress the bag to read it ({error.strerror or error}; a compressed bag is "
            f"decompressed into {tempfile.gettempdir()}, TMPDIR chooses another folder)"
        ) from error
    return copy


def _without_zstd(name: str) -> str:
    return name[: -len(".zstd")] if name.lower().endswith(".zstd") else name


def _any_reader(paths: list[Path]):
    AnyReader, Stores, get_typestore = _rosbags()
    return AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def bag_topics(path: Path) -> dict[str, tuple[str, int]]:
    """``{topic: (message type, message count)}`` of a bag; InputError when it cannot be read."""
    try:
        with open_reader(path) as reader:
            topics: dict[str, tuple[str, int]] = {}
            for connection in reader.connections:
                _, count = topics.get(connection.topic, (connection.msgtype, 0))
                topics[connection.topic] = (connection.msgtype, count + connection.msgcount)
            return topics
    except UserError:
        raise
    except Exception as error:  # rosbags raises its own reader errors per format
        raise InputError(f"{path}: not a readable ROS bag ({type(error).__name__}: {error})") from error


def storage_counts(path: Path) -> dict[str, int] | None:
    """``{topic: message count}`` of a ROS 2 bag as its storage files count them (sqlite3's tables, the
    mcap's summary); its metadata.yaml only announces them, and a cut or edited one announces others.
    A file-compressed bag's files (``.db3.zstd``, ``.mcap.zstd``) are counted in its decompressed copy
    (:func:`unpacked_bag`). None for a ROS 1 bag (its counts are its own index) or storage files that
    do not open alone: then the metadata's counts are all there is."""
    folder = reader_path(path)
    if not folder.is_dir():
        return None
    folder = unpacked_bag(folder)
    listing = _bag_metadata(folder)  # the files the bag is made of (a stray .db3 beside them is not the bag's)
    if listing is None:  # the reader opened the bag: reading goes on by its metadata
        return None
    files = [folder / name for name in listing[1]]
    files = [file for file in files if file.suffix.lower() in (".db3", ".mcap") and file.is_file()]
    if not files:
        return None
    counts: dict[str, int] = {}
    try:
        with _any_reader(files) as reader:
            for connection in reader.connections:
                counts[connection.topic] = counts.get(connection.topic, 0) + connection.msgcount
    except Exception:  # the bag itself opened: reading goes on by its metadata
        return None
    return counts


def _decompressed(file: Path, scratch: Path) -> None:
    """A ``x.zstd`` storage file decompressed into ``scratch`` as ``x``."""
    try:
        from compression import zstd  # Python 3.14
    except ImportError:
        from backports import zstd  # what rosbags itself reads compressed bags with before 3.14
    with (
        file.open("rb") as packed,
        zstd.open(packed, "rb") as source,
        (scratch / _without_zstd(file.name)).open("wb") as out,
    ):
        shutil.copyfileobj(source, out)


def scan_count(path: Path, topic: str, announced: int) -> tuple[int, str | None]:
    """The messages on ``topic`` the bag's storage holds, and a warning when its metadata announced
    ``announced`` (a ROS 2 bag's metadata.yaml only announces them: a bag cut short, an edited file)."""
    counted = storage_counts(path)
    count = announced if counted is None else counted.get(topic, 0)
    if count == announced:
        return count, None
    return count, f"{path}: the bag holds {count} scans on {topic} although its metadata announces {announced}"


def read_messages(reader, connections, path: Path):
    """``reader.messages(connections=connections)``, with a read error (a bag damaged past its index:
    rosbags' ReaderError, sqlite's CorruptError, a garbage record length) as an InputError naming the
    bag where it happens: the frames read so far keep their outputs, as for any stopped run."""
    messages = reader.messages(connections=connections)
    last = None
    while True:
        try:
            connection, bag_ns, raw = next(messages)
        except StopIteration:
            return
        except Exception as error:  # rosbags raises its own reader errors per format, and others on garbage
            where = "from its start" if last is None else f"after bag time {last * 1e-9:.3f} s"
            detail = " ".join(str(error).split())
            detail = detail if len(detail) <= 160 else detail[:157] + "..."
            raise InputError(
                f"{path}: damaged bag: its messages cannot be read {where} ({type(error).__name__}: {detail})"
            ) from error
        last = bag_ns
        yield connection, bag_ns, raw


def detect_topics(topics: dict[str, tuple[str, int]]) -> dict[str, str]:
    """Topic options guessed from a bag's topics (the one PointCloud2, the colour and depth images, ...)."""

    def only(candidates):
        return candidates[0] if len(candidates) == 1 else ""

    by_type = lambda *types: sorted(t for t, (kind, _) in topics.items() if kind in types)  # noqa: E731
    images = by_type(*IMAGE_TYPES)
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


class TopicStream:
    """Recent messages of one paired topic, with their header stamps, for nearest-stamp lookup."""

    def __init__(self, topic: str):
        self.topic = topic
        self.items: deque[tuple[float, object]] = deque(maxlen=MAX_BUFFERED)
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
        storage = (
            sorted(p.name for p in path.glob("*") if p.suffix.lower() in (".db3", ".mcap")) if path.is_dir() else []
        )
        if storage:
            raise InputError(
                f"{path}: holds ROS 2 storage files ({', '.join(storage[:3])}) but no metadata.yaml: not a whole "
                "ROS 2 bag (ros2 bag reindex rebuilds the metadata)"
            )
        return None
    topics = bag_topics(path)  # a damaged bag: its own error, not "not a format any sensor recognises"
    chosen = detect_topics(topics)
    if not chosen["lidar_topic"]:
        raise InputError(
            f"{path}: a ROS bag without a sensor_msgs/PointCloud2 topic (its topics: {', '.join(sorted(topics))})"
        )
    if chosen["image_topic"] and not chosen["camera_info_topic"]:
        chosen["image_topic"] = chosen["depth_topic"] = ""
    return {"path": str(reader_path(path)), **{k: v for k, v in chosen.items() if v}}
