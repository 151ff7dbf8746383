"""Backend ``odometry``: chains the wheel odometry, registers nothing (the paper's first row).

The pose of scan k is ``T_map_lidar(k) = T_map_lidar(k-1) @ T_prev_curr(k)``, where
``T_prev_curr`` is the motion prior the pipeline passes (the wheel odometry's motion
since the previous scan). Without a prior the robot is taken not to have moved.
The first scan defines the map frame, so its pose is the identity whatever prior
comes with it. The map is every scan placed at these poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import Provider, hookimpl, option

from ._common import AccumulatedMap, MapParams, check_prior, check_scan

__all__ = ["OdometryBackend", "OdometryParams"]

NAME = "odometry"


@dataclass(frozen=True)
class OdometryParams(MapParams):
    build_map: bool = option(True, "accumulate the map (off: poses only)")


class OdometryBackend:
    """Dead reckoning: poses from the motion priors alone."""

    def __init__(self, params: OdometryParams | None = None):
        params = params or OdometryParams()
        self._map = AccumulatedMap(params.map_voxel_size, params.map_max_points)
        self._build_map = params.build_map
        self._pose: np.ndarray | None = None

    def register(self, points, *, point_times=None, motion_prior=None) -> np.ndarray:
        points = check_scan(points, NAME)
        prior = check_prior(motion_prior, NAME)
        if self._pose is None:
            self._pose = np.eye(4)
        elif prior is not None:
            self._pose = self._pose @ prior
        if self._build_map:
            self._map.add(points, self._pose)
        return self._pose.copy()

    def map_points(self) -> np.ndarray:
        return self._map.points()


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "wheel odometry only: chains the motion priors, no registration (the paper's baseline)"


@hookimpl
def dynfilter_providers():
    """The backend ``odometry``: its factory, description and options."""
    return [Provider("backend", NAME, OdometryBackend, DESCRIPTION, OdometryParams)]
