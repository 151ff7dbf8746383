"""What the cameras saw as static: ground-plane cells the LiDAR tracker must never remove."""

from __future__ import annotations

import numpy as np

from ..geometry import transform_points
from ..projection import in_view_mask
from ..types import Frame
from .lidar_clusters import ScanClusters

__all__ = ["StaticEvidence"]


class StaticEvidence:
    """Ground-plane cells (odometry frame) the cameras saw as static, and as people.

    Every scan, each occupied ground-plane cell of the clustering that projects into
    a camera image and lies within ``max_range`` gets a vote: *person* when most of
    its points were removed by the camera strategy, *static* when almost none were.
    A cell is known static once it has ``min_votes`` static votes and no more person
    votes than static ones (a cabinet right behind a person is often inside the
    person's removed frustum: ambiguous cells count as static). The tracker never removes points in known-static
    cells: a person standing against a cabinet merges with it into one LiDAR
    cluster, but the cabinet, seen by the camera and not removed, is kept.
    Cells farther than ``forget_radius`` from the robot are forgotten.
    """

    _OFFSET = 1 << 30

    def __init__(self, cell: float, *, max_range: float, min_votes: int = 2, forget_radius: float = 40.0):
        self.cell = float(cell)
        self.max_range = float(max_range)
        self.min_votes = int(min_votes)
        self.forget_radius = float(forget_radius)
        self.keys = np.empty(0, dtype=np.int64)  # sorted
        self.static = np.empty(0, dtype=np.int32)
        self.person = np.empty(0, dtype=np.int32)
        self._scans = 0

    def _keys(self, xy_odom: np.ndarray) -> np.ndarray:
        cells = np.floor(np.asarray(xy_odom, dtype=np.float64) / self.cell).astype(np.int64) + self._OFFSET
        return (cells[:, 0] << 31) | cells[:, 1]

    def update(self, frame: Frame, clusters: ScanClusters, removed: np.ndarray, T_odom_lidar: np.ndarray) -> None:
        """Vote with this scan's cells in the cameras' view."""
        self._scans += 1
        if not frame.cameras or clusters.cell_xy is None or len(clusters.cell_xy) == 0:
            return
        cell_xy = clusters.cell_xy
        near = np.flatnonzero(np.hypot(cell_xy[:, 0], cell_xy[:, 1]) <= self.max_range)
        if len(near) == 0:
            return
        a, b, c = clusters.ground
        # A cell is in view if a point 1 m above the floor at its centre projects into an image.
        probe = np.column_stack([cell_xy[near], a * cell_xy[near, 0] + b * cell_xy[near, 1] + c + 1.0])
        in_view = in_view_mask(probe.astype(np.float32), frame.cameras)
        near = near[in_view]
        if len(near) == 0:
            return
        n_cells = len(cell_xy)
        band = clusters.cell_of_point >= 0
        total = np.bincount(clusters.cell_of_point[band], minlength=n_cells)
        removed_cells = clusters.cell_of_point[np.asarray(removed, dtype=np.int64)]
        hit = np.bincount(removed_cells[removed_cells >= 0], minlength=n_cells)
        fraction = hit[near] / np.maximum(total[near], 1)
        person_vote, static_vote = fraction >= 0.5, fraction <= 0.1
        voted = person_vote | static_vote
        xy_odom = transform_points(T_odom_lidar, np.column_stack([cell_xy[near[voted]], np.zeros(voted.sum())]))
        self._add(self._keys(xy_odom[:, :2]), static_vote[voted], person_vote[voted])
        if self._scans % 50 == 0:
            self._forget(T_odom_lidar[:2, 3])

    def _add(self, keys: np.ndarray, static_vote: np.ndarray, person_vote: np.ndarray) -> None:
        keys, inverse = np.unique(keys, return_inverse=True)
        static_new = np.bincount(inverse, static_vote, minlength=len(keys)) > 0
        person_new = np.bincount(inverse, person_vote, minlength=len(keys)) > 0
        merged = np.union1d(self.keys, keys)
        static = np.zeros(len(merged), dtype=np.int32)
        person = np.zeros(len(merged), dtype=np.int32)
        old = np.searchsorted(merged, self.keys)
        static[old], person[old] = self.static, self.person
        new = np.searchsorted(merged, keys)
        static[new] += static_new
        person[new] += person_new
        self.keys, self.static, self.person = merged, static, person

    def _forget(self, robot_xy: np.ndarray) -> None:
        cells = np.stack([(self.keys >> 31) - self._OFFSET, (self.keys & ((1 << 31) - 1)) - self._OFFSET], axis=1)
        keep = np.hypot(*((cells + 0.5) * self.cell - robot_xy).T) <= self.forget_radius
        self.keys, self.static, self.person = self.keys[keep], self.static[keep], self.person[keep]

    def is_static(self, xy_odom: np.ndarray) -> np.ndarray:
        """N bool: the point's cell is known static."""
        if len(self.keys) == 0 or len(xy_odom) == 0:
            return np.zeros(len(xy_odom), dtype=bool)
        keys = self._keys(xy_odom)
        index = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        found = self.keys[index] == keys
        static, person = self.static[index], self.person[index]
        return found & (static >= self.min_votes) & (person <= static)
