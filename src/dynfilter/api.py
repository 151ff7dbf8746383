"""Everything a dynfilter plugin needs, in one module: import from here, nowhere else in ``dynfilter``.

A plugin is a module registered under the ``dynfilter`` entry-point group that
implements hooks (:mod:`dynfilter.hookspecs`) with :data:`hookimpl`. The shortest
complete plugin, a detector::

    from dataclasses import dataclass
    from dynfilter.api import Detection, Frame, Provider, hookimpl, option

    @dataclass(frozen=True)
    class BlobParams:
        min_pixels: int = option(80, "least blob area, pixels", min=1)

    class BlobDetector:
        def __init__(self, params: BlobParams):
            self.params = params

        def detect(self, frame: Frame) -> list[Detection]:
            ...

    @hookimpl
    def dynfilter_providers():
        return [Provider("detector", "blob", BlobDetector, "blobs of one colour", BlobParams)]

and in its ``pyproject.toml``: ``[project.entry-points.dynfilter] blob = "my_package.blob"``.
``examples/third_party_plugin`` is a complete one.

Conventions (written once, here and in :mod:`dynfilter.geometry`)
    * LiDAR frame: x forward, y left, z up. Camera optical frame: x right, y down, z forward.
    * ``T_a_b`` is a 4 x 4 float64 rigid transform mapping points from frame b to frame a;
      a pose ``T_map_lidar`` maps LiDAR points into the map.
    * Points are N x 3 float32 metres; per-point arrays (intensity, ring, times, ids) have
      N rows in the same order. Removed points are always indices (int64, sorted, unique)
      into the frame's full input scan.
    * Times are seconds on the recording's clock; ``Frame.point_times`` are relative to
      ``Frame.timestamp``.

What is here
    Hooks and options
        :data:`hookimpl`; :class:`Provider` (kind, name, factory, description, params);
        :func:`option` (one option as a dataclass field: default, help, range, choices);
        :func:`options_of` (the :class:`Option` list a params class declares);
        :func:`build_provider` (build another installed provider, e.g. a rig's sensors);
        :func:`load_registry` (the installed providers, to look one up).
    The provider interfaces
        :class:`Sensor` (a :class:`RecordedSensor`: ``len()`` and ``read(i)``, or a
        :class:`LiveSensor`: ``frames()``), :class:`Detector`, :class:`RemovalStrategy`,
        :class:`Backend`; :data:`GROUND_ROBOT` (a sensor's ``platform``);
        :class:`RecordedFrames` (gives a recorded sensor a ``frames()`` through the core's
        policy), :func:`frame_reader` (decorates ``read(i)``: an InputError becomes that frame's
        CorruptFrame), :class:`FrameSource`, :func:`is_recorded`, :func:`sensor_items` (for sensors
        that compose others, as the rig does).
    Data
        :class:`Frame`, :class:`CameraView`, :class:`CameraIntrinsics`, :class:`GroundTruth`,
        :class:`ScanSource`, :class:`Detection`, :class:`RemovalResult`, :class:`Rejection`,
        :class:`RegistrationReport`, :class:`FrameResult`, :class:`RunContext`,
        :data:`STATIC_ID`. Each class documents every field's shape, dtype, frame and units.
    Errors
        :class:`UserError` (something the user can fix), :class:`ConfigError` (names file,
        table, key), :class:`InputError` (a recording that cannot be used),
        :class:`CorruptFrame` (one frame of a recording cannot be read: the core skips or
        stops, ``[pipeline] on_corrupt_frame``), :class:`PluginError` (a plugin returned
        garbage), :func:`did_you_mean`; :func:`read_text` and :func:`read_text_lines` (an input's
        text file, InputError naming it when it is not text), :func:`present_file` and
        :func:`present_folder` (an optional input path: None when absent, InputError when something
        unusable is at its name), :func:`readable_file` (a file checked before it is opened: a FIFO
        would block); :func:`validate_options` (check a sub-table against
        declared options, as the config does), :data:`MOVED_SENSOR_KEY`.
    Geometry and point clouds
        :func:`as_points`, :func:`as_transform`, :func:`invert`, :func:`make_transform`,
        :func:`yaw_transform`, :func:`transform_points`, :func:`rigid_transform`,
        :func:`native_points` (arrays as a C++ library wants them), :func:`rotation_angle_deg`,
        :data:`RIGID_TOLERANCE`, :data:`T_LIDAR_CAMERA_AXES` (optical axes to LiDAR axes);
        :func:`project_points`, :func:`depth_to_points`;
        :class:`VoxelMap`, :func:`voxel_downsample_indices`;
        :func:`load_open3d` and ``o3d`` (Open3D, imported on first use);
        :data:`PLY_TYPE_BYTES` (PLY property sizes); :func:`handed_over` (a worker thread's
        queue, read in order up to its end marker, its exceptions raised); :func:`cluster_scan` and
        :class:`ClusterParams` (a scan's object-sized LiDAR clusters above the floor, as the
        removal stage finds them: what a LiDAR-guided detector proposes crops from).
    Driving the engine yourself
        :class:`Engine` and :class:`EngineState` (``step(frame, state) -> FrameResult``).
"""

