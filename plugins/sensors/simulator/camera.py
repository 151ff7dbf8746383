"""An RGB-D camera (RealSense L515-like) by raycasting: colour, depth and instance ids.

Colour is shaded Lambertian under a hemispherical light from above plus a soft
fill from the camera's side (so shapes read in the image), with the ceiling
lamps' light pools along the corridor, a darker outline around dynamic objects
(contrast against the wall, as a real person's silhouette has) and a fixed
sensor-noise pattern. Depth is metres along the optical axis with range-growing
noise, 0 outside ``min_range``..``max_range``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.types import CameraIntrinsics

from .raycast import DynamicScene, cast_dynamic, cast_static
from .scene import StaticScene

__all__ = ["RgbdCamera", "CameraRender", "optical_rotation"]


def optical_rotation(yaw: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """R_body_optical: optical axes (x right, y down, z forward) of a camera looking along
    body azimuth ``yaw`` (rad, left positive), pitched down by ``pitch`` (rad)."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


@dataclass
class CameraRender:
    """One rendered view: RGB (H x W x 3 uint8), depth (H x W float32, m), instance ids (H x W int32)."""

    image: np.ndarray
    depth: np.ndarray
    instance: np.ndarray


class RgbdCamera:
    """A pinhole RGB-D camera rigidly mounted on the robot (``T_lidar_camera``)."""

    def __init__(self, name: str, intrinsics: CameraIntrinsics, T_lidar_camera: np.ndarray,
                 min_range: float = 0.25, max_range: float = 9.0, depth_noise: float = 0.005,
                 noise_seed: int = 0):
        self.name = name
        self.intrinsics = intrinsics
        self.T_lidar_camera = T_lidar_camera
        self.T_camera_lidar = np.linalg.inv(T_lidar_camera)
        self.min_range, self.max_range, self.depth_noise = min_range, max_range, depth_noise
        k = intrinsics
        cols, rows = np.meshgrid(np.arange(k.width), np.arange(k.height))
        # Rays through pixel centres (OpenCV: centre of pixel c is at u = c), z = 1 so that the
        # hit distance is the depth along the optical axis.
        self._rays_optical = np.stack([(cols - k.cx) / k.fx, (rows - k.cy) / k.fy, np.ones_like(cols, dtype=float)],
                                      axis=-1).reshape(-1, 3).astype(np.float32)
        self._ray_length = np.linalg.norm(self._rays_optical, axis=1).astype(np.float32)
        noise = np.random.default_rng([noise_seed, 0xCA4]).normal(0.0, 2.5, (k.height, k.width, 1))
        self._grain = noise.astype(np.float32)

    def render(self, scene: StaticScene, dynamic: DynamicScene, T_world_camera: np.ndarray,
               rng: np.random.Generator, colour: bool = True) -> CameraRender:
        """Render the view from ``T_world_camera`` (4 x 4, optical frame)."""
        k = self.intrinsics
        rotation = T_world_camera[:3, :3]
        origin = T_world_camera[:3, 3].astype(np.float32)
        directions = self._rays_optical @ rotation.T.astype(np.float32)
        hits = cast_static(scene, origin, directions)
        if not dynamic.empty:
            rows = self._pixels_near(dynamic, T_world_camera)
            cast_dynamic(hits, dynamic, rows, origin, directions[rows])
        depth = hits.distance.reshape(k.height, k.width)
        instance = hits.instance.reshape(k.height, k.width)
        valid = np.isfinite(depth) & (depth >= self.min_range) & (depth <= self.max_range)
        measured = np.where(valid, depth, 0.0).astype(np.float32)
        # L515-like: the noise grows linearly with range (depth_noise is its std at 1 m).
        noise = rng.standard_normal(depth.shape, dtype=np.float32) * np.float32(self.depth_noise)
        depth_image = measured + noise * measured
        image = self._shade(hits, directions, origin, instance) if colour else \
            np.zeros((k.height, k.width, 3), dtype=np.uint8)
        return CameraRender(image, depth_image, instance.astype(np.int32))

    def _pixels_near(self, dynamic: DynamicScene, T_world_camera: np.ndarray) -> np.ndarray:
        """Flat pixel indices of the image rectangle covering every dynamic object's projection."""
        k = self.intrinsics
        T_camera_world = np.linalg.inv(T_world_camera)
        u0, v0, u1, v1 = k.width, k.height, -1, -1
        for lo, hi in dynamic.snapshot.bounds.values():
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            camera = corners @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
            if np.all(camera[:, 2] <= 0.01):
                continue
            if np.any(camera[:, 2] <= 0.01):  # straddles the image plane: could be anywhere
                u0, v0, u1, v1 = 0, 0, k.width - 1, k.height - 1
                break
            u = k.fx * camera[:, 0] / camera[:, 2] + k.cx
            v = k.fy * camera[:, 1] / camera[:, 2] + k.cy
            u0, u1 = min(u0, int(np.floor(u.min())) - 1), max(u1, int(np.ceil(u.max())) + 1)
            v0, v1 = min(v0, int(np.floor(v.min())) - 1), max(v1, int(np.ceil(v.max())) + 1)
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, k.width - 1), min(v1, k.height - 1)
        if u1 < u0 or v1 < v0:
            return np.empty(0, dtype=np.int64)
        rows, cols = np.mgrid[v0:v1 + 1, u0:u1 + 1]
        return (rows * k.width + cols).ravel()

    def _shade(self, hits, directions: np.ndarray, origin: np.ndarray, instance: np.ndarray) -> np.ndarray:
        k = self.intrinsics
        hit = np.isfinite(hits.distance)
        length = self._ray_length
        view = directions / length[:, None]
        normal = hits.normal
        # Face the normal towards the camera (winding does not matter for shading).
        facing = np.einsum("ij,ij->i", normal, view)
        up = np.where(facing > 0, -normal[:, 2], normal[:, 2])
        light = 0.42 + 0.38 * up + 0.28 * np.abs(facing)
        distance = np.where(hit, hits.distance * length, np.float32(0.0))
        # Light pools under the ceiling lamps (every 4 m), a gentle fall-off with distance.
        points_xy = origin[:2] + view[:, :2] * distance[:, None]
        pools = 0.88 + 0.12 * np.cos(2 * np.pi * (points_xy[:, 0] + points_xy[:, 1] - 2.0) / 4.0)
        light = light * pools / (1.0 + 0.025 * distance)
        rgb = hits.albedo * light[:, None]
        rgb = rgb.reshape(k.height, k.width, 3)
        # A dark outline where a dynamic object meets anything else.
        dynamic = instance > 0
        if np.any(dynamic):
            edge = np.zeros_like(dynamic)
            edge[1:, :] |= instance[1:, :] != instance[:-1, :]
            edge[:-1, :] |= instance[:-1, :] != instance[1:, :]
            edge[:, 1:] |= instance[:, 1:] != instance[:, :-1]
            edge[:, :-1] |= instance[:, :-1] != instance[:, 1:]
            rgb[edge & dynamic] *= 0.45
        image = rgb * 255.0 + self._grain
        return np.clip(image, 0, 255).astype(np.uint8)
