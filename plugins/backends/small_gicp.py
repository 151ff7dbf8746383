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

import numpy as np

from dynfilter import Option, Provider, hookimpl
from dynfilter.errors import UserError
from dynfilter.geometry import invert, native_points

from ._common import (
    DESKEW_OPTIONS,
    MAP_OPTIONS,
    PLANAR_AUTO,
    PLANAR_OPTION,
    AccumulatedMap,
    TargetUpdateGate,
    check_prior,
    check_scan,
    check_times,
    deskewed_in_range,
    native_pose,
    planar_enabled,
    planar_pose,
    target_update_options,
)
from ._gate import GATE_OPTIONS, ConsistencyGate, predicted_report

__all__ = ["SmallGICPBackend"]

NAME = "small-gicp"


class SmallGICPBackend:
    """Scan-to-local-map (V)GICP odometry with the odometry prior as initial guess."""

    def __init__(
        self,
        *,
        method: str = "gicp",
        downsampling_resolution: float = 0.1,
        voxel_resolution: float = 0.5,
        max_correspondence_distance: float = 0.5,
        num_neighbors: int = 10,
        max_iterations: int = 20,
        max_range: float = 30.0,
        min_range: float = 0.3,
        lru_horizon: int = 100,
        lru_clear_cycle: int = 10,
        num_threads: int = 1,
        min_inliers: int = 50,
        deskew: bool = True,
        deskew_max_speed: float = 3.0,
        deskew_max_turn_rate_deg: float = 180.0,
        planar: bool | str = PLANAR_AUTO,
        target_update_distance: float = 0.5,
        target_update_angle_deg: float = 10.0,
        map_voxel_size: float = 0.05,
        map_max_points: int = 0,
        **gate,
    ):
        try:
            import small_gicp
        except ImportError as error:  # pragma: no cover - optional dependency
            raise UserError(
                f"backend {NAME!r} needs the small_gicp package: "
                f"pip install small_gicp (or dynfilter[extra-backends]) ({error})"
            ) from error
        self._sg = small_gicp
        self.method = method
        self.downsampling_resolution = downsampling_resolution
        self.max_correspondence_distance = max_correspondence_distance
        self.num_neighbors = num_neighbors
        self.max_iterations = max_iterations
        self.max_range, self.min_range = max_range, min_range
        self.num_threads = num_threads
        self.min_inliers = min_inliers
        self.deskew = deskew
        self.deskew_max_speed, self.deskew_max_turn_rate_deg = deskew_max_speed, deskew_max_turn_rate_deg
        if method == "vgicp":
            self._target = small_gicp.GaussianVoxelMap(voxel_resolution)
        else:
            self._target = small_gicp.IncrementalVoxelMap(downsampling_resolution)
        self._target.set_lru(horizon=lru_horizon, clear_cycle=lru_clear_cycle)
        self.planar = planar_enabled(planar)
        self._gate = ConsistencyGate(**gate)
        #: What scan matching did with the last scan (:class:`dynfilter.types.RegistrationReport`).
        self.last_registration = None
        self._target_gate = TargetUpdateGate(target_update_distance, target_update_angle_deg)
        self._map = AccumulatedMap(map_voxel_size, map_max_points)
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
        points = check_scan(points, NAME)
        prior = check_prior(motion_prior, NAME)
        times = check_times(point_times, len(points), NAME)
        # Deskew with the motion since the previous scan (none yet for the first one).
        motion = None if not self.deskew or self._pose is None else (prior if prior is not None else self._last_motion)
        in_range = deskewed_in_range(
            points,
            times,
            motion,
            max_speed=self.deskew_max_speed,
            max_turn_rate_deg=self.deskew_max_turn_rate_deg,
            min_range=self.min_range,
            max_range=self.max_range,
        )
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


@hookimpl
def dynfilter_providers():
    return [
        Provider(
            "backend",
            NAME,
            SmallGICPBackend,
            "small_gicp: scan-to-local-map GICP (or VGICP), odometry as initial guess",
            (
                Option(
                    "method",
                    str,
                    "gicp",
                    "registration: GICP on a local map of points, or voxelized GICP on a "
                    "Gaussian voxel map (faster, less accurate)",
                    choices=("gicp", "vgicp"),
                ),
                Option("downsampling_resolution", float, 0.1, "voxel size the scan is downsampled to, m", min=0.01),
                Option("voxel_resolution", float, 0.5, "VGICP: voxel size of the Gaussian local map, m", min=0.01),
                Option(
                    "max_correspondence_distance",
                    float,
                    0.5,
                    "pairs farther apart are ignored, m (1.0 let tuning world 2, a 5.5 m wide T junction, slide to "
                    "0.35 m ATE against the odometry's 0.15; 0.5: 0.017)",
                    min=0.0,
                ),
                Option("num_neighbors", int, 10, "neighbours for the covariance of each point", min=3),
                Option("max_iterations", int, 20, "optimisation iteration limit", min=1),
                Option("max_range", float, 30.0, "points farther away are not used, m", min=0.1),
                Option("min_range", float, 0.3, "points closer are not used, m", min=0.0),
                Option("lru_horizon", int, 100, "local-map voxels unseen for this many scans are dropped", min=1),
                Option("lru_clear_cycle", int, 10, "scans between two local-map clean-ups", min=1),
                Option("num_threads", int, 1, "threads", min=1),
                Option("min_inliers", int, 50, "fewer inliers than this: keep the initial guess", min=1),
                Option("deskew", bool, True, "undo motion skew with point_times (odometry prior or constant velocity)"),
                PLANAR_OPTION,
            )
            + target_update_options()
            + DESKEW_OPTIONS
            + GATE_OPTIONS
            + MAP_OPTIONS,
        )
    ]