from __future__ import annotations

from .config import build_provider
from .config_tables import MOVED_SENSOR_KEY, MOVED_SENSOR_MESSAGE
from .engine import Engine, EngineState, UnusableFrame
from .errors import ConfigError, CorruptFrame, InputError, PluginError, UserError, did_you_mean
from .frame_source import FrameSource, RecordedFrames, frame_reader, is_recorded, sensor_items
from .geometry import (
    RIGID_TOLERANCE,
    T_LIDAR_CAMERA_AXES,
    as_points,
    as_transform,
    invert,
    make_transform,
    native_points,
    rigid_transform,
    rotation_angle_deg,
    transform_points,
    yaw_transform,
)
from .hookspecs import hookimpl
from .open3d_loader import load_open3d, o3d
from .option_values import validate_options
from .outputs import PLY_TYPE_BYTES
from .overlap import handed_over
from .plugins import load_registry
from .pointcloud import VoxelMap, voxel_downsample_indices
from .projection import depth_to_points, project_points
from .providers import (
    GROUND_ROBOT,
    Backend,
    Detector,
    LiveSensor,
    Option,
    Provider,
    RecordedSensor,
    RemovalStrategy,
    Sensor,
    option,
    options_of,
)
from .removal.lidar_clusters import ClusterParams, cluster_scan
from .text_files import present_file, present_folder, read_text, read_text_lines, readable_file
from .types import (
    STATIC_ID,
    CameraIntrinsics,
    CameraView,
    Detection,
    Frame,
    FrameResult,
    GroundTruth,
    RegistrationReport,
    Rejection,
    RemovalResult,
    RunContext,
    ScanSource,
)

__all__ = [
    # hooks and options
    "hookimpl",
    "Provider",
    "Option",
    "option",
    "options_of",
    "build_provider",
    "load_registry",
    # provider interfaces
    "Sensor",
    "RecordedSensor",
    "LiveSensor",
    "RecordedFrames",
    "frame_reader",
    "FrameSource",
    "is_recorded",
    "sensor_items",
    "Detector",
    "RemovalStrategy",
    "Backend",
    "GROUND_ROBOT",
    # data
    "Frame",
    "CameraView",
    "CameraIntrinsics",
    "GroundTruth",
    "ScanSource",
    "Detection",
    "RemovalResult",
    "Rejection",
    "RegistrationReport",
    "FrameResult",
    "RunContext",
    "STATIC_ID",
    # errors
    "UserError",
    "ConfigError",
    "InputError",
    "CorruptFrame",
    "PluginError",
    "did_you_mean",
    "read_text",
    "read_text_lines",
    "present_file",
    "present_folder",
    "readable_file",
    "validate_options",
    "MOVED_SENSOR_KEY",
    "MOVED_SENSOR_MESSAGE",
    # geometry and point clouds
    "as_points",
    "as_transform",
    "invert",
    "make_transform",
    "yaw_transform",
    "transform_points",
    "rigid_transform",
    "native_points",
    "rotation_angle_deg",
    "RIGID_TOLERANCE",
    "T_LIDAR_CAMERA_AXES",
    "project_points",
    "depth_to_points",
    "VoxelMap",
    "voxel_downsample_indices",
    "load_open3d",
    "o3d",
    "PLY_TYPE_BYTES",
    "handed_over",
    "ClusterParams",
    "cluster_scan",
    # the engine
    "Engine",
    "EngineState",
    "UnusableFrame",
]
