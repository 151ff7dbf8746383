"""Synthetic LiDAR sequences for the backend tests: a small corridor, raycast with Open3D.

The corridor runs along +x with doors, pillars and boxes at irregular places so
that registration is well constrained along the corridor too. Scans are cast from
a VLP-16-like sensor (16 rings, -15..+15 degrees, 0.4 degree azimuth steps) with
range noise; the sequence's ground-truth poses and a wheel odometry with scale and
yaw errors come with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import open3d as o3d

from dynfilter.geometry import invert, yaw_transform

LIDAR_HEIGHT = 0.6  # m above the floor


def _box(x0, y0, z0, x1, y1, z1) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    mesh.translate((x0, y0, z0))
    return mesh


@lru_cache(maxsize=1)
def corridor_mesh() -> o3d.geometry.TriangleMesh:
    """A 30 m corridor, 2.4 m wide, 2.6 m high, with features on both walls (map frame: z=0 is the LiDAR height)."""
    half, height, wall = 1.2, 2.6, 0.2
    z0 = -LIDAR_HEIGHT
    parts = [
        _box(-3, -half - wall, z0 - wall, 30, half + wall, z0),  # floor
        _box(-3, -half - wall, z0 + height, 30, half + wall, z0 + height + wall),  # ceiling
        _box(-3, -half - wall, z0, -2.8, half + wall, z0 + height),  # back wall
        _box(29.8, -half - wall, z0, 30, half + wall, z0 + height),  # end wall
    ]
    # Side walls broken by door recesses (0.9 m wide, 0.3 m deep) at irregular places.
    for side, doors in ((+1, (2.1, 7.4, 11.0, 18.3, 24.6)), (-1, (4.2, 9.7, 15.1, 21.0, 26.9))):
        edges = [-3.0]
        for door in doors:
            edges += [door, door + 0.9]
        edges.append(30.0)
        y_in, y_out = (half, half + wall) if side > 0 else (-half - wall, -half)
        for start, end in zip(edges[0::2], edges[1::2]):
            parts.append(_box(start, y_in, z0, end, y_out, z0 + height))
        for door in doors:  # the recess' back
            y_back = (half + 0.3, half + 0.3 + wall) if side > 0 else (-half - 0.3 - wall, -half - 0.3)
            parts.append(_box(door, y_back[0], z0, door + 0.9, y_back[1], z0 + height))
            # door jambs close the recess
            parts.append(_box(door - 0.05, min(y_in, y_back[0]), z0, door, max(y_out, y_back[1]), z0 + height))
            parts.append(_box(door + 0.9, min(y_in, y_back[0]), z0, door + 0.95, max(y_out, y_back[1]), z0 + height))
    # Pillars and boxes standing in the corridor.
    for x, y, sx, sy, sz in (
        (3.3, 0.9, 0.3, 0.3, 2.6),
        (8.6, -0.95, 0.25, 0.25, 2.6),
        (13.2, 0.8, 0.6, 0.4, 0.8),
        (16.7, -0.9, 0.3, 0.3, 2.6),
        (20.4, 0.7, 0.5, 0.5, 1.1),
        (25.5, -0.8, 0.4, 0.4, 0.6),
    ):
        parts.append(_box(x, y - sy / 2, z0, x + sx, y + sy / 2, z0 + sz))
    # Clutter against the walls (cabinets, bins, radiators) and beams across the
    # ceiling: the edges that fix the position along the corridor.
    rng = np.random.default_rng(7)
    x = -2.0
    while x < 28.5:
        side = rng.choice([-1.0, 1.0])
        depth, length, tall = rng.uniform(0.15, 0.45), rng.uniform(0.2, 0.8), rng.uniform(0.3, 1.9)
        y_wall = side * half
        parts.append(
            _box(x, min(y_wall, y_wall - side * depth), z0, x + length, max(y_wall, y_wall - side * depth), z0 + tall)
        )
        x += rng.uniform(0.6, 1.6)
    for beam in (1.5, 4.8, 7.1, 10.9, 13.4, 17.2, 19.5, 23.3, 26.1):
        parts.append(_box(beam, -half, z0 + height - 0.35, beam + 0.25, half, z0 + height))
    mesh = o3d.geometry.TriangleMesh()
    for part in parts:
        mesh += part
    return mesh


@lru_cache(maxsize=1)
def _scene() -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(corridor_mesh()))
    return scene


def vlp16_directions(azimuth_step_deg: float = 0.4) -> np.ndarray:
    """Unit ray directions of a VLP-16 (LiDAR frame), ring-major."""
    elevation = np.radians(np.arange(-15.0, 15.1, 2.0))
    azimuth = np.radians(np.arange(0.0, 360.0, azimuth_step_deg))
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)


def raycast_scan(
    T_map_lidar: np.ndarray, rng: np.random.Generator | None = None, range_noise: float = 0.005, max_range: float = 60.0
) -> np.ndarray:
    """A VLP-16 scan (LiDAR frame, N x 3 float32) of the corridor from pose ``T_map_lidar``."""
    directions = vlp16_directions()
    world = directions @ T_map_lidar[:3, :3].T
    origins = np.broadcast_to(T_map_lidar[:3, 3], world.shape)
    rays = o3d.core.Tensor(np.hstack([origins, world]).astype(np.float32))
    t_hit = _scene().cast_rays(rays)["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t_hit) & (t_hit < max_range) & (t_hit > 0.3)
    ranges = t_hit[hit]
    if rng is not None and range_noise > 0:
        ranges = ranges + rng.normal(0.0, range_noise, len(ranges))
    return (directions[hit] * ranges[:, None]).astype(np.float32)


def raycast_skewed_scan(
    T_world_mid: np.ndarray,
    T_prev_curr: np.ndarray,
    rng: np.random.Generator,
    sweep: float = 0.1,
    range_noise: float = 0.005,
) -> tuple[np.ndarray, np.ndarray]:
    """A scan with motion skew: each column is cast from the pose at its firing time.

    The sweep turns clockwise from behind (azimuth +180 deg, t = -sweep/2) through the left and
    the front (t = 0, the scan's timestamp, pose ``T_world_mid``) to the right (t -> +sweep/2). The motion
    during the sweep is ``T_prev_curr`` spread uniformly (planar: yaw and translation).
    Returns points (each in the LiDAR frame at its own time) and their times.
    """
    directions = vlp16_directions()
    azimuth = np.arctan2(directions[:, 1], directions[:, 0])
    times = np.mod(np.pi - azimuth, 2 * np.pi) / (2 * np.pi) * sweep - sweep / 2
    fraction = times / sweep
    yaw = np.arctan2(T_prev_curr[1, 0], T_prev_curr[0, 0]) * fraction
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((len(yaw), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    offsets = T_prev_curr[:3, 3][None, :] * fraction[:, None]
    # Pose of each ray: T_world_mid @ [rot, offset].
    world_rot = np.einsum("ij,njk->nik", T_world_mid[:3, :3], rot)
    origins = offsets @ T_world_mid[:3, :3].T + T_world_mid[:3, 3]
    world_dirs = np.einsum("nij,nj->ni", world_rot, directions)
    rays = o3d.core.Tensor(np.hstack([origins, world_dirs]).astype(np.float32))
    t_hit = _scene().cast_rays(rays)["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t_hit) & (t_hit > 0.3) & (t_hit < 60.0)
    ranges = t_hit[hit] + rng.normal(0.0, range_noise, hit.sum())
    return (directions[hit] * ranges[:, None]).astype(np.float32), times[hit]


@lru_cache(maxsize=2)
def skewed_sequence(n_frames: int = 30, seed: int = 0) -> tuple[Sequence, list[np.ndarray]]:
    """:func:`corridor_sequence`'s trajectory scanned with motion skew; also returns the point times.

    The robot starts from standstill: the first scan has no skew (nothing could deskew it).
    """
    rng = np.random.default_rng(seed)
    poses, world = corridor_trajectory(n_frames, 0.08)
    true_deltas = [np.eye(4)] + [invert(poses[k - 1]) @ poses[k] for k in range(1, n_frames)]
    scans, times = [], []
    for k in range(n_frames):
        points, point_times = raycast_skewed_scan(world[k], true_deltas[k], rng)
        scans.append(points)
        times.append(point_times)
    return Sequence(scans, poses, true_deltas, true_deltas), times


def surface_cloud(n_points: int, seed: int) -> np.ndarray:
    """Points sampled uniformly on the corridor's surfaces (map frame)."""
    o3d.utility.random.seed(seed)
    pcd = corridor_mesh().sample_points_uniformly(n_points)
    return np.asarray(pcd.points, dtype=np.float32)


@dataclass
class Sequence:
    scans: list[np.ndarray]
    poses: list[np.ndarray]  # ground truth T_map_lidar, first = identity
    odometry_deltas: list[np.ndarray]  # noisy T_prev_curr; deltas[0] = identity (no previous scan)
    true_deltas: list[np.ndarray]


def corridor_trajectory(
    n_frames: int, step: float = 0.08, start_x: float = 1.0, out_and_back: bool = False
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A robot driving down the corridor with a gentle weave (and back again, reversing, with
    ``out_and_back``); returns (poses in the map = first LiDAR pose, poses in the mesh's frame)."""
    world = []
    half = n_frames // 2
    for k in range(n_frames):
        travelled = k if not out_and_back or k < half else 2 * half - k
        x = start_x + step * travelled
        y = 0.15 * np.sin(0.35 * k)
        yaw = 0.12 * np.cos(0.35 * k)
        world.append(yaw_transform(x, y, yaw))
    first = invert(world[0])
    return [first @ pose for pose in world], world


@lru_cache(maxsize=4)
def corridor_sequence(
    n_frames: int = 30,
    seed: int = 0,
    step: float = 0.08,
    odometry_scale: float = 1.04,
    odometry_yaw_bias_deg: float = 0.4,
    out_and_back: bool = False,
) -> Sequence:
    """Raycast scans along :func:`corridor_trajectory` with a biased wheel odometry."""
    rng = np.random.default_rng(seed)
    poses, world = corridor_trajectory(n_frames, step, out_and_back=out_and_back)
    scans = [raycast_scan(pose_w, rng) for pose_w in world]
    true_deltas = [np.eye(4)] + [invert(poses[k - 1]) @ poses[k] for k in range(1, n_frames)]
    odometry = [np.eye(4)]
    for delta in true_deltas[1:]:
        yaw = np.arctan2(delta[1, 0], delta[0, 0]) + np.radians(odometry_yaw_bias_deg)
        odometry.append(yaw_transform(delta[0, 3] * odometry_scale, delta[1, 3] * odometry_scale, yaw))
    return Sequence(scans, poses, odometry, true_deltas)


def run_backend(backend, sequence: Sequence, use_prior: bool = True) -> list[np.ndarray]:
    """Feed a sequence to a backend; returns its poses."""
    estimated = []
    for k, scan in enumerate(sequence.scans):
        prior = sequence.odometry_deltas[k] if (use_prior and k > 0) else None
        estimated.append(backend.register(scan, motion_prior=prior))
    return estimated


def ate_rmse(estimated: list[np.ndarray], truth: list[np.ndarray]) -> float:
    """Translation RMSE between two pose lists expressed in the same map frame (no alignment)."""
    error = np.array([e[:3, 3] - t[:3, 3] for e, t in zip(estimated, truth)])
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def map_error(map_points: np.ndarray, truth_cloud: np.ndarray) -> float:
    """Mean distance of map points to the nearest point of a dense ground-truth cloud (same frame)."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(truth_cloud).query(map_points, k=1)
    return float(np.mean(distance))


def make_backend(name: str, **options):
    """Build a backend through the plugin registry, defaults filled like the pipeline does."""
    from dynfilter.plugins import load_registry

    entry = load_registry().get("backend", name)
    defaults = {option.name: option.default for option in entry.provider.options}
    return entry.provider.create({**defaults, **options})


@dataclass
class SimFrame:
    points: np.ndarray
    point_times: np.ndarray | None
    odometry: np.ndarray | None
    pose: np.ndarray
    instance_ids: np.ndarray | None


@lru_cache(maxsize=8)
def simulated_frames(preset: str = "continuous", frames: int = 30, seed: int = 0) -> list[SimFrame] | None:
    """Frames of the ``simulated-corridor`` sensor (no images), cached for the session; None if unavailable."""
    sensor = simulator(preset, frames, seed=seed, render_images=False)
    if sensor is None:
        return None
    return [
        SimFrame(f.points, f.point_times, f.odometry, f.ground_truth.pose, f.ground_truth.point_instance_ids)
        for f in sensor.frames()
    ]


def run_backend_on_sim(backend, frames: list[SimFrame], without_people: bool = False) -> list[np.ndarray]:
    """Feed simulated frames (all points, point times, odometry delta) to a backend; returns its poses.

    ``without_people`` drops every point the simulator labels as a person (perfect removal)."""
    estimated = []
    for k, frame in enumerate(frames):
        prior = invert(frames[k - 1].odometry) @ frame.odometry if k else None
        points, times = frame.points, frame.point_times
        if without_people:
            kept = frame.instance_ids == 0
            points, times = points[kept], (None if times is None else times[kept])
        estimated.append(backend.register(points, point_times=times, motion_prior=prior))
    return estimated


def simulator(preset: str, frames: int, **options):
    """The ``simulated-corridor`` sensor when it is installed and working, else None."""
    try:
        from dynfilter.plugins import load_registry

        entry = load_registry().get("sensor", "simulated-corridor")
        defaults = {option.name: option.default for option in entry.provider.options}
        return entry.provider.factory(**{**defaults, "preset": preset, "frames": frames, **options})
    except Exception:  # not written yet, or not importable: the caller skips
        return None


def kiss_icp_own_poses(scans, point_times=None, max_range: float = 100.0) -> list[np.ndarray]:
    """KISS-ICP's own API on the scans: ``kiss_icp.kiss_icp.KissICP`` with ``KISSConfig`` defaults
    (voxel size max_range / 100, as its own pipeline sets it), constant-velocity prediction."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()
    config.data.max_range = max_range
    config.mapping.voxel_size = max_range / 100.0
    odometry = KissICP(config)
    poses = []
    for k, scan in enumerate(scans):
        times = np.empty(0) if point_times is None else np.ascontiguousarray(point_times[k], dtype=np.float64)
        odometry.register_frame(np.ascontiguousarray(scan, dtype=np.float64), times)
        poses.append(odometry.last_pose.copy())
    return poses


@lru_cache(maxsize=2)
def held_out_world_frames(seed: int, frames: int) -> list[SimFrame] | None:
    """LiDAR frames of the procedural world ``seed`` (sensor ``simulated-world``); None if unavailable.
    Tests use tuning seeds (0-11) only: the report seeds (12-23) are not looked at while tuning."""
    try:
        from dynfilter.config import build_provider

        sensor = build_provider("sensor", "simulated-world", seed=seed, frames=frames, render_images=False)
    except Exception:  # the generator is not installed
        return None
    return [
        SimFrame(f.points, f.point_times, f.odometry, f.ground_truth.pose, f.ground_truth.point_instance_ids)
        for f in sensor.frames()
    ]
