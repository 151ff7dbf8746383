"""Backend ``open3d``: Open3D registration, scan to local map, with optional pose-graph loop closure.

Front end (odometry)
    Each scan is registered against a voxelized local map (``local_map_voxel_size``,
    only points within ``local_map_radius`` of the robot are kept, so it is
    bounded) with Open3D's point-to-plane ICP or generalized ICP (``method``),
    coarse to fine over ``voxel_sizes`` (each level: scan and local map downsampled
    to that voxel, correspondences up to ``correspondence_factor`` voxels). The
    initial guess is the previous pose times the odometry prior, or times the last
    estimated motion (constant velocity) without a prior.

Height band and degenerate directions
    Only the points with LiDAR-frame z in ``registration_z_range`` are registered (the
    local map and the map get every point), and after the finest level the translation
    directions the matched target normals leave unconstrained (``degeneracy_ratio``)
    keep the prediction's value. In a bare corridor the floor's and ceiling's rings, which
    look the same wherever the robot is, otherwise pull point to plane towards zero
    motion (tests/test_backend_open3d.py: 2.9 m behind after 2.9 m), and nothing else
    fixes the position along it. The figures that chose the defaults are in
    ``bench_results/heldout.json`` and the commit that set them.

Deskewing
    With ``point_times`` each scan is first moved to the LiDAR frame at the scan's
    timestamp (:func:`~._common.deskew`), the motion during the sweep being the
    odometry prior or, without one, the last estimated motion.

Back end (``loop_closure = true``)
    A keyframe is made every ``keyframe_distance`` metres (or ``keyframe_angle_deg``)
    and becomes a node of an ``o3d.pipelines.registration.PoseGraph``; consecutive
    keyframes are joined by odometry edges, each with the information matrix of its
    two clouds. The scans between two keyframes are merged into the earlier
    keyframe's submap. When a keyframe is made, old keyframes (at least
    ``loop_min_gap`` keyframes back) within ``loop_search_radius`` are loop
    candidates, once the robot has been farther from them than ``local_map_radius``.
    Until then their points are still in the front end's local map, so a revisit is
    tracked already, and a loop edge would add only the loop check's own error
    (measured on ``long`` driven out and back, 1,300 frames: 81 such edges, off by
    up to 4.5 cm along the corridor, pulled the graph 9 cm off, and in the final
    turn the front end lost its yaw; ATE 0.37 m against 0.004 without loops). A
    candidate is verified by ICP of the two submaps and accepted when its fitness
    reaches ``loop_min_fitness``. Accepted loops trigger
    ``global_optimization`` (Levenberg-Marquardt, edge pruning); the front end is
    then moved onto the optimised graph (its local map is rebuilt from the submaps
    near it, at their optimised poses), so poses returned by ``register`` are the
    optimised ones at that time, and ``map_points`` rebuilds the map from the
    submaps at their optimised keyframe poses.

``planar = true`` keeps only the x, y and yaw of the front end's correction of the
prediction (:func:`~._common.planar_pose`), and of each loop edge's correction of
its guess, so the optimised graph stays level too.

Without loop closure the map is every scan at its front-end pose
(:class:`~._common.AccumulatedMap`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from dynfilter.api import (
    Provider,
    UserError,
    VoxelMap,
    hookimpl,
    invert,
    native_points,
    o3d,
    option,
    transform_points,
    voxel_downsample_indices,
)

from ._common import (
    AccumulatedMap,
    DeskewParams,
    ScanMatcherParams,
    TargetUpdateGate,
    check_height_band,
    check_ranges,
    checked_deskewed_scan,
    height_band_option,
    in_height_band,
    native_pose,
    planar_enabled,
    planar_pose,
)
from ._gate import ConsistencyGate, predicted_report

__all__ = ["Open3DBackend", "Open3DParams"]

NAME = "open3d"
reg = o3d.lazy("pipelines.registration")


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(native_points(points)))


class _Keyframe:
    """A pose-graph node: its pose, its submap (keyframe frame) and a cloud for loop checks."""

    __slots__ = ("pose", "submap", "left_local_map", "_check_cloud")

    def __init__(self, pose: np.ndarray, voxel_size: float):
        self.pose = pose
        self.submap = VoxelMap(voxel_size)
        #: The robot has since been farther from it than the local map reaches.
        self.left_local_map = False
        self._check_cloud = None

    def check_cloud(self, voxel_size: float) -> o3d.geometry.PointCloud:
        if self._check_cloud is None:
            cloud = _cloud(self.submap.points()).voxel_down_sample(voxel_size)
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel_size * 3, max_nn=20))
            self._check_cloud = cloud
        return self._check_cloud


def _positive_voxels(voxel_sizes) -> str | None:
    return None if voxel_sizes and all(v > 0 for v in voxel_sizes) else "expected one or more positive voxel sizes, m"


@dataclass(frozen=True)
class Open3DParams(ScanMatcherParams, DeskewParams):
    method: Literal["point-to-plane", "gicp"] = option("point-to-plane", "registration error")
    voxel_sizes: list[float] = option(
        [0.3, 0.1], "voxel sizes of the multi-scale registration, m (coarse to fine)", check=_positive_voxels
    )
    correspondence_factor: float = option(3.0, "max correspondence distance, in voxels of the level", min=0.1)
    max_iterations: int = option(20, "ICP iterations per level", min=1)
    local_map_voxel_size: float = option(0.1, "voxel size of the local map, m", min=0.01)
    local_map_radius: float = option(25.0, "local map keeps points within this radius of the robot, m", min=1.0)
    target_refresh_distance: float = option(
        0.3,
        "point-to-plane: the target is re-prepared from the local map after moving this far, m (gicp: every scan)",
        min=0.0,
    )
    covariance_radius: float = option(1.0, "gicp: neighbourhood radius of the point covariances, m", min=0.01)
    max_range: float = option(30.0, "points farther away are not used, m", min=0.1)
    min_range: float = option(0.3, "points closer are not used, m", min=0.0)
    loop_closure: bool = option(False, "keyframe pose graph with loop closure (SLAM, not only odometry)")
    keyframe_distance: float = option(1.0, "a keyframe every this many metres", min=0.01)
    keyframe_angle_deg: float = option(15.0, "... or every this many degrees of rotation", min=0.1)
    loop_search_radius: float = option(3.0, "old keyframes within this distance are loop candidates, m", min=0.0)
    loop_min_gap: int = option(10, "loop candidates are at least this many keyframes old", min=1)
    loop_min_fitness: float = option(0.6, "ICP fitness (inlier fraction) a loop must reach", min=0.0, max=1.0)
    loop_voxel_size: float = option(0.1, "voxel size of the clouds loops are verified with, m", min=0.01)
    deskew: bool = option(True, "undo motion skew with point_times (odometry prior or constant velocity)")
    # Only with planar: there the LiDAR is level, so its z is height, and z, roll and pitch stay the
    # prediction's. Free in 6 DoF, point to plane on walls alone loses pitch (the synthetic corridor of
    # tests/test_backend_open3d.py: ATE 0.004 -> 0.119 m with the band).
    registration_z_range: list[float] = height_band_option(
        [-0.5, 1.3], "; used with planar only (a level LiDAR; free in 6 DoF the walls alone leave pitch open)"
    )
    degeneracy_ratio: float = option(
        0.02,
        "point to plane: translation directions whose eigenvalue of the matched normals' sum n n^T is below "
        "this fraction of the largest are degenerate (a corridor's axis) and stay at the prediction (0: off)",
        min=0.0,
        max=1.0,
    )


class Open3DBackend:
    """Scan-to-local-map ICP/GICP (multi-scale) with an optional pose graph."""

    def __init__(self, params: Open3DParams | None = None):
        p = params or Open3DParams()
        self.method = p.method
        self.voxel_sizes = sorted(p.voxel_sizes, reverse=True)  # coarse to fine
        if _positive_voxels(self.voxel_sizes):
            raise UserError(f"backend {NAME!r}: voxel_sizes must be positive, got {self.voxel_sizes}")
        self.correspondence_factor = p.correspondence_factor
        self.max_iterations = p.max_iterations
        self.local_map_voxel_size = p.local_map_voxel_size
        self.local_map_radius = p.local_map_radius
        self.target_refresh_distance = p.target_refresh_distance
        self.covariance_radius = p.covariance_radius
        check_ranges(p.min_range, p.max_range, NAME)
        self.max_range, self.min_range = p.max_range, p.min_range
        self.loop_closure = p.loop_closure
        self.loop_search_radius, self.loop_min_gap = p.loop_search_radius, p.loop_min_gap
        self.loop_min_fitness, self.loop_voxel_size = p.loop_min_fitness, p.loop_voxel_size
        self.map_voxel_size = p.map_voxel_size
        self.deskew = p.deskew
        self.degeneracy_ratio = p.degeneracy_ratio
        self.planar = planar_enabled(p.planar)
        band = check_height_band(p.registration_z_range, NAME)
        self.height_band = band if self.planar else None
        self._keyframe_gate = TargetUpdateGate(p.keyframe_distance, p.keyframe_angle_deg)
        self._gate = ConsistencyGate(p)
        #: What scan matching did with the last scan (:class:`dynfilter.types.RegistrationReport`).
        self.last_registration = None
        self.deskew_max_speed, self.deskew_max_turn_rate_deg = p.deskew_max_speed, p.deskew_max_turn_rate_deg
        self._map = AccumulatedMap(p.map_voxel_size, p.map_max_points)
        self._map_stale = False
        self._local = np.empty((0, 3), dtype=np.float32)  # map frame
        self._local_stale = False  # loops moved the keyframes: rebuild _local from their submaps
        self._pose: np.ndarray | None = None
        self._last_motion = np.eye(4)
        self._keyframes: list[_Keyframe] = []
        self._graph = reg.PoseGraph()
        #: Accepted loop closures as (old keyframe, new keyframe) indices.
        self.loops: list[tuple[int, int]] = []
        self._target_cache: list[o3d.geometry.PointCloud] = []
        self._target_origin: np.ndarray | None = None
        self._frames_since_target = 0
        self.last_fitness = float("nan")
        #: Translation directions the last registration left at the prediction (degenerate).
        self.last_degenerate = 0

    # ---- front end -------------------------------------------------------------------

    def _estimation(self):
        if self.method == "gicp":
            return reg.TransformationEstimationForGeneralizedICP()
        return reg.TransformationEstimationPointToPlane()

    def _prepare(self, points: np.ndarray, voxel: float, target: bool = True) -> o3d.geometry.PointCloud:
        cloud = _cloud(points).voxel_down_sample(voxel)
        if self.method != "gicp" and not target:
            return cloud  # point to plane needs the target's normals only
        if self.method == "gicp":
            # A single scan's neighbourhoods are LiDAR rings (lines); GICP needs them
            # wide enough to span several rings or its plane model slides along them.
            cloud.estimate_covariances(
                o3d.geometry.KDTreeSearchParamHybrid(radius=max(voxel * 2.5, self.covariance_radius), max_nn=40)
            )
        else:
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 2.5, max_nn=20))
        return cloud

    def _targets(self, pose: np.ndarray) -> list[o3d.geometry.PointCloud]:
        """The local map prepared for each level, rebuilt after the robot moved ``target_refresh_distance``.

        Preparing the local map (downsampling, normals) costs more than aligning to
        it, and for point-to-plane a target a few scans old is as good a reference.
        GICP is not (measured: 5 cm instead of 1 cm ATE on the test corridor), so with
        ``method = "gicp"`` the target is prepared afresh for every scan.
        """
        self._frames_since_target += 1
        moved = np.inf if self._target_origin is None else np.linalg.norm(pose[:3, 3] - self._target_origin)
        refresh = 0.0 if self.method == "gicp" else self.target_refresh_distance
        if moved >= refresh or self._frames_since_target >= 10 or not self._target_cache:
            self._target_cache = [
                self._prepare(self._local, max(v, self.local_map_voxel_size)) for v in self.voxel_sizes
            ]
            self._target_origin, self._frames_since_target = pose[:3, 3].copy(), 0
        return self._target_cache

    def _register_to_local_map(self, points: np.ndarray, guess: np.ndarray) -> np.ndarray:
        transform = native_pose(guess)
        criteria = reg.ICPConvergenceCriteria(
            relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=self.max_iterations
        )
        finest = None  # the last level's result and target
        for voxel, target in zip(self.voxel_sizes, self._targets(guess)):
            source = self._prepare(points, voxel, target=False)
            if len(source.points) < 10 or len(target.points) < 10:
                continue
            distance = self.correspondence_factor * voxel
            if self.method == "gicp":
                result = reg.registration_generalized_icp(
                    source, target, distance, transform, self._estimation(), criteria
                )
            else:
                result = reg.registration_icp(source, target, distance, transform, self._estimation(), criteria)
            if result.fitness > 0:
                transform, self.last_fitness = native_pose(result.transformation), result.fitness
                finest = (result, target)
        transform = np.asarray(transform, dtype=np.float64)
        self.last_degenerate = 0
        if self.degeneracy_ratio > 0 and finest is not None:
            axes = self._degenerate_axes(*finest)
            self.last_degenerate = axes.shape[1]
            if self.last_degenerate:  # along them the pose stays the prediction's (the odometry prior)
                transform[:3, 3] -= axes @ (axes.T @ (transform[:3, 3] - guess[:3, 3]))
        return transform

    def _degenerate_axes(self, result, target: o3d.geometry.PointCloud) -> np.ndarray:
        """The map-frame translation directions the last registration's correspondences leave
        unconstrained (3 x k unit vectors; k = 0 when all three are constrained).

        Point to plane constrains a translation along ``v`` through ``sum (n . v)^2`` over the
        matched target normals ``n``: the translation block of its ``J^T J``, as simple-icp's
        :func:`~.simple_icp.constrained_basis` tests it (after Zhang, Kaess and Singh, 2016).
        Its eigenvectors whose eigenvalue is below ``degeneracy_ratio`` of the largest are
        degenerate (a featureless corridor's axis). Open3D's own
        ``get_information_matrix_from_point_clouds`` cannot say this: it is the point-to-point
        information, whose translation block is the correspondence count times the identity.
        GICP targets carry covariances, not normals: nothing is tested then.
        """
        pairs = np.asarray(result.correspondence_set)
        if not target.has_normals() or len(pairs) < 10:
            return np.empty((3, 0))
        normals = np.asarray(target.normals)[pairs[:, 1]]
        values, vectors = np.linalg.eigh(normals.T @ normals)
        return vectors[:, values < self.degeneracy_ratio * values.max()]

    def _update_local_map(self, points: np.ndarray, pose: np.ndarray) -> None:
        new = transform_points(pose, points[voxel_downsample_indices(points, self.local_map_voxel_size)])
        merged = np.concatenate([self._local, new])
        merged = merged[voxel_downsample_indices(merged, self.local_map_voxel_size)]
        near = np.linalg.norm(merged - pose[:3, 3].astype(np.float32), axis=1) <= self.local_map_radius
        self._local = merged[near]

    # ---- back end --------------------------------------------------------------------

    def _add_keyframe(self, pose: np.ndarray) -> None:
        for old in self._keyframes:
            if not old.left_local_map and np.linalg.norm(old.pose[:3, 3] - pose[:3, 3]) > self.local_map_radius:
                old.left_local_map = True
        self._keyframe_gate.take(pose)
        keyframe = _Keyframe(pose.copy(), self.map_voxel_size)
        self._graph.nodes.append(reg.PoseGraphNode(pose.copy()))
        if self._keyframes:
            previous = self._keyframes[-1]
            index = len(self._keyframes)
            edge = invert(pose) @ previous.pose  # T_new_previous: previous node -> new node
            self._graph.edges.append(
                reg.PoseGraphEdge(index - 1, index, edge, self._odometry_information(previous), uncertain=False)
            )
        self._keyframes.append(keyframe)

    def _odometry_information(self, keyframe: _Keyframe) -> np.ndarray:
        cloud = keyframe.check_cloud(self.loop_voxel_size)
        if len(cloud.points) < 10:
            return np.eye(6)
        return reg.get_information_matrix_from_point_clouds(cloud, cloud, self.loop_voxel_size * 1.5, np.eye(4))

    def _close_loops(self) -> bool:
        """Look for loops from the newest completed keyframe; optimise the graph when one is found."""
        if len(self._keyframes) < self.loop_min_gap + 2:
            return False
        new_index = len(self._keyframes) - 2  # its submap is complete
        new = self._keyframes[new_index]
        # Only keyframes the local map has lost: while their points are in it, the front
        # end registers against them already, and a loop edge adds only its own error.
        positions = np.array(
            [
                k.pose[:3, 3] if k.left_local_map else np.full(3, np.inf)
                for k in self._keyframes[: new_index - self.loop_min_gap + 1]
            ]
        )
        if len(positions) == 0:
            return False
        distance = np.linalg.norm(positions - new.pose[:3, 3], axis=1)
        found = False
        source = new.check_cloud(self.loop_voxel_size)
        for old_index in np.argsort(distance)[:3]:
            if distance[old_index] > self.loop_search_radius:
                break
            old = self._keyframes[old_index]
            target = old.check_cloud(self.loop_voxel_size)
            guess = invert(old.pose) @ new.pose  # T_old_new
            result = reg.registration_icp(
                source,
                target,
                self.loop_voxel_size * 3,
                guess,
                reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(max_iteration=50),
            )
            result = reg.registration_icp(
                source,
                target,
                self.loop_voxel_size * 1.5,
                result.transformation,
                reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(max_iteration=30),
            )
            if result.fitness < self.loop_min_fitness:
                continue
            # A planar front end keeps its nodes level; a loop edge that tilted them would
            # hand the tilt back to the front end, which then holds it (planar_pose).
            loop = planar_pose(guess, result.transformation) if self.planar else result.transformation
            information = reg.get_information_matrix_from_point_clouds(source, target, self.loop_voxel_size * 1.5, loop)
            self._graph.edges.append(
                reg.PoseGraphEdge(int(new_index), int(old_index), loop, information, uncertain=True)
            )
            self.loops.append((int(old_index), int(new_index)))
            found = True
        if found:
            self._optimise()
        return found

    def _optimise(self) -> None:
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=self.loop_voxel_size * 1.5,
            edge_prune_threshold=0.25,
            preference_loop_closure=1.0,
            reference_node=0,
        )
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(
                self._graph,
                reg.GlobalOptimizationLevenbergMarquardt(),
                reg.GlobalOptimizationConvergenceCriteria(),
                option,
            )
        latest = self._keyframes[-1]
        optimised_latest = np.asarray(self._graph.nodes[-1].pose)
        correction = optimised_latest @ invert(latest.pose)  # moves the front end onto the graph
        for keyframe, node in zip(self._keyframes, self._graph.nodes):
            keyframe.pose = np.asarray(node.pose).copy()
        self._keyframe_gate.take(self._keyframes[-1].pose)  # the next keyframe is measured from its optimised pose
        self._pose = correction @ self._pose
        self._local_stale = True  # rebuilt from the submaps once this scan is in its keyframe
        self._target_cache = []
        self._map_stale = True

    def _local_map_from_keyframes(self) -> np.ndarray:
        """The front end's local map rebuilt from the keyframes' submaps at their optimised poses.

        Moving the old local map as a whole by the newest keyframe's correction would
        leave its older part where the optimised graph says it is not.
        """
        centre = self._pose[:3, 3]
        reach = self.local_map_radius + self.max_range  # a submap holds points up to max_range from its keyframe
        parts = [
            transform_points(k.pose, k.submap.points())
            for k in self._keyframes
            if np.linalg.norm(k.pose[:3, 3] - centre) <= reach
        ]
        merged = np.concatenate(parts).astype(np.float32) if parts else np.empty((0, 3), np.float32)
        merged = merged[voxel_downsample_indices(merged, self.local_map_voxel_size)]
        return merged[np.linalg.norm(merged - centre.astype(np.float32), axis=1) <= self.local_map_radius]

    # ---- Backend interface -------------------------------------------------------------

    def register(self, points, *, point_times=None, motion_prior=None) -> np.ndarray:
        points, prior = checked_deskewed_scan(self, NAME, points, point_times, motion_prior)
        if self._pose is None:
            pose = np.eye(4)
        else:
            guess = native_pose(self._pose @ (prior if prior is not None else self._last_motion))
            banded = in_height_band(points, self.height_band)  # the local map and the map still get every point
            if len(banded) >= 10 and len(self._local) >= 10:
                registered = self._register_to_local_map(banded, guess)
                if self.planar:
                    registered = planar_pose(guess, registered)
                pose, self.last_registration = self._gate.judge(guess, registered, prior, self.last_degenerate)
            else:
                pose, self.last_registration = guess, predicted_report()
            self._last_motion = invert(self._pose) @ pose
        self._pose = pose
        self._update_local_map(points, pose)
        if self.loop_closure:
            if self._keyframe_gate.due(pose):
                self._add_keyframe(pose)
                self._close_loops()
            keyframe = self._keyframes[-1]
            keyframe.submap.insert(transform_points(invert(keyframe.pose) @ self._pose, points))
            keyframe._check_cloud = None
            if self._local_stale:
                self._local, self._local_stale = self._local_map_from_keyframes(), False
        if not self._map_stale:
            self._map.add(points, self._pose)
        return self._pose.copy()

    def map_points(self) -> np.ndarray:
        if self._map_stale:  # loops moved the keyframes: rebuild from the submaps
            self._map.clear()
            for keyframe in self._keyframes:
                self._map.add_map_points(
                    transform_points(keyframe.pose, keyframe.submap.points()), keyframe.pose[:3, 3]
                )
            self._map_stale = False
        return self._map.points()


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "Open3D: multi-scale point-to-plane ICP or GICP against a local map, optional pose-graph loop closure"


@hookimpl
def dynfilter_providers():
    """The backend ``open3d``: its factory, description and options."""
    return [Provider("backend", NAME, Open3DBackend, DESCRIPTION, Open3DParams)]
