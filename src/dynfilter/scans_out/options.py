"""The ``[output.scans]`` table: every frame's scan written out, people removed or flagged.

Declared once here and checked here (its values, and that it never points where the sensor reads),
for :mod:`dynfilter.config`, which validates it with ``[output]`` and ``[rerun]``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..option_values import describe_value, validate_options
from ..providers import Option
from .choices import FORMATS, MODES, STORAGES

__all__ = ["SCANS_OPTIONS", "SCANS_TABLE", "validate_scans_table", "check_scans_apart_from_input"]

SCANS_TABLE = "output.scans"

SCANS_OPTIONS = (
    Option("format", str, "auto", "what to write: a ROS bag, a KITTI-style folder, or PLY/PCD files", choices=FORMATS),
    Option(
        "path",
        Path,
        None,
        "where: a bag (ROS 1: a .bag file; ROS 2: a bag folder) or a folder (default: scans, scans.bag for "
        "ROS 1, in the run folder)",
    ),
    Option(
        "mode",
        str,
        "drop",
        "drop the removed points, or keep every point and flag the removed ones (a 'dynamic' field; "
        "SemanticKITTI labels/NNNNNN.label beside KITTI scans)",
        choices=MODES,
    ),
    Option("storage", str, "auto", "the bag's storage (format = rosbag)", choices=STORAGES),
    Option("lidar_topic", str, "/points", "PointCloud2 topic of the bag written from a non-bag input"),
    Option("frame_id", str, "lidar", "frame id of the scans in a bag written from a non-bag input"),
    Option(
        "images",
        bool,
        False,
        "a bag written from a non-bag input also gets each camera's Image and CameraInfo",
    ),
    Option("poses", bool, True, "KITTI folder: write dynfilter's estimated poses as poses.txt (KITTI convention)"),
)


def validate_scans_table(values, *, source, base_dir: Path) -> dict[str, Any] | None:
    """``[output.scans]`` validated (None: no filtered scans are written)."""
    if values is None:
        return None
    if not isinstance(values, dict):
        raise ConfigError(
            f"expected a table [{SCANS_TABLE}], got {describe_value(values)}", file=source, table="output", key="scans"
        )
    scans = validate_options(SCANS_OPTIONS, values, source=source, table=SCANS_TABLE, base_dir=base_dir)
    path = scans.get("path")
    if scans["storage"] in ("sqlite3", "mcap") and path is not None and path.suffix.lower() == ".bag":
        raise ConfigError(
            f"a ROS 2 bag ({scans['storage']}) is a folder, and a path ending in .bag is read as a ROS 1 bag "
            f'(rosbags, ROS tools): name {path.name!r} without .bag, or use storage = "ros1"',
            file=source,
            table=SCANS_TABLE,
            key="path",
        )
    return scans


def check_scans_apart_from_input(scans: dict, sensor, source) -> None:
    """The filtered scans never go where the recording is read from, nor into a folder holding it:
    ``--overwrite`` would replace the recording itself (a bag, or a folder's scans). Every path of the
    sensor's table and sub-tables (a rig's LiDAR, cameras, odometry) is a recording read."""
    output = scans.get("path")
    if output is None:
        return
    output = Path(output).absolute().resolve()
    base = sensor.options.get("base_dir")  # a rig's sub-sensors' relative paths start there
    for key, path in _paths_in(sensor.options, sensor.subtables, base=Path(base) if base else Path.cwd()):
        read = path.absolute().resolve()
        if output == read or read.is_relative_to(output):
            raise ConfigError(
                f"{output} {'is' if output == read else 'holds'} the recording read by [sensor] {key} = "
                f"{str(path)!r}: the filtered scans must go elsewhere (--overwrite would replace the input)",
                file=source,
                table=SCANS_TABLE,
                key="path",
            )


def _paths_in(*tables: dict, base: Path, prefix: str = "") -> Iterator[tuple[str, Path]]:
    """``(dotted key, path)`` of every validated Path value in (nested) tables and lists, and of every
    ``path`` in a nested table not validated yet (a rig's ``[sensor.lidar]``: relative to ``base``)."""
    for table in tables:
        for key, value in table.items():
            name = f"{prefix}{key}"
            for item in value if isinstance(value, (list, tuple)) else [value]:
                if isinstance(item, Path):
                    yield name, item
                elif prefix and key == "path" and isinstance(item, str) and item.strip():
                    yield name, base / Path(item).expanduser()
                elif isinstance(item, dict):
                    yield from _paths_in(item, base=base, prefix=f"{name}.")
