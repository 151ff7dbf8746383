"""What a plugin provides: a named, described factory with declared options.

A plugin module's ``dynfilter_providers`` hook returns a list of
:class:`Provider`. Options are declared once, as the fields of a frozen dataclass
made with :func:`option` (type from the annotation, default, help, range); the
provider names that class as its ``params``, and the factory is called with one
validated instance of it. The factory returns an object with the interface of its kind:

``sensor``
    :class:`RecordedSensor` (``len()`` and ``read(i)``) or :class:`LiveSensor` (``frames()``).
``detector``
    :class:`Detector` -- turns a frame's camera images into detections.
``removal``
    :class:`RemovalStrategy` -- turns detections into removed LiDAR indices.
``backend``
    :class:`Backend` -- registers filtered scans, gives poses and a map.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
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
    "option",
    "options_of",
    "Provider",
    "Sensor",
    "RecordedSensor",
    "LiveSensor",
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

_OPTION_KEY = "dynfilter.option"


@dataclass(frozen=True)
class _OptionSpec:
    """What :func:`option` records on a dataclass field; the rest comes from the field."""

    help: str
    type: Any
    choices: tuple | None
    required: bool
    must_exist: bool
    min: float | None
    max: float | None
    check: Callable[[Any], str | None] | None


def option(
    default: Any = None,
    help: str = "",
    *,
    type: Any = None,
    choices: tuple | None = None,
    required: bool = False,
    must_exist: bool = False,
    min: float | None = None,
    max: float | None = None,
    check: Callable[[Any], str | None] | None = None,
) -> Any:
    """A dataclass field that is a provider option (the one place its default, range and help live).

    The option's type is the field's annotation (``float``, ``Path | None``,
    ``list[float]``, ``Literal["a", "b"]``: a ``Literal`` gives the choices);
    ``type`` overrides it where the annotation cannot say. A list default is copied
    for every instance::

        @dataclass(frozen=True)
        class MyParams:
            voxel_size: float = option(0.25, "voxel size, m", min=0.01)
            mode: Literal["fast", "exact"] = option("fast", "what to favour")
    """
    spec = _OptionSpec(help, type, choices, required, must_exist, min, max, check)
    metadata = {_OPTION_KEY: spec}
    if isinstance(default, list | dict):
        return field(default_factory=lambda: copy_default(default), metadata=metadata)
    return field(default=default, metadata=metadata)


def copy_default(value):
    return list(value) if isinstance(value, list) else dict(value)


def options_of(params: type) -> tuple[Option, ...]:
    """The :class:`Option` of every :func:`option` field of a params dataclass, in field order."""
    if not dataclasses.is_dataclass(params):
        raise TypeError(f"{params!r} is not a dataclass; declare options with dynfilter.option() fields")
    hints = typing.get_type_hints(params)
    declared = []
    for item in dataclasses.fields(params):
        spec = item.metadata.get(_OPTION_KEY)
        if spec is None:
            continue
        if item.default is not dataclasses.MISSING:
            default = item.default
        elif item.default_factory is not dataclasses.MISSING:
            default = item.default_factory()
        else:
            default = None
        value_type, choices = _option_type(hints[item.name])
        declared.append(
            Option(
                item.name,
                spec.type or value_type,
                default,
                spec.help,
                choices=spec.choices or choices,
                required=spec.required,
                must_exist=spec.must_exist,
                min=spec.min,
                max=spec.max,
                check=spec.check,
            )
        )
    return tuple(declared)


def _option_type(annotation) -> tuple[Any, tuple | None]:
    """The option type and the choices an annotation gives (``X | None`` is ``X``)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        inner = [arg for arg in typing.get_args(annotation) if arg is not type(None)]
        if len(inner) == 1:
            return _option_type(inner[0])
    if origin is typing.Literal:
        values = typing.get_args(annotation)
        return type(values[0]), tuple(values)
    return annotation, None


