"""Per-class size priors (width x length x height, metres) that bound what removal may take.

A strategy never hard-codes a class: the detector decides which classes are
reported, and this table only says how big such an object is (``person`` about
0.8 x 0.8 x 2.0 m). Classes not in the table get the default size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

from ..errors import ConfigError

__all__ = ["ObjectSize", "ClassSizes", "parse_size"]


@dataclass(frozen=True)
class ObjectSize:
    """Extent of an object class: ``width`` and ``length`` horizontal, ``height`` vertical (metres)."""

    width: float
    length: float
    height: float

    @cached_property  # (asked for several times per detection and frame; frozen: it never changes)
    def horizontal_radius(self) -> float:
        """Half of the larger horizontal extent: the radius of a cylinder around the object's axis."""
        return 0.5 * max(self.width, self.length)


def parse_size(text: str, *, key: str = "class_sizes", table: str = "removal") -> ObjectSize:
    """Parse ``"0.8x0.8x2.0"`` (width x length x height, metres)."""
    parts = text.lower().replace(" ", "").split("x")
    try:
        values = [float(part) for part in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(value) and value > 0 for value in values):  # (NaN > 0 is False)
        raise ConfigError(
            f"size {text!r} is not WIDTHxLENGTHxHEIGHT in metres, each finite and positive (e.g. 0.8x0.8x2.0)",
            table=table,
            key=key,
        )
    return ObjectSize(*values)


class ClassSizes:
    """Looks up a class's size; class names compare case-insensitively (``Pedestrian`` = ``pedestrian``)."""

    def __init__(self, entries: list[str], default: str, *, table: str = "removal"):
        """``table``: where the entries were configured, for the errors."""
        self.default = parse_size(default, key="default_size", table=table)
        self._sizes: dict[str, ObjectSize] = {}
        for entry in entries:
            name, sep, size = entry.partition("=")
            if not sep or not name.strip():
                raise ConfigError(
                    f"entry {entry!r} is not CLASS=WIDTHxLENGTHxHEIGHT (e.g. person=0.8x0.8x2.0)",
                    table=table,
                    key="class_sizes",
                )
            self._sizes[name.strip().lower()] = parse_size(size, table=table)

    def __getitem__(self, class_name: str) -> ObjectSize:
        return self._sizes.get(class_name.lower(), self.default)
