"""Small synthetic frames for the removal tests, raycast with Open3D.

A floor, a wall behind, a person-sized box (and optionally an occluder in front
of its legs and a second person) seen by a VLP-16-like LiDAR (16 rings,
-15..+15 degrees, 0.2 degree azimuth steps) and a 640 x 480 RGB-D camera looking
forward; ground-truth instance ids for every LiDAR point and pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import open3d as o3d

from dynfilter.geometry import invert, make_transform
from dynfilter.types import CameraIntrinsics, CameraView, Detection, Frame, GroundTruth

LIDAR_HEIGHT = 0.95
#: LiDAR -> camera optical frame (x right, y down, z forward), camera 0.1 m ahead, 0.15 m below the LiDAR.
T_LIDAR_CAMERA = make_transform(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), (0.1, 0.0, -0.15))
INTRINSICS = CameraIntrinsics.from_fov(640, 480, 70.0)


@dataclass
class Thing:
    """An axis-aligned box in the LiDAR frame; ``instance`` 0 = static."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]
    instance: int = 0


@dataclass
class SceneSpec:
    people: list[tuple[float, float]] = field(default_factory=lambda: [(3.0, 0.0)])
    wall_x: float = 6.0
    side_wall_y: float | None = None
    occluder: bool = False


def _mesh(thing: Thing) -> o3d.t.geometry.TriangleMesh:
    size = np.subtract(thing.high, thing.low)
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(thing.low)
    return o3d.t.geometry.TriangleMesh.from_legacy(mesh)


def scene_things(spec: SceneSpec) -> list[Thing]:
    floor = -LIDAR_HEIGHT
    things = [
        Thing((-10, -10, floor - 0.1), (20, 10, floor)),  # floor
        Thing((spec.wall_x, -10, floor), (spec.wall_x + 0.2, 10, floor + 3.0)),
    ]  # wall behind
    if spec.side_wall_y is not None:
        things.append(Thing((-10, spec.side_wall_y, floor), (20, spec.side_wall_y + 0.2, floor + 3.0)))
    for k, (x, y) in enumerate(spec.people):
        things.append(Thing((x - 0.15, y - 0.22, floor), (x + 0.15, y + 0.22, floor + 1.75), instance=k + 1))
    if spec.occluder:  # a low box in front of the first person's legs (a car bonnet)
        x, y = spec.people[0]
        things.append(Thing((x - 1.2, y - 0.6, floor), (x - 0.9, y + 0.6, floor + 0.9)))
    return things


def _cast(things: list[Thing], origins: np.ndarray, directions: np.ndarray):
    scene = o3d.t.geometry.RaycastingScene()
    for thing in things:
        scene.add_triangles(_mesh(thing))
    instance_of_geometry = [t.instance for t in things]  # geometry ids are assigned in order
    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hits["t_hit"].numpy()
    geometry = hits["geometry_ids"].numpy().astype(np.int64)
    valid = np.isfinite(t_hit)
    ids = np.zeros(len(t_hit), dtype=np.int32)
    ids[valid] = np.asarray(instance_of_geometry)[geometry[valid]]
    return t_hit, ids, valid


