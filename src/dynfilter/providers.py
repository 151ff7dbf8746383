"""What a plugin provides: a named, described factory with declared options.

A plugin module's ``dynfilter_providers`` hook returns a list of
:class:`Provider`. The factory is called with the validated options as keyword
arguments and returns an object with the interface of its kind:

``sensor``
    :class:`Sensor` -- yields :class:`~dynfilter.types.Frame` objects.
``detector``
    :class:`Detector` -- turns a frame's camera images into detections.
``removal``
    :class:`RemovalStrategy` -- turns detections into removed LiDAR indices.
``backend``
    :class:`Backend` -- registers filtered scans, gives poses and a map.
"""

from __future__ import annotations

import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from .types import Detection, Frame, RemovalResult

__all__ = [
    "KINDS",
    "Option",
    "Provider",
    "Sensor",
    "Detector",
    "RemovalStrategy",
    "Backend",
    "GROUND_ROBOT",
]

#: A sensor's ``platform`` when it is carried by a wheeled robot on one floor with the
#: LiDAR mounted level: backends then constrain scan matching to x, y and yaw by default
#: (their ``planar = "auto"``, see :func:`dynfilter.config.resolve_planar`).
GROUND_ROBOT = "ground-robot"

Kind = Literal["sensor", "detector", "removal", "backend"]
KINDS: tuple[str, ...] = typing.get_args(Kind)


@dataclass(frozen=True)
class Option:
    """One declared option of a provider.

    ``type`` is one of ``bool, int, float, str, Path`` or ``list[...]`` of them.
    A ``Path`` option is resolved relative to the config file's folder; with
    ``must_exist`` the validator checks it. ``default=None`` with
    ``required=True`` makes the option mandatory. ``choices`` restricts values.
    ``check``, for what the other fields cannot say, is called with the validated
    value and returns None when it is fine, else what was expected ("expected ...");
    the config error then names the file, the table and the key.
    """

    name: str
    type: Any
    default: Any
    help: str
    choices: tuple | None = None
    required: bool = False
    must_exist: bool = False
    min: float | None = None
    max: float | None = None
    check: Callable[[Any], str | None] | None = None

    @property
    def type_name(self) -> str:
        if typing.get_origin(self.type) is list:
            (inner,) = typing.get_args(self.type)
            return f"list of {_TYPE_NAMES.get(inner, inner.__name__)}"
        return _TYPE_NAMES.get(self.type, getattr(self.type, "__name__", str(self.type)))


_TYPE_NAMES = {bool: "boolean", int: "integer", float: "number", str: "string", Path: "path"}


@dataclass(frozen=True)
class Provider:
    """A named implementation of one kind, with its options and a one-line description."""

    kind: Kind
    name: str
    factory: Callable[..., Any]
    description: str
    options: tuple[Option, ...] = field(default_factory=tuple)
    #: Sensors only: given a path, return the options that open it with this
    #: sensor (e.g. ``{"path": str(path)}``), or None when it is not this format.
    #: Used by ``dynfilter run --input PATH``.
    open_path: Callable[[Path], dict | None] | None = None

    def option(self, name: str) -> Option:
        for option in self.options:
            if option.name == name:
                return option
        raise KeyError(name)


@runtime_checkable
class Sensor(Protocol):
    """Yields frames in time order.

    Optional: ``__len__`` (frames, for the progress bar and resume), ``static_map()``
    (ground-truth static map, N x 3, map frame) for evaluation, ``close()``, and a
    ``platform`` attribute: :data:`GROUND_ROBOT` for a wheeled robot on one floor
    (backends default to ``planar`` then), None or absent when unknown.
    """

    def frames(self) -> Iterator[Frame]: ...


@runtime_checkable
class Detector(Protocol):
    """Finds objects in a frame's camera images (every camera of the frame)."""

    def detect(self, frame: Frame) -> list[Detection]: ...


@runtime_checkable
class RemovalStrategy(Protocol):
    """Decides which of the frame's LiDAR points belong to the detected objects."""

    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult: ...


@runtime_checkable
class Backend(Protocol):
    """Point-cloud odometry or SLAM on filtered scans.

    ``register`` takes the kept points of one scan (N x 3 float32, LiDAR frame),
    optional per-point times (seconds relative to the scan's timestamp) and an
    optional motion prior ``T_prev_curr`` (the motion of the LiDAR since the
    previous scan, from wheel odometry), and returns the LiDAR pose ``T_map_lidar``.
    ``map_points`` returns the map built so far (M x 3 float32, map frame).
    """

    def register(
        self, points: np.ndarray, *, point_times: np.ndarray | None = None, motion_prior: np.ndarray | None = None
    ) -> np.ndarray: ...

    def map_points(self) -> np.ndarray: ...
