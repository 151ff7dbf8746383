"""Sensors ``simulated-corridor`` (the paper's corridor experiment, §5) and ``simulated-world``
(seeded held-out worlds, :mod:`.simulator.procedural`), with ground truth.

A VLP-16 and an L515-like RGB-D camera (or a rig of four cameras) on a robot that
drives stop-and-go or continuously through an indoor corridor with people (and
optionally carts). Frames are generated lazily, seeded and deterministic: the
same options give bit-identical frames. Each frame carries the wheel odometry
(with drift) and the ground truth: the LiDAR pose in the map (the LiDAR frame of
frame 0), the instance id of every LiDAR point and of every camera pixel.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dynfilter.api import (
    GROUND_ROBOT,
    CameraIntrinsics,
    CameraView,
    Frame,
    GroundTruth,
    Provider,
    RecordedFrames,
    UserError,
    hookimpl,
    invert,
    make_transform,
    option,
    yaw_transform,
)

from .simulator.camera import RgbdCamera, optical_rotation
from .simulator.fastmath import transform
from .simulator.lidar import Vlp16
from .simulator.odometry import WheelOdometry
from .simulator.people import Actor, Cart, Person, random_appearance, snapshot
from .simulator.presets import LIDAR_HEIGHT, PRESETS, Preset
from .simulator.procedural import ProceduralPreset, procedural_preset
from .simulator.raycast import DynamicScene
from .simulator.scene import StaticScene

__all__ = [
    "SimulatedCorridor",
    "SimulatedWorld",
    "SimulatedCorridorParams",
    "SimulatedWorldParams",
    "camera_mounts",
    "PROCEDURAL",
]

#: The preset name of the seeded procedural worlds (sensor ``simulated-world``; ``seed`` picks the world).
PROCEDURAL = "procedural"
#: The largest simulated image side, pixels: beyond every real RGB-D camera (the renderer's per-pixel
#: arrays of a 200000 px square would take hundreds of GiB).
MAX_IMAGE_SIDE = 8192

#: Rig cameras: name -> (yaw of the optical axis in the LiDAR frame, mount offset in the LiDAR frame).
_RIG = {
    "front": (0.0, (0.10, 0.0, -0.18)),
    "left": (np.pi / 2, (0.0, 0.10, -0.18)),
    "back": (np.pi, (-0.10, 0.0, -0.18)),
    "right": (-np.pi / 2, (0.0, -0.10, -0.18)),
}
# A few tenths of a degree of mounting error, as a real calibration has.
_MOUNT_ERROR_DEG = {
    "front": (0.3, -0.4, 0.2),
    "left": (-0.2, 0.3, 0.4),
    "back": (0.25, 0.2, -0.3),
    "right": (-0.3, -0.25, 0.15),
}


def camera_mounts(names) -> dict[str, np.ndarray]:
    """``T_lidar_camera`` (optical frame) of each named rig camera."""
    mounts = {}
    for name in names:
        yaw, offset = _RIG[name]
        error = Rotation.from_euler("xyz", _MOUNT_ERROR_DEG[name], degrees=True).as_matrix()
        mounts[name] = make_transform(optical_rotation(yaw, pitch=0.0) @ error, offset)
    return mounts


@dataclass(frozen=True)
class SimulatedWorldParams:
    """The options both simulated sensors share (simulated-world has no preset: its seed is the world)."""

    frames: int = option(0, "number of frames (0 = the preset's or world's length)", min=0)
    cameras: int = option(
        1, "1 = front RGB-D camera only, 4 = rig front/left/back/right covering 360 deg", choices=(1, 4)
    )
    camera_time_offset_ms: float = option(
        0.0, "camera images are taken this many ms BEFORE the LiDAR scan's timestamp", min=-10_000.0, max=10_000.0
    )
    carts: int = option(0, "number of extra dynamic objects of class 'cart' pushed along the corridor", min=0)
    seed: int = option(
        0, "random seed (people's looks, noise, odometry drift; for simulated-world also the world itself)", min=0
    )
    lidar_noise_m: float = option(0.015, "LiDAR range noise std, m", min=0.0)
    depth_noise: float = option(0.005, "depth noise std at 1 m (grows linearly with range), m", min=0.0)
    odometry_drift: float = option(1.0, "scale of the wheel-odometry drift (0 = perfect odometry)", min=0.0)
    render_images: bool = option(True, "render the camera views (false: LiDAR-only frames, no cameras; fast)")
    scan_skew: bool = option(True, "cast each LiDAR column from the pose at its firing time (motion skew)")
    camera_fov_deg: float = option(
        70.0, "horizontal field of view of the single front camera, deg", min=10.0, max=170.0
    )
    rig_fov_deg: float = option(
        100.0, "horizontal field of view of each rig camera (cameras = 4), deg", min=90.0, max=170.0
    )
    image_width: int = option(640, "camera image width, pixels", min=16, max=MAX_IMAGE_SIDE)
    image_height: int = option(480, "camera image height, pixels", min=16, max=MAX_IMAGE_SIDE)
    static_map_spacing: float = option(0.03, "spacing of the ground-truth static map's samples, m", min=0.005)
    people: bool = option(True, "false: leave the people out (an empty scene; carts still come)")


@dataclass(frozen=True)
class SimulatedCorridorParams(SimulatedWorldParams):
    preset: str = option(
        "experiment-1", "scenario: the paper's experiments or a longer 10 Hz drive", choices=tuple(PRESETS)
    )


class SimulatedCorridor(RecordedFrames):
    """The simulated corridor sensor: ``read(i)`` renders frame i; ``static_map()`` is cached."""

    platform = GROUND_ROBOT  # a wheeled robot on one floor: backends default to planar

    def __init__(self, params: SimulatedCorridorParams):
        preset, frames, cameras, seed = params.preset, params.frames, params.cameras, params.seed
        if preset != PROCEDURAL and preset not in PRESETS:
            raise UserError(f"simulated-corridor: unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        if cameras not in (1, 4):
            raise UserError(f"simulated-corridor: cameras must be 1 (front) or 4 (rig), got {cameras}")
        self.preset: Preset = procedural_preset(seed) if preset == PROCEDURAL else PRESETS[preset]()
        limit = self.preset.max_frames()
        count = int(frames) if frames else self.preset.default_frames
        if limit is not None and count > limit:
            raise UserError(
                f"simulated-corridor: preset {preset!r} has {limit} frames (stop-and-go stops); "
                f"frames = {frames} asks for more"
            )
        self.frame_count = count
        self.seed = int(seed)
        self.camera_time_offset = float(params.camera_time_offset_ms) / 1000.0
        self.render_images = bool(params.render_images)
        self.scan_skew = bool(params.scan_skew)
        self.odometry_drift = float(params.odometry_drift)
        self.static_map_spacing = float(params.static_map_spacing)
        if isinstance(self.preset, ProceduralPreset):  # its own scene (glass rooms, hall pillars) and glass
            self.scene = self.preset.scene()
            self.lidar = self.preset.lidar(float(params.lidar_noise_m))
        else:
            self.scene = StaticScene(self.preset.layout())
            self.lidar = Vlp16(noise_m=float(params.lidar_noise_m))
        self.lidar_height = LIDAR_HEIGHT
        names = ["front"] if cameras == 1 else ["front", "left", "back", "right"]
        fov = params.camera_fov_deg if cameras == 1 else params.rig_fov_deg
        intrinsics = CameraIntrinsics.from_fov(int(params.image_width), int(params.image_height), float(fov))
        self.cameras = [
            RgbdCamera(name, intrinsics, T, depth_noise=float(params.depth_noise), noise_seed=self.seed + i)
            for i, (name, T) in enumerate(camera_mounts(names).items())
        ]
        rng = np.random.default_rng([self.seed, 0xA11])
        self.actors: list[Actor] = []
        for spec in self.preset.people if params.people else ():
            self.actors.append(
                Person(len(self.actors) + 1, random_appearance(rng), path=spec.path, pose=spec.pose or (0.0, 0.0, 0.0))
            )
        for path in self.preset.cart_paths(int(params.carts)):
            self.actors.append(Cart(len(self.actors) + 1, path=path))
        self.instance_classes = {actor.instance_id: actor.class_name for actor in self.actors}
        self._T_map_world = invert(self._world_lidar(self.preset.frame_time(0)))
        self._static_map: np.ndarray | None = None
        self._odometry: WheelOdometry | None = None  # integrated up to frame _odometry_index
        self._odometry_index = 0

    def __len__(self) -> int:
        return self.frame_count

    def _world_lidar(self, time: float) -> np.ndarray:
        x, y, yaw = self.preset.robot.pose(time)[0]
        return yaw_transform(x, y, yaw, self.lidar_height)

    def pose_at(self, time: float) -> np.ndarray:
        """Ground-truth ``T_map_lidar`` at any time."""
        return self._T_map_world @ self._world_lidar(time)

    def static_map(self) -> np.ndarray:
        """The static scene's surfaces seen from the corridor, every ~3 cm, N x 3 float32 (map frame)."""
        if self._static_map is None:
            world = self.scene.sample_surfaces(self.static_map_spacing)
            self._static_map = transform(self._T_map_world, world)
        return self._static_map

    def read(self, index: int) -> Frame:
        """Frame ``index``, rendered now. Read in order, the odometry integrates on from the previous
        frame; read backwards, it integrates again from frame 0 (the same result: a fixed time grid)."""
        if not 0 <= index < self.frame_count:
            raise IndexError(f"frame {index} out of range (the sensor has {self.frame_count} frames)")
        if self._odometry is None or index < self._odometry_index:
            self._odometry = WheelOdometry(self.preset.robot, self.preset.frame_time(0), self.seed, self.odometry_drift)
        self._odometry_index = index
        time = self.preset.frame_time(index)
        return self._frame(index, time, self._odometry.advance(time))

    def _frame(self, index: int, time: float, odometry: np.ndarray) -> Frame:
        rng = np.random.default_rng([self.seed, index, 0x5CA])
        lidar_dynamic = DynamicScene(snapshot(self.actors, time))
        if self.scan_skew:
            column_poses = self.preset.robot.pose(time + self.lidar.column_times)
        else:
            column_poses = np.repeat(self.preset.robot.pose(time), self.lidar.columns, axis=0)
        scan = self.lidar.scan(self.scene, lidar_dynamic, column_poses, self.lidar_height, rng)
        views = []
        camera_time = time - self.camera_time_offset
        camera_dynamic = (
            lidar_dynamic
            if camera_time == time or not self.render_images
            else DynamicScene(snapshot(self.actors, camera_time))
        )
        T_world_lidar_camera_time = self._world_lidar(camera_time)
        for camera in self.cameras if self.render_images else ():
            render = camera.render(self.scene, camera_dynamic, T_world_lidar_camera_time, rng)
            views.append(
                CameraView(
                    camera.name,
                    render.image,
                    camera.intrinsics,
                    camera.T_camera_lidar.copy(),
                    camera_time,
                    depth=render.depth,
                    gt_instance_ids=render.instance,
                )
            )
        truth = GroundTruth(
            pose=self.pose_at(time),
            point_instance_ids=scan.instance.astype(np.int32),
            instance_classes=dict(self.instance_classes),
        )
        return Frame(
            index=index,
            timestamp=float(time),
            points=scan.points,
            cameras=views,
            intensity=scan.intensity,
            ring=scan.ring,
            point_times=scan.point_times,
            odometry=odometry,
            ground_truth=truth,
        )


class SimulatedWorld(SimulatedCorridor):
    """A held-out procedural world (``seed`` picks the layout, people, robot and noise)."""

    def __init__(self, params: SimulatedWorldParams):
        super().__init__(SimulatedCorridorParams(**dataclasses.asdict(params), preset=PROCEDURAL))
        self.world = self.preset.spec


@hookimpl
def dynfilter_providers():
    """The sensor ``simulated-corridor``: its factory, description and options."""
    return [
        Provider(
            "sensor",
            "simulated-corridor",
            SimulatedCorridor,
            "simulated corridor (paper §5): VLP-16 + RGB-D camera(s), people, odometry, ground truth",
            SimulatedCorridorParams,
        ),
        Provider(
            "sensor",
            "simulated-world",
            SimulatedWorld,
            "seeded held-out indoor world (corridors, junctions, hall, glass): VLP-16 + RGB-D, "
            "people, odometry, ground truth",
            SimulatedWorldParams,
        ),
    ]