def make_frame(
    spec: SceneSpec | None = None, *, index: int = 0, seed: int = 0, with_depth: bool = True, noise: float = 0.01
) -> Frame:
    """One synthetic frame (LiDAR at the origin looking along +x)."""
    spec = spec or SceneSpec()
    things = scene_things(spec)
    rng = np.random.default_rng(seed)
    elevation = np.radians(np.linspace(-15.0, 15.0, 16))
    azimuth = np.radians(np.arange(0.0, 360.0, 0.2))
    el, az = np.meshgrid(elevation, azimuth)
    directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    t_hit, ids, valid = _cast(things, np.zeros_like(directions), directions)
    ranges = t_hit[valid] + rng.normal(0.0, noise, valid.sum())
    points = (directions[valid] * ranges[:, None]).astype(np.float32)
    point_ids = ids[valid]

    T_camera_lidar = invert(T_LIDAR_CAMERA)
    k = INTRINSICS
    cols, rows = np.meshgrid(np.arange(k.width), np.arange(k.height))
    rays_camera = np.stack(
        [(cols - k.cx) / k.fx, (rows - k.cy) / k.fy, np.ones_like(cols, dtype=float)], axis=-1
    ).reshape(-1, 3)
    directions_lidar = rays_camera @ T_LIDAR_CAMERA[:3, :3].T
    norms = np.linalg.norm(directions_lidar, axis=1, keepdims=True)
    origins = np.repeat(T_LIDAR_CAMERA[:3, 3][None], len(directions_lidar), axis=0)
    t_cam, pixel_ids, pixel_valid = _cast(things, origins, directions_lidar / norms)
    depth = np.where(pixel_valid, t_cam / norms[:, 0], 0.0).reshape(k.height, k.width).astype(np.float32)
    image = np.zeros((k.height, k.width, 3), dtype=np.uint8)
    view = CameraView(
        "front", image, k, T_camera_lidar, 0.0, depth if with_depth else None, pixel_ids.reshape(k.height, k.width)
    )
    classes = {i + 1: "person" for i in range(len(spec.people))}
    return Frame(index, 0.0, points, [view], ground_truth=GroundTruth(np.eye(4), point_ids, classes))


#: The 8-person scene (two rows of four in front of a wall at 9 m) that the removal's speed and
#: reference outputs are measured on (examples/bench_pipeline.py --components, tests/data/*_reference.py).
EIGHT_PEOPLE = tuple((3.0 + 1.8 * (k // 4), -1.5 + 1.0 * (k % 4)) for k in range(8))


def eight_people_frame(**options) -> Frame:
    """The frame of :data:`EIGHT_PEOPLE` (``options``: :func:`make_frame`'s)."""
    return make_frame(SceneSpec(people=list(EIGHT_PEOPLE), wall_x=9.0), **options)


def truth_detections(frame: Frame, *, masks: bool = False, class_name: str = "person") -> list[Detection]:
    """Tight boxes (and optionally masks) of every instance in every camera."""
    detections = []
    for view in frame.cameras:
        ids = view.gt_instance_ids
        for instance in np.unique(ids[ids > 0]):
            rows, cols = np.nonzero(ids == instance)
            detections.append(
                Detection(
                    view.name,
                    class_name,
                    1.0,
                    (float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1)),
                    (ids == instance) if masks else None,
                    int(instance),
                )
            )
    return detections


def scores(frame: Frame, removed: np.ndarray) -> tuple[float, float]:
    """(recall of dynamic points, fraction of static points kept) over the whole scan."""
    ids = frame.ground_truth.point_instance_ids
    mask = np.zeros(len(ids), dtype=bool)
    mask[removed] = True
    dynamic = ids != 0
    return float(mask[dynamic].mean()), float((~mask[~dynamic]).mean())


# -- the simulated corridor, shared by the removal test modules (frames are cached per process) --------


def registry_factory(kind: str, name: str, **options):
    """Build a provider from the registry with its declared defaults and ``options`` on top."""
    from dynfilter.plugins import load_registry

    provider = load_registry().get(kind, name).provider
    defaults = {option.name: option.default for option in provider.options}
    return provider.create({**defaults, **options})


@lru_cache(maxsize=8)
def simulated_frames(preset: str, offset_ms: float = 0.0, cameras: int = 1, frames: int = 0) -> tuple:
    """The frames of a simulated-corridor run with their ground-truth detections: ((frame, detections), ...)."""
    sensor = registry_factory(
        "sensor", "simulated-corridor", preset=preset, camera_time_offset_ms=offset_ms, cameras=cameras, frames=frames
    )
    detector = registry_factory("detector", "ground-truth")
    return tuple((frame, detector.detect(frame)) for frame in sensor.frames())


def in_view_scores(frames, strategy) -> dict:
    """Run ``strategy`` over (frame, detections) pairs; the evaluation's per-point scores."""
    from dynfilter.evaluation import RemovalCounts

    counts = RemovalCounts()
    for frame, detections in frames:
        counts.add(frame, strategy.remove(frame, detections).removed)
    return counts.scores()
