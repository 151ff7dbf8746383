"""Backend ``kiss-icp``: KISS-ICP 1.x (Vizzo et al. 2023) on the ``kiss-icp`` package.

What runs is KISS-ICP's own pipeline pieces (``kiss_icp.preprocess``, ``.voxelization``,
``.threshold``, ``.registration``, ``.mapping``, configured through
``kiss_icp.config.KISSConfig``) in the order of ``kiss_icp.kiss_icp.KissICP.register_frame``,
with one change: the prediction.

Odometry prior
    ``KissICP.register_frame`` predicts the pose with its constant-velocity model
    (``last_pose @ last_delta``) and exposes no way to pass another guess. This
    backend therefore repeats that method's five steps itself and, when the pipeline
    gives a motion prior ``T_prev_curr``, uses it instead of ``last_delta`` both as
    the initial guess (``last_pose @ T_prev_curr``) and as the motion deskewing uses.
    Without a prior (``use_prior = false`` or no odometry) it is exactly KISS-ICP's
    constant-velocity model. The adaptive threshold is fed the deviation of the
    result from whichever prediction was used, as in KISS-ICP.

Per-point times
    ``point_times`` (seconds relative to the scan's timestamp) go to KISS-ICP's
    deskewing unchanged: the library normalises them itself to [0, 1] with the
    scan's min and max, and deskews every point to the time of the *latest* point,
    assuming the sweep spans the motion since the previous scan. KISS-ICP's poses
    (its state, its local map, our map) are therefore end-of-sweep poses. The pose
    ``register`` returns is moved back to the scan's timestamp (time 0, e.g. the
    middle of the sweep) along the same motion model, so that it is the pose of the
    scan's timestamp as for every other backend. Without times (or with
    ``deskew = false``) nothing is deskewed and the pose is returned as registered.
    Nor is a scan deskewed when the motion since the previous scan is too fast to
    have happened during one sweep (``deskew_max_speed``, ``deskew_max_turn_rate_deg``):
    KISS-ICP's model assumes consecutive sweeps, and a stop-and-go robot's 4.5 m step
    spread over a 0.1 s sweep would smear the scan by metres.

Height band
    KISS-ICP matches point to point, and a multi-beam LiDAR's rings on a flat floor
    and ceiling look the same wherever the robot is: in a plain corridor they pull
    the registration towards zero motion. ``registration_z_range = [low, high]``
    keeps only the points in that LiDAR-frame height band for registration and the
    local map; our map still gets every point. By default ``[-0.5, 1.3]``: on held-out
    tuning world 2 (a 5.5 m wide T junction, the robot starting from standstill) the
    keyframed local map never took a second scan, the estimate stayed at the start
    while the robot drove off (ATE 7.94 m against the odometry's 0.155 m over 200
    frames; every-scan map 2.99 m at 120 frames); with the band 0.050 m. Worlds 0 and
    1: 0.094 -> 0.034 and 0.057 -> 0.043 m. Set ``[]`` for every point (a LiDAR
    mounted less than 0.5 m above the floor needs a lower bound nearer 0).

Keyframed local map
    KISS-ICP adds every scan to its local map, up to ``max_points_per_voxel`` points
    per voxel. A robot that stands or creeps fills the voxels with copies of one
    ring pattern, and point-to-point matching against them is pulled back towards
    the pose they were taken from. Here the local map takes a scan only every
    ``target_update_distance`` (0.5 m) or ``target_update_angle_deg`` (10 deg);
    both 0 is KISS-ICP's every-scan update. Measured on 30 frames of the simulated
    corridor (the robot starts standing): ATE 0.415 m every scan, 0.096 m keyframed;
    on the first 150 frames of ``long``, 1.47 m and 0.08 m.

Planar
    ``planar = true`` (a ground robot on one floor) keeps only the x, y and yaw of the
    registration's correction of the prediction, before the threshold and the local
    map see the pose (:func:`~._common.planar_pose`).

Map
    KISS-ICP's local map only keeps points within ``max_range`` of the robot (it is
    a registration target, not a map), so by default (``map_source =
    "accumulated"``) ``map_points`` is our bounded :class:`~._common.AccumulatedMap`
    of every deskewed, range-filtered scan at its KISS-ICP pose -- a map of the
    whole run, comparable to the other backends'. ``map_source = "local"`` exports
    KISS-ICP's local map instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from dynfilter.api import Provider, UserError, hookimpl, native_points, option

from . import _kiss_family as family
from ._common import (
    DeskewParams,
    ScanMatcherParams,
    check_height_band,
    check_ranges,
    height_band_option,
    in_height_band,
    native_pose,
    native_times,
    target_update_angle_option,
    target_update_distance_option,
)
from ._gate import predicted_report

__all__ = ["KissICPBackend", "KissICPParams", "interpolate_motion"]

NAME = "kiss-icp"


def interpolate_motion(delta: np.ndarray, fraction: float) -> np.ndarray:
    """``delta`` scaled to ``fraction`` of itself (rotation vector and translation scaled).

    The decoupled form of KISS-ICP's ``exp(fraction * log(delta))``; for one scan's
    motion the two differ by far less than a millimetre.
    """
    scaled = np.eye(4)
    scaled[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(delta[:3, :3]).as_rotvec() * fraction).as_matrix()
    scaled[:3, 3] = delta[:3, 3] * fraction
    return scaled


@dataclass(frozen=True)
class KissICPParams(ScanMatcherParams, DeskewParams):
    voxel_size: float = option(0.25, "KISS-ICP voxel size (local map and downsampling), m", min=0.01)
    max_range: float = option(30.0, "points farther away are dropped; also the local map's radius, m", min=0.1)
    min_range: float = option(0.3, "points closer are dropped (the robot itself), m", min=0.0)
    deskew: bool = option(True, "motion-compensate each scan with its point times (needs point_times)")
    initial_threshold: float = option(2.0, "adaptive threshold before any motion was seen, m", min=0.0)
    min_motion_th: float = option(0.1, "motions smaller than this do not update the adaptive threshold, m", min=0.0)
    fixed_threshold: float = option(
        0.0, "a fixed correspondence threshold instead of the adaptive one, m (0: adaptive)", min=0.0
    )
    max_points_per_voxel: int = option(20, "points per voxel of KISS-ICP's local map", min=1)
    max_num_iterations: int = option(500, "ICP iteration limit", min=1)
    convergence_criterion: float = option(1e-4, "ICP stops when an update is smaller than this", min=0.0)
    num_threads: int = option(1, "threads for registration (0: automatic)", min=0)
    use_prior: bool = option(True, "use the odometry prior as the prediction (off: constant velocity)")
    map_source: Literal["accumulated", "local"] = option(
        "accumulated", "map_points(): our map of the whole run, or KISS-ICP's local map (within max_range)"
    )
    #: KISS-ICP registers the points from 0.5 m below to 1.3 m above the LiDAR by default:
    #: the floor's and ceiling's rings, which look the same wherever a robot is in a corridor,
    #: pulled it to zero motion (module docstring, "Height band").
    registration_z_range: list[float] = height_band_option([-0.5, 1.3])
    target_update_distance: float = target_update_distance_option(0.5)
    target_update_angle_deg: float = target_update_angle_option(10.0)


class KissICPBackend:
    """KISS-ICP scan-to-local-map odometry, with the wheel odometry as its prediction."""

    def __init__(self, params: KissICPParams | None = None):
        p = params or KissICPParams()
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.mapping import get_voxel_hash_map
            from kiss_icp.preprocess import get_preprocessor
            from kiss_icp.registration import get_registration
            from kiss_icp.threshold import get_threshold_estimator
            from kiss_icp.voxelization import voxel_down_sample
        except ImportError as error:  # pragma: no cover - kiss-icp is a dependency
            raise UserError(f"backend {NAME!r} needs the kiss-icp package: pip install kiss-icp ({error})") from error
        config = KISSConfig()
        check_ranges(p.min_range, p.max_range, NAME)
        family.configure(config, p)
        self.config = config
        self._voxel_down_sample = voxel_down_sample
        self._preprocessor, self._threshold, self._registration, self.local_map = family.parts(
            config, get_preprocessor, get_threshold_estimator, get_registration, get_voxel_hash_map
        )
        family.init_state(self, p)
        self._band = check_height_band(p.registration_z_range, NAME)
        self._map_source = p.map_source

    def register(self, points, *, point_times=None, motion_prior=None) -> np.ndarray:
        points, times, prior, delta, deskewed = family.prediction(self, points, point_times, motion_prior, NAME)
        frame = self._preprocessor.preprocess(
            native_points(points), native_times(times) if deskewed else np.empty(0), delta
        )
        voxel_size = self.config.mapping.voxel_size
        # The band applies to what KISS-ICP registers and keeps as its local map, not to our map.
        frame_downsample = self._voxel_down_sample(native_points(in_height_band(frame, self._band)), voxel_size * 0.5)
        source = self._voxel_down_sample(native_points(frame_downsample), voxel_size * 1.5)
        sigma = self._threshold.get_threshold()
        initial_guess = native_pose(self._last_pose @ delta)
        if self._first or self.local_map.empty() or len(source) == 0:
            new_pose = initial_guess  # nothing to register (against) yet
            self.last_registration = predicted_report()
        else:
            registered = native_pose(
                self._registration.align_points_to_map(
                    points=native_points(source),
                    voxel_map=self.local_map,
                    initial_guess=initial_guess,
                    max_correspondance_distance=3 * sigma,
                    kernel=sigma,
                )
            )
            new_pose = family.accept(self, initial_guess, registered, prior)
        family.advance(self, new_pose, frame_downsample)
        if self._map_source == "accumulated":
            self._map.add(frame.astype(np.float32), self._last_pose)
        if deskewed:
            # Back from the end of the sweep to the scan's timestamp (t = 0).
            fraction = (0.0 - times.min()) / (times.max() - times.min())
            return self._last_pose @ interpolate_motion(delta, fraction - 1.0)
        return self._last_pose.copy()

    def map_points(self) -> np.ndarray:
        if self._map_source == "local":
            return np.asarray(self.local_map.point_cloud(), dtype=np.float32).reshape(-1, 3)
        return self._map.points()


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "KISS-ICP: point-to-point scan-to-local-map ICP with adaptive threshold, odometry as the prediction"


@hookimpl
def dynfilter_providers():
    """The backend ``kiss-icp``: its factory, description and options."""
    return [Provider("backend", NAME, KissICPBackend, DESCRIPTION, KissICPParams)]