@dataclass(frozen=True)
class Provider:
    """A named implementation of one kind, with its options and a one-line description.

    ``params`` is the frozen dataclass declaring the options (:func:`option` fields);
    the factory is called as ``factory(params_instance)``. A provider without options
    leaves it None and its factory is called without arguments. ``options`` is
    derived from ``params``; it is not given by hand.
    """

    kind: Kind
    name: str
    factory: Callable[..., Any]
    description: str
    params: type | None = None
    #: Sensors only: given a path, return the options that open it with this
    #: sensor (e.g. ``{"path": str(path)}``), or None when it is not this format.
    #: Used by ``dynfilter run --input PATH``.
    open_path: Callable[[Path], dict | None] | None = None
    options: tuple[Option, ...] = field(init=False, default=())

    def __post_init__(self):
        object.__setattr__(self, "options", () if self.params is None else options_of(self.params))

    def option(self, name: str) -> Option:
        for option in self.options:
            if option.name == name:
                return option
        raise KeyError(name)

    def signature_problem(self) -> str | None:
        """Why the factory cannot be called as this provider calls it, or None (checked at registration).

        As pluggy's ``_verify_hook`` checks a hookimpl's arguments against its spec,
        a factory that cannot take its params (or that requires arguments nobody
        passes) is refused when the plugin loads, not in the middle of a run.
        """
        try:
            signature = inspect.signature(self.factory)
        except (TypeError, ValueError):
            return None  # a builtin or C extension: nothing to check
        try:
            if self.params is None:
                signature.bind()
            else:
                signature.bind(object())
        except TypeError:
            expected = "no arguments" if self.params is None else f"one {self.params.__name__} instance"
            name = getattr(self.factory, "__qualname__", self.factory)
            return f"its factory {name}{signature} cannot be called with {expected}"
        return None

    def create(self, values: dict[str, Any]):
        """The provider's object, from validated option values (a dict keyed by option name)."""
        if self.params is None:
            return self.factory()
        return self.factory(self.params(**values))


@runtime_checkable
class RecordedSensor(Protocol):
    """A recording: it says how many frames it has and reads any one of them.

    ``read(i)`` returns frame ``i`` (0-based, in any order, ``Frame.index == i``) and raises
    :class:`dynfilter.errors.CorruptFrame` when that frame exists but cannot be read. The
    core (:mod:`dynfilter.frame_source`) iterates ``read(0) .. read(len - 1)`` a few frames
    ahead in a thread, skips and counts corrupt frames or stops on them (``[pipeline]
    on_corrupt_frame``), and uses ``len()`` for the progress bar and resume.

    Optional: ``static_map()`` (ground-truth static map, N x 3, map frame) for evaluation,
    ``close()``, a ``platform`` attribute: :data:`GROUND_ROBOT` for a wheeled robot on
    one floor (backends default to ``planar`` then), None or absent when unknown, and a
    ``recording_bag`` attribute: the bag (file or folder) its frames' ``Frame.source`` names,
    so that ``[output.scans]`` picks and checks its bag before the first frame (None or absent:
    the frames are not from a bag).
    """

    def __len__(self) -> int: ...

    def read(self, index: int) -> Frame: ...


@runtime_checkable
class LiveSensor(Protocol):
    """A sensor whose frames come as they come (a live LiDAR or camera, or a capture whose
    frame count is unknown until it has been decoded to its end).

    ``frames()`` yields frames in time order; in the place of a frame it could not read it
    yields (does not raise) a :class:`dynfilter.errors.CorruptFrame` with its ``index``, so
    that the core's one policy skips or stops on it. Optional attributes as for
    :class:`RecordedSensor`; ``__len__`` when the number of frames is known.
    """

    def frames(self) -> Iterator[Frame]: ...


#: What a sensor provider's factory returns.
Sensor = RecordedSensor | LiveSensor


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
