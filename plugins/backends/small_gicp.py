"""Backend ``small-gicp``: scan-to-local-map VGICP or GICP on the ``small_gicp`` package (Koide 2024).

Each scan is downsampled and its per-point covariances estimated
(``small_gicp.preprocess_points``), then aligned to a local map that lives in the
map frame:

``method = "gicp"`` (default)
    the local map is a ``small_gicp.IncrementalVoxelMap`` of points; voxels not
    updated for ``lru_horizon`` insertions are dropped (small_gicp's LRU), which
    bounds it. Its points get a KD-tree and covariances each time it takes a scan
    (below), and each scan is aligned to them with GICP.
``method = "vgicp"``
    the local map is a ``small_gicp.GaussianVoxelMap`` (one Gaussian per
    ``voxel_resolution`` voxel, same LRU), aligned with voxelized GICP: 2-4x faster,
    but much less accurate here. In the backend benchmark (``planar = true``) VGICP's
    ATE was 0.049 m against GICP's 0.015 m on ``experiment-1``, and 1.5 m against
    0.017 m on 600 frames of ``long``. GICP took 22-25 ms per frame at 10 Hz and
    about 45 ms when every scan is taken into the local map (stop-and-go); VGICP 20.

The local map takes a scan only every ``target_update_distance`` (0.5 m) or
``target_update_angle_deg`` (10 deg) (:class:`~._common.TargetUpdateGate`): on 150
frames of ``long`` with every scan, VGICP's ATE was 0.046 m and rose to 0.072 m
with the people removed; keyframed, 0.038 m and 0.034 m. ``planar = true`` keeps
only the x, y and yaw of the registration's correction (:func:`~._common.planar_pose`).

Correspondences are cut at ``max_correspondence_distance = 0.5`` m (was 1.0): on the
held-out tuning worlds 0-2 (200 frames each) the ATE was 0.095 / 0.0066 / 0.017 m with
0.5 against 0.036 / 0.0105 / 0.351 m with 1.0; with 1.0 the wide T junction of world 2
slid to more than twice the odometry's error (0.155 m).

With ``point_times``, scans are first deskewed to the scan's timestamp
(:func:`~._common.deskew`, the motion being the prior or the last estimate).
The initial guess is the previous pose times the odometry prior, or times the last
estimated motion (constant velocity) when there is no prior. The map we export
accumulates every scan at its pose (:class:`~._common.AccumulatedMap`): the local
map forgets what is out of sight, a whole-run map should not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from dynfilter.api import Provider, UserError, hookimpl, invert, native_points, option

from ._common import (
    AccumulatedMap,
    DeskewParams,
    ScanMatcherParams,
    TargetUpdateGate,
    check_ranges,
    checked_deskewed_scan,
    native_pose,
    planar_enabled,
    planar_pose,
    target_update_angle_option,
    target_update_distance_option,
)
from ._gate import ConsistencyGate, predicted_report

__all__ = ["SmallGICPBackend", "SmallGICPParams"]

NAME = "small-gicp"


@dataclass(frozen=True)
class SmallGICPParams(ScanMatcherParams, DeskewParams):
    method: Literal["gicp", "vgicp"] = option(
        "gicp",
        "registration: GICP on a local map of points, or voxelized GICP on a "
        "Gaussian voxel map (faster, less accurate)",
    )
    downsampling_resolution: float = option(0.1, "voxel size the scan is downsampled to, m", min=0.01)
    voxel_resolution: float = option(0.5, "VGICP: voxel size of the Gaussian local map, m", min=0.01)
    max_correspondence_distance: float = option(
        0.5,
        "pairs farther apart are ignored, m (1.0 let tuning world 2, a 5.5 m wide T junction, slide to "
        "0.35 m ATE against the odometry's 0.15; 0.5: 0.017)",
        min=0.0,
    )
    num_neighbors: int = option(10, "neighbours for the covariance of each point", min=3)
    max_iterations: int = option(20, "optimisation iteration limit", min=1)
    max_range: float = option(30.0, "points farther away are not used, m", min=0.1)
    min_range: float = option(0.3, "points closer are not used, m", min=0.0)
    lru_horizon: int = option(100, "local-map voxels unseen for this many scans are dropped", min=1)
    lru_clear_cycle: int = option(10, "scans between two local-map clean-ups", min=1)
    num_threads: int = option(1, "threads", min=1)
    min_inliers: int = option(50, "fewer inliers than this: keep the initial guess", min=1)
    deskew: bool = option(True, "undo motion skew with point_times (odometry prior or constant velocity)")
    target_update_distance: float = target_update_distance_option(0.5)
    target_update_angle_deg: float = target_update_angle_option(10.0)


class SmallGICPBackend:
    """Scan-to-local-map (V)GICP odometry with the odometry prior as initial guess."""

    def __init__(self, params: SmallGICPParams | None = None):
        p = params or SmallGICPParams()
        try:
            import small_gicp
        except ImportError as error:  # pragma: no cover - optional dependency
            raise UserError(
                f"backend {NAME!r} needs the small_gicp package: "
                f"pip install small_gicp (or dynfilter[extra-backends]) ({error})"
            ) from error
        self._sg = small_gicp
        self.method = p.method
        self.downsampling_resolution = p.downsampling_resolution
        self.max_correspondence_distance = p.max_correspondence_distance
        self.num_neighbors = p.num_neighbors
        self.max_iterations = p.max_iterations
        check_ranges(p.min_range, p.max_range, NAME)
        self.max_range, self.min_range = p.max_range, p.min_range
        self.num_threads = p.num_threads
        self.min_inliers = p.min_inliers
        self.deskew = p.deskew
        self.deskew_max_speed, self.deskew_max_turn_rate_deg = p.deskew_max_speed, p.deskew_max_turn_rate_deg
        if p.method == "vgicp":
            self._target = small_gicp.GaussianVoxelMap(p.voxel_resolution)
        else:
            self._target = small_gicp.IncrementalVoxelMap(p.downsampling_resolution)
        self._target.set_lru(horizon=p.lru_horizon, clear_cycle=p.lru_clear_cycle)
        self.planar = planar_enabled(p.planar)
        self._gate = ConsistencyGate(p)
        #: What scan matching did with the last scan (:class:`dynfilter.types.RegistrationReport`).
        self.last_registration = None
        self._target_gate = TargetUpdateGate(p.target_update_distance, p.target_update_angle_deg)
        self._map = AccumulatedMap(p.map_voxel_size, p.map_max_points)
        self._pose: np.ndarray | None = None
        self._last_motion = np.eye(4)
        #: The last small_gicp.RegistrationResult (diagnostics).
        self.last_result = None
        #: GICP: the local map's points with their KD-tree and covariances, until the next insertion.
        self._gicp_target = None

    def _align(self, source, guess: np.ndarray):
        sg = self._sg
        common = dict(
            init_T_target_source=native_pose(guess),
            max_correspondence_distance=self.max_correspondence_distance,
            num_threads=self.num_threads,
            max_iterations=self.max_iterations,
        )
        if self.method == "vgicp":
            return sg.align(self._target, source, **common)
        if self._gicp_target is None:  # the local map changed: new points, KD-tree and covariances
            target = sg.PointCloud(native_points(np.asarray(self._target.voxel_points())[:, :3]))
            tree = sg.KdTree(target, num_threads=self.num_threads)
            sg.estimate_covariances(target, tree, num_neighbors=self.num_neighbors, num_threads=self.num_threads)
            self._gicp_target = (target, tree)
        target, tree = self._gicp_target
        return sg.align(target, source, tree, registration_type="GICP", **common)

    def register(self, points, *, point_times=None, motion_prior=None) -> np.ndarray:
        in_range, prior = checked_deskewed_scan(self, NAME, points, point_times, motion_prior)
        source = None
        if len(in_range) >= self.num_neighbors:
            source, _ = self._sg.preprocess_points(
                native_points(in_range),
                self.downsampling_resolution,
                num_neighbors=self.num_neighbors,
                num_threads=self.num_threads,
            )
        if self._pose is None:
            pose = np.eye(4)
        else:
            predicted = native_pose(self._pose @ (prior if prior is not None else self._last_motion))
            pose = predicted
            self.last_registration = predicted_report()
            if source is not None and source.size() >= self.min_inliers and self._target.size() > 0:
                result = self._align(source, predicted)
                self.last_result = result
                if result.num_inliers >= self.min_inliers:
                    registered = native_pose(result.T_target_source)
                    if self.planar:
                        registered = planar_pose(predicted, registered)
                    pose, self.last_registration = self._gate.judge(predicted, registered, prior)
            self._last_motion = invert(self._pose) @ pose
        self._pose = pose
        if self._target_gate.due(pose) and source is not None:
            self._target.insert(source, native_pose(pose))
            self._target_gate.take(pose)
            self._gicp_target = None
        self._map.add(in_range, pose)
        return pose.copy()

    def map_points(self) -> np.ndarray:
        return self._map.points()


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "small_gicp: scan-to-local-map GICP (or VGICP), odometry as initial guess"


@hookimpl
def dynfilter_providers():
    """The backend ``small-gicp``: its factory, description and options."""
    return [Provider("backend", NAME, SmallGICPBackend, DESCRIPTION, SmallGICPParams)]
