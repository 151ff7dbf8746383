"""A Velodyne VLP-16 by raycasting: 16 rings from -15 to +15 degrees, 1800 columns per sweep.

The head spins clockwise seen from above at 10 Hz; column c is fired at
``(c / 1800 - 0.5) / rate`` seconds relative to the scan's timestamp (the scan's
middle, when the head looks straight ahead). With ``skew`` every column is cast
from the robot's pose at its own firing time, so a moving robot's scan is
motion-distorted as a real one is (deskewing with ``point_times`` undoes it).
People are frozen at the scan's timestamp (a 0.1 s sweep moves a walker ~0.1 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import DynamicScene, cast_dynamic, cast_static, make_rays
from .scene import StaticScene

__all__ = ["Vlp16", "LidarScan"]


@dataclass
class LidarScan:
    """One sweep in the LiDAR frame (at each point's own firing time), dropped rays removed."""

    points: np.ndarray  # N x 3 float32
    intensity: np.ndarray  # N float32
    ring: np.ndarray  # N uint16 (0 = lowest laser, -15 degrees)
    point_times: np.ndarray  # N float64, seconds relative to the scan timestamp
    instance: np.ndarray  # N int32 (0 = static)


class Vlp16:
    """The VLP-16 model: beam geometry, firing times, range limits and noise."""

    def __init__(
        self,
        columns: int = 1800,
        rate_hz: float = 10.0,
        min_range: float = 0.4,
        max_range: float = 100.0,
        noise_m: float = 0.015,
    ):
        self.elevations = np.radians(np.arange(-15.0, 15.1, 2.0))  # 16 rings
        self.columns = columns
        self.rate_hz = rate_hz
        self.min_range = min_range
        self.max_range = max_range
        self.noise_m = noise_m
        # Clockwise from behind (azimuth +pi) through left, front (0, mid-sweep) to right.
        column = np.arange(columns)
        self.azimuths = np.pi - 2 * np.pi * column / columns
        self.column_times = (column / columns - 0.5) / rate_hz
        az = np.repeat(self.azimuths, 16)
        el = np.tile(self.elevations, columns)
        self.directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1).astype(
            np.float32
        )  # column-major, like a driver's output
        self.ring = np.tile(np.arange(16, dtype=np.uint16), columns)
        self.times = np.repeat(self.column_times, 16)

    def scan(
        self,
        scene: StaticScene,
        dynamic: DynamicScene,
        column_poses: np.ndarray,
        height: float,
        rng: np.random.Generator,
    ) -> LidarScan:
        """Cast one sweep. ``column_poses`` is columns x 3 (x, y, yaw) of the LiDAR in the world."""
        poses = np.repeat(column_poses, 16, axis=0)
        cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        local = self.directions
        world = np.empty_like(local)
        world[:, 0] = cos * local[:, 0] - sin * local[:, 1]
        world[:, 1] = sin * local[:, 0] + cos * local[:, 1]
        world[:, 2] = local[:, 2]
        origins = np.stack([poses[:, 0], poses[:, 1], np.full(len(poses), height)], axis=1).astype(np.float32)
        rays = make_rays(origins, world)
        hits = cast_static(scene, rays, albedo=False)
        if not dynamic.empty:
            cast_dynamic(hits, dynamic, self._rays_near(dynamic, origins, world), rays)
        distance = hits.distance + rng.standard_normal(len(hits.distance)).astype(np.float32) * self.noise_m
        keep = np.isfinite(hits.distance) & (distance >= self.min_range) & (distance <= self.max_range)
        incidence = np.abs(np.sum(hits.normal * world, axis=1))
        intensity = 255.0 * hits.reflectivity * (0.25 + 0.75 * incidence) / (1.0 + 0.01 * hits.distance)
        return LidarScan(
            (local[keep] * distance[keep, None]).astype(np.float32),
            np.clip(intensity[keep], 0, 255).astype(np.float32),
            self.ring[keep],
            self.times[keep].astype(np.float64),
            hits.instance[keep],
        )

    @staticmethod
    def _rays_near(dynamic: DynamicScene, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Rays whose azimuth points at some dynamic object's bounding box (a cheap cull)."""
        selected = np.zeros(len(directions), dtype=bool)
        ray_az = np.arctan2(directions[:, 1], directions[:, 0])
        centre = origins.mean(axis=0)
        for lo, hi in dynamic.snapshot.bounds.values():
            corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]) - centre[:2]
            if np.any(np.linalg.norm(corners, axis=1) < 1.0):
                return np.arange(len(directions))  # an object right next to the sensor: cast everything
            az = np.arctan2(corners[:, 1], corners[:, 0])
            mid = np.arctan2(np.sin(az).mean(), np.cos(az).mean())
            half = np.max(np.abs((az - mid + np.pi) % (2 * np.pi) - np.pi)) + np.radians(3.0)
            selected |= np.abs((ray_az - mid + np.pi) % (2 * np.pi) - np.pi) <= half
        return np.flatnonzero(selected)
