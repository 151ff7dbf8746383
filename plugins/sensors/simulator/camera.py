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

from dynfilter.api import CameraIntrinsics

from .fastmath import rotate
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

    def __init__(
        self,
        name: str,
        intrinsics: CameraIntrinsics,
        T_lidar_camera: np.ndarray,
        min_range: float = 0.25,
        max_range: float = 9.0,
        depth_noise: float = 0.005,
        noise_seed: int = 0,
    ):
        self.name = name
        self.intrinsics = intrinsics
        self.T_lidar_camera = T_lidar_camera
        self.T_camera_lidar = np.linalg.inv(T_lidar_camera)
        self.min_range, self.max_range, self.depth_noise = min_range, max_range, depth_noise
        k = intrinsics
        cols, rows = np.meshgrid(np.arange(k.width), np.arange(k.height))
        # Rays through pixel centres (OpenCV: centre of pixel c is at u = c), z = 1 so that the
        # hit distance is the depth along the optical axis; kept in the LiDAR frame, so that a
        # frame only turns them by the robot's yaw.
        optical = np.stack(
            [(cols - k.cx) / k.fx, (rows - k.cy) / k.fy, np.ones_like(cols, dtype=float)], axis=-1
        ).reshape(-1, 3)
        self._ray_length = np.linalg.norm(optical, axis=1).astype(np.float32)
        rays_lidar = (optical @ T_lidar_camera[:3, :3].T).astype(np.float32)
        # Kept as three contiguous arrays: strided columns of an N x 6 buffer are slow to work on.
        self._lidar_dx, self._lidar_dy, self._lidar_dz = (np.ascontiguousarray(rays_lidar[:, i]) for i in range(3))
        self._rays = np.empty((len(optical), 6), dtype=np.float32)  # reused buffer
        noise_rng = np.random.default_rng([noise_seed, 0xCA4])
        self._grain = noise_rng.normal(0.0, 2.5, (k.height, k.width, 1)).astype(np.float32)
        # A depth-noise field twice the image; each frame takes a random window of it (cheap,
        # and as random as a fresh draw for anything that looks at one frame).
        self._depth_noise_field = noise_rng.standard_normal((2 * k.height, 2 * k.width)).astype(np.float32)

    def render(
        self,
        scene: StaticScene,
        dynamic: DynamicScene,
        T_world_lidar: np.ndarray,
        rng: np.random.Generator,
        colour: bool = True,
    ) -> CameraRender:
        """Render the view of the camera when the LiDAR is at ``T_world_lidar``."""
        k = self.intrinsics
        T_world_camera = T_world_lidar @ self.T_lidar_camera
        rotation = T_world_lidar[:3, :3]
        if abs(rotation[2, 2] - 1.0) < 1e-12:  # the robot only yaws: a 2D rotation is enough
            c, s = np.float32(rotation[0, 0]), np.float32(rotation[1, 0])
            x, y = self._lidar_dx, self._lidar_dy
            dx, dy, dz = x * c, x * s, self._lidar_dz
            dx -= s * y
            dy += c * y
        else:
            local = np.stack([self._lidar_dx, self._lidar_dy, self._lidar_dz], axis=1)
            world = rotate(local, rotation)
            dx, dy, dz = (np.ascontiguousarray(world[:, i]) for i in range(3))
        origin = T_world_camera[:3, 3]
        rays = self._rays
        rays[:, :3] = origin
        rays[:, 3], rays[:, 4], rays[:, 5] = dx, dy, dz
        hits = cast_static(scene, rays, albedo=colour, components=(origin, dx, dy, dz))
        if not dynamic.empty:
            cast_dynamic(hits, dynamic, self._pixels_near(dynamic, T_world_camera), rays)
        depth = hits.distance.reshape(k.height, k.width)
        instance = hits.instance.reshape(k.height, k.width)
        valid = (depth >= self.min_range) & (depth <= self.max_range)  # False for inf (no hit)
        measured = np.where(valid, depth, np.float32(0.0))
        # L515-like: the noise grows linearly with range (depth_noise is its std at 1 m).
        row, col = int(rng.integers(k.height)), int(rng.integers(k.width))
        noise = self._depth_noise_field[row : row + k.height, col : col + k.width]
        depth_image = measured * (np.float32(1.0) + np.float32(self.depth_noise) * noise)
        image = (
            self._shade(hits, (dx, dy, dz), instance) if colour else np.zeros((k.height, k.width, 3), dtype=np.uint8)
        )
        return CameraRender(image, depth_image, instance)

    def _pixels_near(self, dynamic: DynamicScene, T_world_camera: np.ndarray) -> np.ndarray:
        """Flat pixel indices inside the image rectangles covering the dynamic objects' projections."""
        k = self.intrinsics
        T_camera_world = np.linalg.inv(T_world_camera)
        mask = np.zeros((k.height, k.width), dtype=bool)
        for lo, hi in dynamic.snapshot.bounds.values():
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            camera = corners @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
            if np.all(camera[:, 2] <= 0.01):
                continue
            if np.any(camera[:, 2] <= 0.01):  # straddles the image plane: could be anywhere
                mask[:] = True
                break
            u = k.fx * camera[:, 0] / camera[:, 2] + k.cx
            v = k.fy * camera[:, 1] / camera[:, 2] + k.cy
            u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, k.width - 1)
            v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, k.height - 1)
            if u1 >= u0 and v1 >= v0:
                mask[v0 : v1 + 1, u0 : u1 + 1] = True
        return np.flatnonzero(mask)

    def _shade(self, hits, directions, instance: np.ndarray) -> np.ndarray:
        """Lambertian under a hemispherical light from above, a fill from the camera, fall-off."""
        k = self.intrinsics
        normal = hits.normal
        # cos of the angle between the ray and the surface, and the normal's z facing the camera
        # (winding does not matter for shading).
        dx, dy, dz = directions
        nz = np.ascontiguousarray(normal[:, 2])
        facing = normal[:, 0] * dx
        facing += normal[:, 1] * dy
        facing += nz * dz
        facing /= self._ray_length
        up = np.where(facing > 0, -nz, nz)
        light = np.abs(facing)
        light *= np.float32(0.25)
        light += np.float32(0.30) * up
        light += np.float32(0.50)
        distance = hits.distance * self._ray_length
        if not hits.all_hit:
            distance[~np.isfinite(distance)] = 0.0
        light /= np.float32(1.0) + np.float32(0.025) * distance
        rgb = hits.albedo * light[:, None]  # albedo is 0..255
        rgb = rgb.reshape(k.height, k.width, 3)
        # A dark outline where a dynamic object meets anything else.
        dynamic = instance > 0
        rows = np.flatnonzero(dynamic.any(axis=1))
        if len(rows):
            cols = np.flatnonzero(dynamic.any(axis=0))
            r0, r1 = max(rows[0] - 1, 0), min(rows[-1] + 2, k.height)
            c0, c1 = max(cols[0] - 1, 0), min(cols[-1] + 2, k.width)
            ids = instance[r0:r1, c0:c1]
            edge = np.zeros(ids.shape, dtype=bool)
            edge[1:, :] |= ids[1:, :] != ids[:-1, :]
            edge[:-1, :] |= ids[:-1, :] != ids[1:, :]
            edge[:, 1:] |= ids[:, 1:] != ids[:, :-1]
            edge[:, :-1] |= ids[:, :-1] != ids[:, 1:]
            window = rgb[r0:r1, c0:c1]
            window[edge & (ids > 0)] *= np.float32(0.45)
        rgb += self._grain
        np.clip(rgb, 0, 255, out=rgb)
        return rgb.astype(np.uint8)
