"""Scan-to-scan ego-motion for the LiDAR tracking stages, when a frame has no wheel odometry.

:class:`ScanEgoMotion` gives the LiDAR's pose ``T_odom_lidar`` in an odometry frame for
every scan: ``frame.odometry`` when the frame has it, else the chained increments of a
small 2-D point-to-point ICP between consecutive scans' occupied ground-plane cells (a
few milliseconds per scan, and only then). Not to be confused with
:class:`~.motion_compensation.OdometryEgoMotion`, which interpolates the odometry over a
camera-to-LiDAR time offset.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..types import Frame
from .lidar_clusters import ScanClusters

__all__ = ["ScanEgoMotion"]


class ScanEgoMotion:
    """The LiDAR's pose in an odometry frame, ``T_odom_lidar``, for every scan.

    ``frame.odometry`` when the frame has it. Otherwise a scan-to-scan alignment:
    the scan's occupied ground-plane cells (walls, furniture; from the clustering)
    are aligned to the previous scan's by 2-D point-to-point ICP (cKDTree nearest
    neighbours, closed-form rigid fit, the previous increment as initial guess),
    and the increments are chained.
    """

    def __init__(self, *, icp_cell: float = 0.25, icp_iterations: int = 12, max_correspondence: float = 0.6):
        self.icp_cell = icp_cell
        self.icp_iterations = icp_iterations
        self.max_correspondence = max_correspondence
        self._pose = np.eye(4)
        self._previous_cells: np.ndarray | None = None
        self._previous_tree: cKDTree | None = None
        self._increment = np.eye(3)  # last 2-D increment, the next initial guess

    def pose(self, frame: Frame, clusters: ScanClusters) -> np.ndarray:
        """``T_odom_lidar`` of this frame (4 x 4 float64)."""
        if frame.odometry is not None:
            return np.asarray(frame.odometry, dtype=np.float64)
        cells = self._cells(frame.points, clusters)
        if self._previous_tree is not None and len(cells) >= 10:
            self._increment = self._icp(cells, self._increment)
            increment = np.eye(4)
            increment[:2, :2] = self._increment[:2, :2]
            increment[:2, 3] = self._increment[:2, 2]
            self._pose = self._pose @ increment
        self._previous_cells = cells
        self._previous_tree = cKDTree(cells) if len(cells) else None
        return self._pose.copy()

    def _cells(self, points: np.ndarray, clusters: ScanClusters) -> np.ndarray:
        """One x/y point per occupied ``icp_cell`` cell of the clustering's ground-plane grid."""
        if clusters.cell_xy is None or len(clusters.cell_xy) == 0:
            return np.empty((0, 2))
        cells = np.floor(clusters.cell_xy / self.icp_cell).astype(np.int64)
        keys = (cells[:, 0] << 32) + cells[:, 1]
        _, first = np.unique(keys, return_index=True)
        return (cells[first] + 0.5) * self.icp_cell

    def _icp(self, cells: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """3 x 3 planar ``T_previous_current`` aligning ``cells`` onto the previous scan's."""
        transform = guess.copy()
        for _ in range(self.icp_iterations):
            moved = cells @ transform[:2, :2].T + transform[:2, 2]
            distance, nearest = self._previous_tree.query(moved, distance_upper_bound=self.max_correspondence)
            ok = np.isfinite(distance)
            if ok.sum() < 6:
                return np.eye(3)
            source, target = moved[ok], self._previous_cells[nearest[ok]]
            step = _rigid_2d(source, target)
            transform = step @ transform
            if np.hypot(*step[:2, 2]) < 1e-4 and abs(np.arctan2(step[1, 0], step[0, 0])) < 1e-5:
                break
        return transform


def _rigid_2d(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Closed-form (Kabsch) 2-D rigid transform mapping ``source`` onto ``target``."""
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    covariance = (source - mean_s).T @ (target - mean_t)
    u, _, vt = np.linalg.svd(covariance)
    rotation = vt.T @ u.T
    if np.linalg.det(rotation) < 0:
        vt[-1] *= -1
        rotation = vt.T @ u.T
    transform = np.eye(3)
    transform[:2, :2] = rotation
    transform[:2, 2] = mean_t - rotation @ mean_s
    return transform
