"""A bag written in parts, so that a killed run leaves a readable bag up to its last flush.

rosbags cannot append to a bag, and a bag is readable only once closed (a ROS 1 bag's
index, a ROS 2 bag's ``metadata.yaml``, an MCAP file's summary are written last). So the
output is written as a sequence of whole bags, ``<bag>.parts/0000``, ``0001``, ... (ROS 2
bag folders, or ``NNNN.bag`` files), each closed and renamed into place at a flush; at the
end of the run (complete, Ctrl-C or SIGTERM) they are merged into ``<bag>`` (written beside
it under a temporary name, then renamed) and the parts are removed. After a SIGKILL the
parts stay: each is a whole bag, readable together (``rosbags``' ``AnyReader(parts)``;
KISS-ICP and ``rosbag play`` take a folder of ROS 1 ``.bag`` parts as one split bag); a
``--resume`` rebuilds the bag from the run's first frame.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..errors import UserError

__all__ = ["ConnectionSpec", "BagParts", "ROS1", "SQLITE3", "MCAP", "parts_folder", "remove_bag", "open_bag_reader"]

ROS1, SQLITE3, MCAP = "ros1", "sqlite3", "mcap"


@dataclass(frozen=True)
class ConnectionSpec:
    """A connection as the input bag declared it (or as a generated bag declares it)."""

    topic: str
    msgtype: str
    msgdef: str | None = None
    digest: str | None = None
    callerid: str | None = None
    latching: int | None = None
    serialization_format: str = "cdr"
    offered_qos_profiles: tuple = ()

    @classmethod
    def of(cls, connection) -> ConnectionSpec:
        ext = connection.ext
        msgdef = connection.msgdef.data if connection.msgdef is not None else None
        return cls(
            connection.topic,
            connection.msgtype,
            msgdef or None,
            connection.digest or None,
            getattr(ext, "callerid", None),
            getattr(ext, "latching", None),
            getattr(ext, "serialization_format", "cdr"),
            tuple(getattr(ext, "offered_qos_profiles", ()) or ()),
        )


def parts_folder(path: Path) -> Path:
    """Where the parts of the bag at ``path`` are written before they are merged."""
    return path.with_name(path.name + ".parts")


def remove_bag(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif os.path.lexists(path):
        path.unlink()


def _open_writer(path: Path, storage: str):
    if storage == ROS1:
        from rosbags.rosbag1 import Writer

        return Writer(path)
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == MCAP else StoragePlugin.SQLITE3
    return Writer(path, version=9, storage_plugin=plugin)


def _add_connection(writer, storage: str, spec: ConnectionSpec, typestore):
    known = spec.msgdef is not None and spec.digest is not None
    # A known definition is declared as it was; otherwise the typestore's is used.
    declared = {"typestore": None if known else typestore, "msgdef": spec.msgdef if known else None}
    if storage == ROS1:
        extra = {"md5sum": spec.digest if known else None, "callerid": spec.callerid, "latching": spec.latching}
    else:
        extra = {
            "rihs01": spec.digest if known else None,
            "serialization_format": spec.serialization_format,
            "offered_qos_profiles": spec.offered_qos_profiles,
        }
    return writer.add_connection(spec.topic, spec.msgtype, **declared, **extra)


def open_bag_reader(path: Path, storage: str):
    """rosbags' own reader of a ROS 1 bag file or a ROS 2 bag folder (not opened yet)."""
    if storage == ROS1:
        from rosbags.rosbag1 import Reader
    else:
        from rosbags.rosbag2 import Reader
    return Reader(path)


class BagParts:
    """Messages in, written to the current part; :meth:`flush` closes it; :meth:`merge` makes the bag."""

    def __init__(self, path: Path, storage: str, specs: list[ConnectionSpec], typestore):
        self.path, self.storage, self.specs, self.typestore = Path(path), storage, specs, typestore
        self.parts_dir = parts_folder(self.path)
        self.parts_dir.mkdir(parents=True, exist_ok=True)
        self._writer = None
        self._connections: dict[int, object] = {}
        self._number = len(self.parts())
        self._writing: Path | None = None

    def parts(self) -> list[Path]:
        suffix = ".bag" if self.storage == ROS1 else ""
        return sorted(p for p in self.parts_dir.iterdir() if p.name == f"{p.name[:4]}{suffix}" and p.name[:4].isdigit())

    def write(self, spec_index: int, timestamp_ns: int, data: bytes) -> None:
        if self._writer is None:
            self._start()
        self._writer.write(self._connections[spec_index], int(timestamp_ns), data)

    def _start(self) -> None:
        # A ROS 2 bag's storage file takes the folder's name: the part is written as writing/NNNN.
        suffix = ".bag" if self.storage == ROS1 else ""
        scratch = self.parts_dir / ".writing"
        remove_bag(scratch)
        scratch.mkdir()
        writing = scratch / f"{self._number:04d}{suffix}"
        writer = _open_writer(writing, self.storage)
        try:
            writer.open()
            connections = {
                index: _add_connection(writer, self.storage, spec, self.typestore)
                for index, spec in enumerate(self.specs)
            }
        except BaseException:
            # Half open (a full disk, an interrupt inside sqlite): never kept as the current part, so the
            # merge at the end still finds the parts flushed before (rosbags cannot close such a writer).
            remove_bag(scratch)
            raise
        self._writer, self._writing, self._connections = writer, writing, connections

    def flush(self) -> None:
        """Close the current part (a whole bag from now on), if any message went into it."""
        if self._writer is None:
            return
        self._writer.close()
        suffix = ".bag" if self.storage == ROS1 else ""
        os.replace(self._writing, self.parts_dir / f"{self._number:04d}{suffix}")
        self._writer, self._writing = None, None
        self._number += 1

    def merge(self) -> None:
        """The parts as one bag at ``path`` (replacing what is there only once it is whole); parts removed."""
        self.flush()
        scratch = self.path.with_name(f".{self.path.name}.merging")
        remove_bag(scratch)
        scratch.mkdir()
        merging = scratch / self.path.name
        writer = _open_writer(merging, self.storage)
        writer.open()
        try:
            connections = [_add_connection(writer, self.storage, spec, self.typestore) for spec in self.specs]
            by_key = {(spec.topic, spec.msgtype): connection for spec, connection in zip(self.specs, connections)}
            for part in self.parts():
                with open_bag_reader(part, self.storage) as reader:
                    for connection, timestamp, data in reader.messages():
                        writer.write(by_key[(connection.topic, connection.msgtype)], timestamp, data)
        except BaseException:
            writer.close()
            remove_bag(scratch)
            raise
        writer.close()
        if self.path.is_dir() and not self.path.is_symlink():
            previous = self.path.with_name(f".{self.path.name}.previous")
            remove_bag(previous)
            os.replace(self.path, previous)
            os.replace(merging, self.path)
            remove_bag(previous)
        else:
            if self.path.is_symlink():
                raise UserError(
                    f"could not write {self.path}: it is a symbolic link (dynfilter never writes through one)"
                )
            os.replace(merging, self.path)
        remove_bag(scratch)
        shutil.rmtree(self.parts_dir)

    def abandon(self) -> None:
        """Close the current part without keeping it (an error mid-write)."""
        if self._writer is not None:
            try:
                self._writer.close()
            finally:
                remove_bag(self._writing.parent)
                self._writer = None
