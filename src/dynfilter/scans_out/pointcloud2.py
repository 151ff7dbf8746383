"""``sensor_msgs/PointCloud2`` messages: a recorded one with the removed points dropped or flagged,
and new ones built from a frame (for inputs that are not bags). No file access here.

A recorded message keeps its header (stamp, frame id, sequence number), ``point_step``,
every field and every byte of each point it keeps; in drop mode ``height`` (1), ``width``
and ``row_step`` change; in flag mode a ``dynamic`` uint8 field (1 = removed) is added after
the last one (``point_step`` grows by 4, keeping the points 4-byte aligned), and an organised
cloud keeps its ``height`` and ``width`` (row padding dropped).
The sensor dropped the points with a non-finite coordinate from the frame: a frame's point
i is the message's i-th point with finite x, y and z. Those non-finite points are kept
(drop mode: they were not removed, only never read).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import InputError
from ..types import Frame

__all__ = ["rewrite_cloud", "build_cloud", "header", "POINTFIELD_UINT8", "DYNAMIC_FIELD"]

DYNAMIC_FIELD = "dynamic"
#: sensor_msgs/PointField datatypes.
POINTFIELD_UINT8, POINTFIELD_UINT16, POINTFIELD_FLOAT32, POINTFIELD_FLOAT64 = 2, 4, 7, 8
_COORDINATE_TYPES = {POINTFIELD_FLOAT32: "f4", POINTFIELD_FLOAT64: "f8"}


def _point_rows(message) -> np.ndarray:
    """The message's points as an (N, point_step) uint8 array (row padding removed)."""
    data = np.asarray(message.data, dtype=np.uint8)
    step, count = int(message.point_step), int(message.width) * int(message.height)
    if message.height > 1 and message.row_step != message.width * step:
        rows = data[: message.row_step * message.height].reshape(message.height, message.row_step)
        data = np.ascontiguousarray(rows[:, : message.width * step]).ravel()
    if data.size < count * step:
        raise InputError(f"PointCloud2 data has {data.size} bytes for {count} points of {step}")
    return data[: count * step].reshape(count, step)


def _finite_rows(message, rows: np.ndarray) -> np.ndarray:
    fields = {field.name: field for field in message.fields}
    endian = ">" if message.is_bigendian else "<"
    finite = np.ones(len(rows), dtype=bool)
    for axis in "xyz":
        field = fields.get(axis)
        if field is None or field.datatype not in _COORDINATE_TYPES:
            raise InputError(f"PointCloud2 without a float32/float64 field {axis!r} (it has {', '.join(fields)})")
        size = np.dtype(_COORDINATE_TYPES[field.datatype]).itemsize
        values = np.ascontiguousarray(rows[:, field.offset : field.offset + size]).view(
            endian + _COORDINATE_TYPES[field.datatype]
        )
        finite &= np.isfinite(values[:, 0])
    return np.flatnonzero(finite)


def rewrite_cloud(typestore, message, frame: Frame, removed: np.ndarray, mode: str):
    """The recorded ``message`` of ``frame`` with the frame's ``removed`` points dropped or flagged."""
    rows = _point_rows(message)
    frame_rows = _finite_rows(message, rows)
    if len(frame_rows) != len(frame.points):
        raise InputError(
            f"frame {frame.index}: its PointCloud2 message has {len(frame_rows)} finite points, the frame "
            f"{len(frame.points)}; the bag does not match the frame (was it read with another lidar_topic?)"
        )
    removed_rows = frame_rows[np.asarray(removed, dtype=np.int64)]
    step = int(message.point_step)
    fields = list(message.fields)
    height, width = 1, len(rows)
    if mode == "drop":
        keep = np.ones(len(rows), dtype=bool)
        keep[removed_rows] = False
        rows = rows[keep]
        width = len(rows)
    else:  # every point kept: an organised cloud stays organised
        height, width = int(message.height), int(message.width)
        if any(field.name == DYNAMIC_FIELD for field in fields):
            raise InputError(f"frame {frame.index}: the PointCloud2 already has a {DYNAMIC_FIELD!r} field")
        flagged = np.zeros((len(rows), step + 4), dtype=np.uint8)
        flagged[:, :step] = rows
        flagged[removed_rows, step] = 1
        rows = flagged
        PointField = typestore.types["sensor_msgs/msg/PointField"]
        fields.append(PointField(name=DYNAMIC_FIELD, offset=step, datatype=POINTFIELD_UINT8, count=1))
        step += 4
    return replace(
        message,
        height=height,
        width=width,
        fields=fields,
        point_step=step,
        row_step=width * step,
        data=np.ascontiguousarray(rows).ravel(),
    )


def header(typestore, stamp_ns: int, frame_id: str, seq: int = 0):
    """A std_msgs/Header (with ``seq`` in a ROS 1 typestore)."""
    Header = typestore.types["std_msgs/msg/Header"]
    Time = typestore.types["builtin_interfaces/msg/Time"]
    stamp = Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
    if "seq" in [name for name, _ in typestore.fielddefs["std_msgs/msg/Header"][1]]:
        return Header(seq=seq, stamp=stamp, frame_id=frame_id)
    return Header(stamp=stamp, frame_id=frame_id)


_DATATYPES = {"f4": POINTFIELD_FLOAT32, "f8": POINTFIELD_FLOAT64, "u2": POINTFIELD_UINT16, "u1": POINTFIELD_UINT8}


def build_cloud(typestore, stamp_ns: int, frame_id: str, columns: dict[str, np.ndarray], seq: int = 0):
    """A dense PointCloud2 of ``columns`` (:class:`~.columns.ScanColumns`), little-endian, packed."""
    PointField = typestore.types["sensor_msgs/msg/PointField"]
    PointCloud2 = typestore.types["sensor_msgs/msg/PointCloud2"]
    dtype = np.dtype([(name, "<" + array.dtype.str[1:]) for name, array in columns.items()])
    count = len(next(iter(columns.values())))
    records = np.empty(count, dtype=dtype)
    for name, array in columns.items():
        records[name] = array
    fields = [
        PointField(name=name, offset=dtype.fields[name][1], datatype=_DATATYPES[dtype[name].str[1:]], count=1)
        for name in dtype.names
    ]
    return PointCloud2(
        header=header(typestore, stamp_ns, frame_id, seq),
        height=1,
        width=count,
        fields=fields,
        is_bigendian=False,
        point_step=dtype.itemsize,
        row_step=dtype.itemsize * count,
        data=np.frombuffer(records.tobytes(), dtype=np.uint8),
        is_dense=True,
    )
