"""Backend ``genz-icp``: GenZ-ICP (Lee et al. 2024) on the ``genz-icp`` package (0.3).

GenZ-ICP is KISS-ICP with a generalizable registration: per correspondence it
decides from the local map's planarity whether to use point-to-plane or
point-to-point and weighs the two adaptively, which is what keeps it from sliding
in corridors. The package's own ``genz_icp.genz_icp.GenZICP`` runs the whole
odometry in C++ with a constant-velocity prediction and offers no way to pass
another initial guess. This backend therefore runs the package's pieces
(``genz_icp.preprocess``, ``.voxelization``, ``.threshold``, ``.registration``,
``.mapping``, configured through ``genz_icp.config.GenZConfig``) in the order of the
upstream C++ ``GenZICP::RegisterFrame``:

1. range filter (and deskew, below);
2. adaptive voxel size (LOCUS 2.0 style): the voxel scales so that the scan keeps
   about ``desired_num_voxelized_points`` points (clamped to 0.02 .. 2 m);
3. map points at half that voxel, registration points at the voxel;
4. GenZ registration against the planarity-aware voxel map with max correspondence
   distance 3 sigma and kernel sigma / 3 (sigma: the adaptive threshold);
5. threshold update with the deviation from the prediction, map update.

Prediction: the odometry prior ``T_prev_curr`` when given (and ``use_prior``),
otherwise GenZ's constant-velocity model (the last estimated motion).

Deskewing: GenZ deskews to normalised time 0.5 without normalising itself, so
``point_times`` (seconds relative to the scan's timestamp) are passed as
``t / (t_max - t_min) + 0.5``: points end up in the LiDAR frame at the scan's
timestamp, and the pose is that of the timestamp. The motion used is the
prediction's, and only when it fits in one sweep (``deskew_max_speed``,
``deskew_max_turn_rate_deg``; see ``_common.sweep_motion``).

Console: GenZ's registration prints a status panel to standard output on every
scan (only the full C++ pipeline can switch it off), so file descriptor 1 is
pointed at /dev/null for the duration of each registration call.

Correspondence threshold: a fixed ``fixed_threshold = 0.1`` m by default (sigma:
correspondences up to 0.3 m, kernel 0.033 m), not GenZ's adaptive one. The adaptive
threshold (``fixed_threshold = 0``) starts at ``initial_threshold`` (2 m) and learns
from each registration's deviation from the prediction, counting only deviations
above ``min_motion_th`` (translation plus 2 ``max_range`` sin(angle / 2)). With the
wheel odometry as the prediction, the 10 Hz drive of ``long`` never deviates that
much, so sigma stays at 2 m for the whole run (correspondences up to 6 m);
stop-and-go, 4.5 m between scans, it settles near 0.45 m. Matched that loosely, the
surfaces a scan sees for the first time pull it along the corridor. Registered at
its true pose against the previous scans of ``experiment-1``, a scan without its
people moved forward by up to 2.4 cm with sigma 0.3 m and 3.2 cm with 0.6 m, but
under 1 cm with 0.1 m; against the whole static map it did not move forward at all.
While the people stand in the scans, they hold it. A fixed 0.1 m measured lower ATE
on every simulated sequence, with and without removal (12 seeds of ``experiment-1``:
0.0138 -> 0.0127 m without removal, 0.0192 -> 0.0114 m with perfect removal;
``long``: 0.040 -> 0.022 and 0.016 -> 0.014 m). Without odometry (``use_prior =
false``, constant velocity) or on a fast vehicle, the prediction can be off by more
than 0.3 m: use the adaptive threshold there. ``kiss-icp``, point to point, keeps
its adaptive default: with a fixed 0.1 m its ATE rose on ``experiment-1`` (0.036 ->
0.061 m) and it lost track on ``long`` with removal.

Planar: ``planar = true`` keeps only the x, y and yaw of the registration's
correction of the prediction (:func:`~._common.planar_pose`), before the threshold
and the local map see the pose. The local map takes every scan by default
(``target_update_distance = 0``): GenZ keeps one point per voxel, so scans do not
pile up, and keyframing measured worse (ATE 0.015 against 0.009 m on 150 frames of
``long``).

Map: our bounded :class:`~._common.AccumulatedMap` of the deskewed scans at GenZ's
poses (GenZ's own map is a local registration map, cleaned beyond
``map_cleanup_radius``).
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass

import numpy as np

from dynfilter.api import Provider, UserError, hookimpl, native_points, option

from . import _kiss_family as family
from ._common import (
    DeskewParams,
    ScanMatcherParams,
    check_ranges,
    native_pose,
    target_update_angle_option,
    target_update_distance_option,
)
from ._gate import predicted_report

__all__ = ["GenZICPBackend", "GenZICPParams"]

NAME = "genz-icp"


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C++ writes to file descriptor 1 (Python's own stdout is flushed first)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


@dataclass(frozen=True)
class GenZICPParams(ScanMatcherParams, DeskewParams):
    voxel_size: float = option(0.3, "initial voxel size (adapted to desired_num_voxelized_points), m", min=0.02)
    desired_num_voxelized_points: int = option(2000, "points per scan the adaptive voxel size aims at", min=10)
    planarity_threshold: float = option(0.2, "local-map planarity below which a match is point-to-plane", min=0.0)
    max_points_per_voxel: int = option(1, "points per voxel of GenZ's local map", min=1)
    map_cleanup_radius: float = option(30.0, "GenZ's local map drops voxels farther than this, m", min=1.0)
    max_range: float = option(30.0, "points farther away are dropped, m", min=0.1)
    min_range: float = option(0.3, "points closer are dropped, m", min=0.0)
    deskew: bool = option(True, "motion-compensate each scan with its point times (needs point_times)")
    fixed_threshold: float = option(
        0.1,
        "correspondence threshold sigma (matches up to 3 sigma), m; "
        "0: GenZ's adaptive threshold (no odometry, fast vehicles)",
        min=0.0,
    )
    initial_threshold: float = option(
        2.0, "adaptive threshold before any motion was seen, m (fixed_threshold = 0 only)", min=0.0
    )
    min_motion_th: float = option(
        0.1, "motions smaller than this do not update the adaptive threshold, m (fixed_threshold = 0 only)", min=0.0
    )
    max_num_iterations: int = option(
        30, "registration iteration limit (GenZ's own default is 100; 30 measured as accurate here)", min=1
    )
    convergence_criterion: float = option(1e-4, "registration stops when an update is smaller", min=0.0)
    num_threads: int = option(1, "threads (0: automatic)", min=0)
    use_prior: bool = option(True, "use the odometry prior as the prediction (off: constant velocity)")
    # GenZ keeps one point per voxel, so every scan can go into its map without piling up.
    target_update_distance: float = target_update_distance_option(0.0)
    target_update_angle_deg: float = target_update_angle_option(0.0)


class GenZICPBackend:
    """GenZ-ICP odometry with the wheel odometry as its prediction."""

    def __init__(self, params: GenZICPParams | None = None):
        p = params or GenZICPParams()
        try:
            from genz_icp.config import GenZConfig
            from genz_icp.mapping import get_voxel_hash_map
            from genz_icp.preprocess import get_preprocessor
            from genz_icp.registration import get_registration
            from genz_icp.threshold import get_threshold_estimator
            from genz_icp.voxelization import voxel_down_sample
        except ImportError as error:
            raise UserError(
                f"backend {NAME!r} needs the genz-icp package: pip install genz-icp "
                f"(or dynfilter[extra-backends]) ({error})"
            ) from error
        config = GenZConfig()
        check_ranges(p.min_range, p.max_range, NAME)
        family.configure(config, p)
        config.mapping.desired_num_voxelized_points = p.desired_num_voxelized_points
        config.mapping.planarity_threshold = p.planarity_threshold
        config.mapping.map_cleanup_radius = p.map_cleanup_radius
        self.config = config
        self._voxel_down_sample = voxel_down_sample
        self._preprocessor, self._threshold, self._registration, self.local_map = family.parts(
            config, get_preprocessor, get_threshold_estimator, get_registration, get_voxel_hash_map
        )
        self._voxel_size = p.voxel_size  # adapted every scan
        family.init_state(self, p)

    def _genz_times(self, times: np.ndarray | None) -> np.ndarray:
        if times is None or len(times) == 0 or times.max() <= times.min():
            return np.empty(0)
        return np.ascontiguousarray(times / (times.max() - times.min()) + 0.5, dtype=np.float64)

    def register(self, points, *, point_times=None, motion_prior=None) -> np.ndarray:
        points, times, prior, delta, deskewed = family.prediction(self, points, point_times, motion_prior, NAME)
        frame = self._preprocessor.preprocess(
            native_points(points), self._genz_times(times if deskewed else None), delta
        )
        frame = native_points(frame)
        if len(frame) == 0:  # nothing left to register: keep the prediction
            new_pose = self._last_pose @ delta
            self.last_registration = predicted_report()
        else:
            # Adaptive voxel size (LOCUS 2.0), as GenZ-ICP's pipeline does.
            count = len(self._voxel_down_sample(frame, self._voxel_size))
            desired = self.config.mapping.desired_num_voxelized_points
            self._voxel_size = float(np.clip(self._voxel_size * count / desired, 0.02, 2.0))
            frame_downsample = native_points(self._voxel_down_sample(frame, max(self._voxel_size * 0.5, 0.02)))
            source = native_points(self._voxel_down_sample(frame_downsample, self._voxel_size))
            sigma = self._threshold.get_threshold()
            initial_guess = native_pose(self._last_pose @ delta)
            if self._first or self.local_map.empty() or len(source) == 0:
                new_pose = initial_guess
                self.last_registration = predicted_report()
            else:
                with _quiet_stdout():
                    registered = native_pose(
                        self._registration.align_points_to_map(
                            points=source,
                            voxel_map=self.local_map,
                            initial_guess=initial_guess,
                            max_correspondance_distance=3.0 * sigma,
                            kernel=sigma / 3.0,
                        )
                    )
                new_pose = family.accept(self, initial_guess, registered, prior)
        family.advance(self, new_pose, frame_downsample)
        self._map.add(np.asarray(frame, dtype=np.float32).reshape(-1, 3), self._last_pose)
        return self._last_pose.copy()

    def map_points(self) -> np.ndarray:
        return self._map.points()


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = (
    "GenZ-ICP: adaptively weighted point-to-plane/point-to-point scan-to-map ICP (corridor-robust), "
    "odometry as prediction"
)


@hookimpl
def dynfilter_providers():
    """The backend ``genz-icp``: its factory, description and options."""
    return [Provider("backend", NAME, GenZICPBackend, DESCRIPTION, GenZICPParams)]
