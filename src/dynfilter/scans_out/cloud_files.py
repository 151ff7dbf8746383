"""One point-cloud file per frame: binary PLY or PCD, every per-point field the scan has.

``x y z`` (float32, LiDAR frame, m), then what the frame carries: ``intensity`` (float32),
``time`` (float32, s after the frame's timestamp), ``ring`` (uint16; int32 in PLY, whose
16-bit types Open3D's reader skips), and in flag mode ``dynamic`` (uint8, 1 = removed by
dynfilter). Both are the formats' standard binary little-endian layouts, so Open3D
(``open3d.t.io.read_point_cloud`` keeps the extra fields), PCL and KISS-ICP's generic
loader read them. Each file is written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..outputs import atomic_path

__all__ = ["write_cloud_file", "CLOUD_SUFFIXES"]

CLOUD_SUFFIXES = (".ply", ".pcd")
_PLY_TYPES = {"f4": "float", "f8": "double", "i4": "int", "u1": "uchar"}
_PCD_TYPES = {"f4": ("F", 4), "f8": ("F", 8), "u2": ("U", 2), "u1": ("U", 1)}


def _records(columns: dict[str, np.ndarray]) -> np.ndarray:
    count = len(next(iter(columns.values())))
    dtype = np.dtype([(name, "<" + array.dtype.str[1:]) for name, array in columns.items()])
    records = np.empty(count, dtype=dtype)
    for name, array in columns.items():
        records[name] = array
    return records


def _ply_header(records: np.ndarray) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment written by dynfilter", f"element vertex {len(records)}"]
    lines += [f"property {_PLY_TYPES[records.dtype[name].str[1:]]} {name}" for name in records.dtype.names]
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


def _pcd_header(records: np.ndarray) -> bytes:
    names = records.dtype.names
    kinds = [_PCD_TYPES[records.dtype[name].str[1:]] for name in names]
    lines = [
        "# .PCD v0.7 - written by dynfilter",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(size) for _, size in kinds),
        "TYPE " + " ".join(kind for kind, _ in kinds),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {len(records)}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {len(records)}",
        "DATA binary",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_cloud_file(path: Path, columns: dict[str, np.ndarray], check=None) -> None:
    """``columns`` (name -> N array, ``x y z`` first) as a binary PLY or PCD, by ``path``'s suffix;
    ``check(temporary)`` as :func:`~dynfilter.outputs.atomic_path` takes it."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        columns = {
            name: array.astype(np.int32) if array.dtype.itemsize == 2 else array for name, array in columns.items()
        }
    records = _records(columns)
    header = _ply_header(records) if path.suffix.lower() == ".ply" else _pcd_header(records)
    with atomic_path(path, check=check) as temporary:
        with open(temporary, "wb") as stream:
            stream.write(header)
            stream.write(records.tobytes())
