"""What the KISS-family backends (``kiss-icp`` and ``genz-icp``: GenZ-ICP is KISS-ICP's
descendant, with the same config layout and pipeline pieces) share around their library:
configuring it from the params, the state they keep, the prediction, the gate and the update.
Private to the backends."""

from __future__ import annotations

import numpy as np

from dynfilter.api import invert, native_points

from ._common import (
    AccumulatedMap,
    TargetUpdateGate,
    check_prior,
    check_scan,
    check_times,
    native_pose,
    planar_enabled,
    planar_pose,
    sweep_motion,
)
from ._gate import ConsistencyGate


def configure(config, p) -> None:
    """Set what KISS-ICP's config and GenZ-ICP's (its descendant, the same layout) share, from a
    backend's params: ranges, deskew, voxel size, points per voxel, iterations, threads, threshold."""
    config.data.max_range, config.data.min_range, config.data.deskew = p.max_range, p.min_range, p.deskew
    config.mapping.voxel_size = p.voxel_size
    config.mapping.max_points_per_voxel = p.max_points_per_voxel
    config.registration.max_num_iterations = p.max_num_iterations
    config.registration.convergence_criterion = p.convergence_criterion
    config.registration.max_num_threads = p.num_threads
    config.adaptive_threshold.initial_threshold = p.initial_threshold
    config.adaptive_threshold.min_motion_th = p.min_motion_th
    config.adaptive_threshold.fixed_threshold = p.fixed_threshold if p.fixed_threshold > 0 else None


def parts(config, *factories) -> tuple:
    """The pipeline pieces (preprocessor, threshold, registration, local map) a KISS-family package's
    factories make from its config, in the order given."""
    return tuple(make(config) for make in factories)


def init_state(backend, p) -> None:
    """The state KISS-ICP's and GenZ-ICP's backends keep around the library: the prior switch,
    planar, the consistency gate, the local map's keyframe gate, deskew limits, our map and the
    constant-velocity model's last pose and motion."""
    backend._use_prior = p.use_prior
    backend._planar = planar_enabled(p.planar)
    backend._gate = ConsistencyGate(p)
    #: What scan matching did with the last scan (:class:`dynfilter.types.RegistrationReport`).
    backend.last_registration = None
    backend._map_gate = TargetUpdateGate(p.target_update_distance, p.target_update_angle_deg)
    backend._deskew_limits = (p.deskew_max_speed, p.deskew_max_turn_rate_deg)
    backend._map = AccumulatedMap(p.map_voxel_size, p.map_max_points)
    backend._last_pose = np.eye(4)
    backend._last_delta = np.eye(4)
    backend._first = True


def prediction(backend, points, point_times, motion_prior, name: str) -> tuple:
    """``(points, times, prior, delta, deskewed)`` for a KISS-family backend: the scan and its times
    checked, the checked prior (None when ``use_prior`` is off), the motion predicted since the last
    scan (the prior, else the constant-velocity model; identity for the first scan, which defines the
    map frame), and whether to deskew with it (only a motion that fits in one sweep, :func:`sweep_motion`)."""
    points = check_scan(points, name)
    times = check_times(point_times, len(points), name)
    prior = check_prior(motion_prior, name) if backend._use_prior else None
    delta = np.eye(4) if backend._first else (prior if prior is not None else native_pose(backend._last_delta))
    deskewed = (
        backend.config.data.deskew
        and not backend._first
        and sweep_motion(delta, times, *backend._deskew_limits) is not None
    )
    return points, times, prior, delta, deskewed


def accept(backend, initial_guess: np.ndarray, registered: np.ndarray, prior) -> np.ndarray:
    """The pose a KISS-family backend keeps: planar if asked, through the consistency gate; only a
    registration the gate let in updates the adaptive threshold (a rejected one teaches it nothing)."""
    if backend._planar:
        registered = planar_pose(initial_guess, registered)
    new_pose, backend.last_registration = backend._gate.judge(initial_guess, registered, prior)
    if backend.last_registration.status == "registered":
        backend._threshold.update_model_deviation(invert(initial_guess) @ new_pose)
    return new_pose


def advance(backend, new_pose: np.ndarray, frame_downsample: np.ndarray) -> None:
    """After a scan: the local map takes it when its keyframe gate says so; the constant-velocity
    model moves on to ``new_pose``."""
    if backend._map_gate.due(new_pose) and len(frame_downsample):
        backend.local_map.update(native_points(frame_downsample), native_pose(new_pose))
        backend._map_gate.take(new_pose)
    backend._last_delta = invert(backend._last_pose) @ new_pose
    backend._last_pose = np.asarray(new_pose, dtype=np.float64)
    backend._first = False
