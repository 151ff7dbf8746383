"""Backend ``point-to-plane``: Open3D point-to-plane ICP, scan to scan (example third-party plugin)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from dynfilter.api import Provider, VoxelMap, hookimpl, option, transform_points


@dataclass(frozen=True)
class PointToPlaneParams:
    voxel_size: float = option(0.1, "voxel size of the scans before ICP, m", min=0.01)
    max_correspondence_distance: float = option(0.5, "pairs farther apart are ignored, m", min=0.0)
    map_voxel_size: float = option(0.05, "voxel size of the map, m", min=0.005)


class PointToPlaneBackend:
    def __init__(self, params: PointToPlaneParams):
        self.voxel_size = params.voxel_size
        self.max_distance = params.max_correspondence_distance
        self.map = VoxelMap(params.map_voxel_size)
        self.pose = np.eye(4)
        self.previous: o3d.geometry.PointCloud | None = None

    def _cloud(self, points: np.ndarray) -> o3d.geometry.PointCloud:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        cloud = cloud.voxel_down_sample(self.voxel_size)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * self.voxel_size, max_nn=20))
        return cloud

    def register(self, points, *, point_times=None, motion_prior=None):
        cloud = self._cloud(points)
        if self.previous is not None:
            guess = np.eye(4) if motion_prior is None else motion_prior
            result = o3d.pipelines.registration.registration_icp(
                cloud,
                self.previous,
                self.max_distance,
                guess,
                o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            )
            self.pose = self.pose @ result.transformation
        self.previous = cloud
        self.map.insert(transform_points(self.pose, points), origin=self.pose[:3, 3])
        return self.pose.copy()

    def map_points(self):
        return self.map.points()


@hookimpl
def dynfilter_providers():
    return [
        Provider(
            "backend",
            "point-to-plane",
            PointToPlaneBackend,
            "Open3D point-to-plane ICP, scan to scan (example third-party plugin)",
            PointToPlaneParams,
        )
    ]
