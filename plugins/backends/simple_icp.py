"""Backend ``simple-icp``: the paper's ICP (§4), scan to (key)scan, with the odometry prior.

Each filtered scan (the source) is registered against a previous filtered scan
(the target). The error minimised (``metric``) is:

``"point-to-plane"`` (the default)
    ``sum_i ((R p_i + t - q_i) . n_i)^2``, target normals from 20 neighbours (none
    where the neighbourhood is a line: a ring seen alone has no normal),
    Gauss-Newton update.
``"point-to-point"``
    the paper's eq. 1, ``sum_i ||R p_i + t - q_i||^2``, closed-form Kabsch/Umeyama
    SVD update. ``examples/reproduce_paper.py`` and ``examples/corridor.toml`` use it.

Why point to plane by default: a multi-beam LiDAR's rings on floor and walls
move with the sensor, and point-to-point matching of two scans with nearly the
same ring pattern is pulled towards zero motion. In the backend benchmark
(``examples/bench_backends.py``, ``planar = true``) point to point had an ATE of
0.087 against 0.024 m (point to plane) on ``experiment-1``, and on 600 frames of
``long`` it locked onto one target and lost 9 m against 0.15 m.

The target is the last scan taken at least ``target_update_distance`` (0.5 m) or
``target_update_angle_deg`` (10 deg) from the one before it
(:class:`~._common.TargetUpdateGate`); with both 0 it is the previous scan, the
paper's strict scan to scan. Against a target half a metre back the rings no
longer coincide (30 frames of the simulated corridor, point to point: ATE 0.42 m
scan to scan, 0.11 m keyframed). A stop-and-go robot (the paper's experiments)
moves metres between scans, so there every scan is a target.

1. both scans are voxel-downsampled to ``voxel_size`` (its size sets the cost: one
   KD-tree query per source point per iteration); ``target_voxel_size`` can make
   the target finer (it is built once per target);
2. the initial guess is the wheel-odometry motion prior ``T_prev_curr`` when the
   pipeline gives one; without it, ``initial_guess`` chooses the constant-velocity
   model (the last estimated motion, the default) or the identity;
3. each iteration pairs every source point with its nearest target point
   (``scipy.spatial.cKDTree``), drops pairs farther than
   ``max_correspondence_distance`` and solves for the rigid update;
4. it stops when the update is smaller than ``convergence_threshold`` (translation
   in m plus rotation in rad) or after ``max_iterations``.

``registration_z_range = [low, high]`` registers only the points in that LiDAR-frame
height band (by default ``[-0.5, 1.3]``: the floor and the ceiling left out); the map
still gets all. With ``max_correspondence_distance = 0.3`` m (was 0.5 and every point)
the held-out tuning worlds 0-3 (200 frames each, ``planar``) measured ATE 0.025-0.035 m
against 0.060 / 0.088 / 0.132 / 0.165 m; in world 3 (a hall) the old defaults were
worse than the odometry (0.090 m). The band alone gave 0.128 m on worlds 0-2.
``planar = true`` keeps only the x, y and yaw of ICP's correction of the
prediction (:func:`~._common.planar_pose`), for a robot on one floor.

The pose is the target's pose times the estimated transform; the map accumulates every
scan at its pose (:class:`~._common.AccumulatedMap`). When too few pairs are found
(``min_correspondences``) the frame keeps its initial guess rather than trusting a
degenerate solution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dynfilter.api import Provider, hookimpl, invert, option, rigid_transform, voxel_downsample_indices

from ._common import (
    AccumulatedMap,
    ScanMatcherParams,
    TargetUpdateGate,
    check_height_band,
    check_prior,
    check_scan,
    height_band_option,
    in_height_band,
    planar_enabled,
    planar_pose,
    target_update_angle_option,
    target_update_distance_option,
)
from ._gate import ConsistencyGate, predicted_report

__all__ = ["SimpleICP", "SimpleICPParams", "kabsch", "icp", "estimate_normals", "IcpResult"]

NAME = "simple-icp"


def kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid transform T (4 x 4) minimising ``sum ||R s_i + t - q_i||^2`` (closed form, SVD)."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    covariance = (source - source_mean).T @ (target - target_mean)
    u, _, vt = np.linalg.svd(covariance)
    # The sign correction keeps R a rotation (det +1) rather than a reflection.
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = target_mean - rotation @ source_mean
    return transform


class IcpResult:
    """The outcome of one ICP run: ``transform`` (T_target_source), ``iterations``, ``inliers``, ``rmse``."""

    __slots__ = ("transform", "iterations", "inliers", "rmse", "converged", "degenerate")

    def __init__(self, transform, iterations, inliers, rmse, converged, degenerate=0):
        self.transform, self.iterations, self.inliers = transform, iterations, inliers
        self.rmse, self.converged = rmse, converged
        #: Directions left at the initial guess as degenerate, in the last iteration (point to plane).
        self.degenerate = degenerate


def estimate_normals(points: np.ndarray, tree: cKDTree, neighbours: int = 10, min_planarity: float = 0.0) -> np.ndarray:
    """Unit normals (N x 3) from the covariance of each point's nearest neighbours.

    Points whose neighbourhood is a line rather than a patch (middle eigenvalue
    below ``min_planarity`` times the largest) get a zero normal: a LiDAR ring seen
    alone has no defined normal, and a guessed one pulls the scan along the ring.
    """
    k = min(neighbours, len(points))
    _, index = tree.query(points, k=k)
    neighbourhood = points[index]  # N x k x 3
    centred = neighbourhood - neighbourhood.mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", centred, centred)
    values, vectors = np.linalg.eigh(covariance)  # ascending eigenvalues
    normals = vectors[:, :, 0]
    if min_planarity > 0:
        normals[values[:, 1] < min_planarity * values[:, 2]] = 0.0
    return normals


def constrained_basis(hessian: np.ndarray, ratio: float) -> np.ndarray:
    """An orthonormal basis (6 x k) of the update directions the scene constrains.

    Degeneracy detection after Zhang, Kaess and Singh ("On degeneracy of
    optimization-based state estimation problems", 2016), on the translation block
    of ``J^T J`` as in X-ICP's split of rotation and translation: its eigenvectors
    whose eigenvalue is below ``ratio`` times the largest are degenerate (a
    corridor's axis, seen only through floor, ceiling and walls: the eigenvalue is the
    sum of the squared normal components along it). The update is solved in the
    other directions only, so along the degenerate ones the pose stays the
    prediction's (the odometry prior), where ICP would slide freely. Rotations are
    not cut: their eigenvalues scale with the squared ranges of the points, and in a
    corridor the walls, floor and ceiling constrain all three (measured on tuning
    world 0: the translation block's smallest/largest ratio is 0.09-0.14, the
    rotation block's 0.014-0.017 while well constrained). ``ratio = 0`` keeps all six.
    """
    columns = [np.eye(6)[:, i] for i in range(3)]
    for block in (slice(3, 6),):
        values, vectors = np.linalg.eigh(hessian[block, block])
        keep = values > max(ratio * values.max(), 1e-12)
        for vector in vectors[:, keep].T:
            column = np.zeros(6)
            column[block] = vector
            columns.append(column)
    return np.array(columns).T.reshape(6, len(columns))


def point_to_plane_step(
    moved: np.ndarray, target: np.ndarray, normals: np.ndarray, degeneracy_ratio: float = 0.0
) -> tuple[np.ndarray, int]:
    """One Gauss-Newton update minimising ``sum ((R p + t - q) . n)^2`` (linearised in the rotation),
    restricted to the directions the scene constrains (:func:`constrained_basis`); returns the
    update and how many of the six directions were left out as degenerate."""
    residual = np.einsum("ni,ni->n", moved - target, normals)
    jacobian = np.hstack([np.cross(moved, normals), normals])  # d r / d (omega, t)
    hessian = jacobian.T @ jacobian
    basis = constrained_basis(hessian, degeneracy_ratio) if degeneracy_ratio > 0 else np.eye(6)
    update = np.eye(4)
    if basis.shape[1] == 0:
        return update, 6
    reduced = basis.T @ hessian @ basis
    # A little damping keeps directions the scene hardly constrains from blowing up.
    reduced += np.eye(len(reduced)) * (1e-9 + 1e-6 * np.trace(reduced) / len(reduced))
    delta = -basis @ np.linalg.solve(reduced, basis.T @ (jacobian.T @ residual))
    update[:3, :3] = Rotation.from_rotvec(delta[:3]).as_matrix()
    update[:3, 3] = delta[3:]
    return update, 6 - basis.shape[1]


def icp(
    source: np.ndarray,
    target_tree: cKDTree,
    initial: np.ndarray,
    *,
    max_correspondence_distance: float,
    max_iterations: int,
    convergence_threshold: float,
    min_correspondences: int = 10,
    target_normals: np.ndarray | None = None,
    workers: int = 1,
    degeneracy_ratio: float = 0.0,
) -> IcpResult:
    """ICP of ``source`` (N x 3) against the points of ``target_tree``; returns T_target_source.

    Point to point (eq. 1, closed-form Kabsch update) unless ``target_normals`` are
    given, then point to plane (Gauss-Newton update, with ``degeneracy_ratio`` the degenerate
    directions kept at ``initial``: :func:`constrained_basis`). ``initial`` is the starting estimate.
    """
    target = target_tree.data
    source = np.asarray(source, dtype=np.float64)
    transform = np.array(initial, dtype=np.float64)
    inliers, rmse, converged, iteration, degenerate = 0, float("nan"), False, 0, 0
    for iteration in range(1, max_iterations + 1):  # noqa: B007 (the count is returned)
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        distance, index = target_tree.query(
            moved, k=1, distance_upper_bound=max_correspondence_distance, workers=workers
        )
        paired = np.isfinite(distance)
        inliers = int(paired.sum())
        if inliers < min_correspondences:
            break
        rmse = float(np.sqrt(np.mean(distance[paired] ** 2)))
        if target_normals is None:
            update = kabsch(moved[paired], target[index[paired]])
        else:
            update, degenerate = point_to_plane_step(
                moved[paired], target[index[paired]], target_normals[index[paired]], degeneracy_ratio
            )
        transform = update @ transform
        angle = np.arccos(np.clip((np.trace(update[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
        if np.linalg.norm(update[:3, 3]) + angle < convergence_threshold:
            converged = True
            break
    return IcpResult(transform, iteration, inliers, rmse, converged, degenerate)


@dataclass(frozen=True)
class SimpleICPParams(ScanMatcherParams):
    voxel_size: float = option(0.15, "voxel size the scan (the source) is downsampled to before ICP, m", min=0.0)
    target_voxel_size: float = option(
        0.0, "voxel size of the previous scan (the target), m; finer is more accurate (0: voxel_size)", min=0.0
    )
    max_correspondence_distance: float = option(0.3, "pairs farther apart are ignored, m", min=0.0)
    max_iterations: int = option(30, "ICP iteration limit", min=1)
    convergence_threshold: float = option(
        1e-3, "stop when an update moves less than this (translation m + rotation rad)", min=0.0
    )
    min_correspondences: int = option(50, "fewer pairs than this: keep the initial guess for the frame", min=3)
    initial_guess: Literal["constant-velocity", "identity"] = option(
        "constant-velocity", "initial guess when there is no odometry prior"
    )
    metric: Literal["point-to-point", "point-to-plane"] = option(
        "point-to-plane",
        "error minimised: point-to-plane (Gauss-Newton), or point-to-point (the paper's eq. 1, SVD "
        "update; pulled towards zero motion by the LiDAR rings along a corridor)",
    )
    degeneracy_ratio: float = option(
        0.02,
        "point to plane: translation directions whose Hessian eigenvalue is below this fraction of the "
        "largest are degenerate (a corridor's axis) and stay at the prediction (0: off)",
        min=0.0,
        max=1.0,
    )
    registration_z_range: list[float] = height_band_option([-0.5, 1.3])
    target_update_distance: float = target_update_distance_option(0.5)
    target_update_angle_deg: float = target_update_angle_option(10.0)


class SimpleICP:
    """Scan-to-(key)scan ICP with an odometry (or constant-velocity) initial guess."""

    def __init__(self, params: SimpleICPParams | None = None):
        p = params or SimpleICPParams()
        self.voxel_size = p.voxel_size
        self.target_voxel_size = p.target_voxel_size if p.target_voxel_size > 0 else p.voxel_size
        self.max_correspondence_distance = p.max_correspondence_distance
        self.max_iterations = p.max_iterations
        self.convergence_threshold = p.convergence_threshold
        self.min_correspondences = p.min_correspondences
        self.initial_guess = p.initial_guess
        self.metric = p.metric
        self.height_band = check_height_band(p.registration_z_range, NAME)
        self.planar = planar_enabled(p.planar)
        self.degeneracy_ratio = p.degeneracy_ratio
        self._gate = ConsistencyGate(p)
        #: What scan matching did with the last scan (:class:`dynfilter.types.RegistrationReport`).
        self.last_registration = None
        self._target_gate = TargetUpdateGate(p.target_update_distance, p.target_update_angle_deg)
        self._target_normals: np.ndarray | None = None
        self._map = AccumulatedMap(p.map_voxel_size, p.map_max_points)
        self._pose: np.ndarray | None = None
        self._last_motion = np.eye(4)
        self._target_tree: cKDTree | None = None
        #: The last ICP result (for diagnostics and tests).
        self.last_result: IcpResult | None = None

    def _guess(self, prior: np.ndarray | None) -> np.ndarray:
        if prior is not None:
            return prior
        return self._last_motion if self.initial_guess == "constant-velocity" else np.eye(4)

    def register(self, points, *, point_times=None, motion_prior=None) -> np.ndarray:
        points = check_scan(points, NAME)
        prior = check_prior(motion_prior, NAME)
        registered = in_height_band(points, self.height_band)  # the map below still gets every point
        source = registered[voxel_downsample_indices(registered, self.voxel_size)].astype(np.float64)
        if self._pose is None:  # the first scan defines the map frame
            self._pose = np.eye(4)
        else:
            predicted = self._pose @ self._guess(prior)
            pose = predicted
            self.last_registration = predicted_report()
            if self._target_tree is not None and len(source) >= self.min_correspondences:
                # The target is the last scan the gate let in (the previous one when it lets in every scan).
                result = icp(
                    source,
                    self._target_tree,
                    invert(self._target_gate.last) @ predicted,
                    max_correspondence_distance=self.max_correspondence_distance,
                    max_iterations=self.max_iterations,
                    convergence_threshold=self.convergence_threshold,
                    min_correspondences=self.min_correspondences,
                    target_normals=self._target_normals,
                    degeneracy_ratio=self.degeneracy_ratio,
                )
                self.last_result = result
                if result.inliers >= self.min_correspondences:
                    registered = self._target_gate.last @ result.transform
                    if self.planar:
                        registered = planar_pose(predicted, registered)
                    pose, self.last_registration = self._gate.judge(predicted, registered, prior, result.degenerate)
            # Re-orthonormalised every frame: invert() transposes the rotation, so a rounding error left in
            # the pose feeds back through invert(target) @ predicted and doubles every few frames (it
            # passed 1e-3, a non-rigid pose, after 25 scan-to-scan point-to-point frames).
            pose = rigid_transform(pose)
            self._last_motion = invert(self._pose) @ pose
            self._pose = pose
        # An empty scan (everything removed) keeps the previous target.
        if self._target_gate.due(self._pose) and len(source) >= self.min_correspondences:
            self._target_gate.take(self._pose)
            target = (
                source
                if self.target_voxel_size == self.voxel_size
                else registered[voxel_downsample_indices(registered, self.target_voxel_size)].astype(np.float64)
            )
            self._target_tree = cKDTree(target)
            if self.metric == "point-to-plane":
                self._target_normals = estimate_normals(target, self._target_tree, neighbours=20, min_planarity=0.3)
        self._map.add(points, self._pose)
        return self._pose.copy()

    def map_points(self) -> np.ndarray:
        return self._map.points()


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "the paper's ICP, scan to (key)scan, odometry as initial guess: point-to-plane or point-to-point (eq. 1)"


@hookimpl
def dynfilter_providers():
    """The backend ``simple-icp``: its factory, description and options."""
    return [Provider("backend", NAME, SimpleICP, DESCRIPTION, SimpleICPParams)]
