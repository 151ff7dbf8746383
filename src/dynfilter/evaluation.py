"""Evaluation against ground truth: removal per point, trajectory, and the paper's map error.

Removal (the DynamicMap benchmark's terms): a LiDAR point is *dynamic* when its
ground-truth instance id is not ``STATIC_ID``. Recall (DA, dynamic accuracy) is
the fraction of dynamic points removed; precision the fraction of removed points
that are dynamic; static preservation (SA) the fraction of static points kept.
Each is split into points inside any camera's view and outside all of them.

Trajectory: ATE RMSE (translation, unaligned: estimate and ground truth share the
map frame, the LiDAR frame of frame 0) and RPE between consecutive frames.

Map: the paper's map error is the mean distance from each map point to the true
static map; we also give the fraction of map points farther than 0.2 m from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .frame_source import FrameSource
from .geometry import invert, rotation_angle_deg
from .hookspecs import hookimpl
from .outputs import METRICS_FILE, write_json
from .projection import in_view_mask
from .types import STATIC_ID, Frame

__all__ = [
    "RemovalCounts",
    "MetricsObserver",
    "assemble_metrics",
    "evaluate_run",
    "format_metrics",
    "trajectory_errors",
    "map_errors",
    "MAP_OUTLIER_DISTANCE",
]

MAP_OUTLIER_DISTANCE = 0.2


@dataclass
class _Counts:
    dynamic: int = 0
    dynamic_removed: int = 0
    static: int = 0
    static_removed: int = 0

    def add(self, dynamic: np.ndarray, removed: np.ndarray) -> None:
        self.dynamic += int(dynamic.sum())
        self.dynamic_removed += int((dynamic & removed).sum())
        self.static += int((~dynamic).sum())
        self.static_removed += int((~dynamic & removed).sum())

    def scores(self) -> dict:
        removed = self.dynamic_removed + self.static_removed
        return {
            "recall": _ratio(self.dynamic_removed, self.dynamic),
            "precision": _ratio(self.dynamic_removed, removed),
            "static_preservation": _ratio(self.static - self.static_removed, self.static),
            "dynamic_points": self.dynamic,
            "dynamic_removed": self.dynamic_removed,
            "static_points": self.static,
            "static_removed": self.static_removed,
        }


def _ratio(numerator: int, denominator: int) -> float | None:
    return None if denominator == 0 else numerator / denominator


@dataclass
class RemovalCounts:
    """Per-point removal counts accumulated over frames, in and out of the cameras' view."""

    overall: _Counts = field(default_factory=_Counts)
    in_view: _Counts = field(default_factory=_Counts)
    out_of_view: _Counts = field(default_factory=_Counts)
    frames: int = 0
    per_class: dict = field(default_factory=dict)

    def add(self, frame: Frame, removed_indices: np.ndarray) -> None:
        """Count one frame; frames without per-point ground truth are ignored."""
        truth = frame.ground_truth
        if truth is None or truth.point_instance_ids is None:
            return
        ids = np.asarray(truth.point_instance_ids)
        dynamic = ids != STATIC_ID
        removed = np.zeros(len(ids), dtype=bool)
        removed[np.asarray(removed_indices, dtype=np.int64)] = True
        visible = in_view_mask(frame.points, frame.cameras)
        self.frames += 1
        self.overall.add(dynamic, removed)
        self.in_view.add(dynamic[visible], removed[visible])
        self.out_of_view.add(dynamic[~visible], removed[~visible])
        for instance_id, class_name in truth.instance_classes.items():
            mine = ids == instance_id
            if mine.any():
                counts = self.per_class.setdefault(class_name, _Counts())
                counts.dynamic += int(mine.sum())
                counts.dynamic_removed += int((mine & removed).sum())

    @property
    def has_data(self) -> bool:
        return self.frames > 0

    def scores(self) -> dict:
        return {
            "frames": self.frames,
            "overall": self.overall.scores(),
            "in_view": self.in_view.scores(),
            "out_of_view": self.out_of_view.scores(),
            "per_class_recall": {name: _ratio(c.dynamic_removed, c.dynamic) for name, c in self.per_class.items()},
            "dynamic_points_kept": self.overall.dynamic - self.overall.dynamic_removed,
        }


def trajectory_errors(estimated: list[np.ndarray], truth: list[np.ndarray]) -> dict:
    """ATE and RPE of estimated against ground-truth ``T_map_lidar`` poses (same length, same frames)."""
    if len(estimated) != len(truth) or not estimated:
        raise ValueError(f"need matching non-empty pose lists, got {len(estimated)} and {len(truth)}")
    est = np.stack(estimated)
    gt = np.stack(truth)
    translation_errors = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    # The map frame is the first LiDAR pose, level on a ground robot: x-y is the floor's plane.
    planar_errors = np.linalg.norm(est[:, :2, 3] - gt[:, :2, 3], axis=1)
    rotation_errors = [rotation_angle_deg(invert(g) @ e) for e, g in zip(est, gt)]
    rpe_t, rpe_r = [], []
    for k in range(1, len(est)):
        delta_est = invert(est[k - 1]) @ est[k]
        delta_gt = invert(gt[k - 1]) @ gt[k]
        error = invert(delta_gt) @ delta_est
        rpe_t.append(float(np.linalg.norm(error[:3, 3])))
        rpe_r.append(rotation_angle_deg(error))
    return {
        "ate_rmse_m": float(np.sqrt(np.mean(translation_errors**2))),
        "ate_xy_rmse_m": float(np.sqrt(np.mean(planar_errors**2))),
        "ate_z_rmse_m": float(np.sqrt(np.mean((est[:, 2, 3] - gt[:, 2, 3]) ** 2))),
        "ate_max_m": float(translation_errors.max()),
        "ate_rotation_mean_deg": float(np.mean(rotation_errors)),
        "rpe_translation_rmse_m": float(np.sqrt(np.mean(np.square(rpe_t)))) if rpe_t else 0.0,
        "rpe_rotation_mean_deg": float(np.mean(rpe_r)) if rpe_r else 0.0,
        "final_translation_error_m": float(translation_errors[-1]),
    }


def map_errors(map_points: np.ndarray, static_map: np.ndarray, outlier_distance: float = MAP_OUTLIER_DISTANCE) -> dict:
    """The paper's map error: mean distance from each map point to the true static map."""
    if len(map_points) == 0 or len(static_map) == 0:
        return {"map_error_mean_m": None, "map_outlier_fraction": None, "map_points": int(len(map_points))}
    distances, _ = cKDTree(static_map).query(map_points, k=1, workers=-1)
    return {
        "map_error_mean_m": float(distances.mean()),
        "map_error_median_m": float(np.median(distances)),
        "map_outlier_fraction": float((distances > outlier_distance).mean()),
        "map_points": int(len(map_points)),
    }


class MetricsObserver:
    """Observer scoring each frame against ground truth; writes ``metrics.json`` at the end.

    ``metrics`` holds the same dict once the run finished (the driver puts it into the
    summary from memory; the file is for the user and ``dynfilter eval``).
    """

    def __init__(self):
        self.metrics: dict = {}
        self.removal = RemovalCounts()
        self.estimated: list[np.ndarray] = []
        self.truth: list[np.ndarray] = []

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        self.removal.add(result.frame, result.removal.removed)
        truth = result.frame.ground_truth
        if truth is not None and truth.pose is not None:
            self.estimated.append(np.array(result.pose))
            self.truth.append(np.array(truth.pose))

    @hookimpl
    def dynfilter_run_finished(self, run, summary, interrupted) -> None:
        metrics = assemble_metrics(
            self.removal,
            self.estimated,
            self.truth,
            run.current_map() if run.static_map is not None else None,
            run.static_map,
        )
        if metrics:
            metrics["frames"] = summary["frames"]
            write_json(run.output_dir / METRICS_FILE, metrics)
        self.metrics = metrics


def assemble_metrics(
    removal: RemovalCounts,
    estimated: list[np.ndarray],
    truth: list[np.ndarray],
    map_points: np.ndarray | None,
    static_map: np.ndarray | None,
) -> dict:
    """All metrics there is ground truth for (an empty dict when there is none)."""
    metrics: dict = {}
    if removal.has_data:
        metrics["removal"] = removal.scores()
    if truth:
        metrics["trajectory"] = trajectory_errors(estimated, truth)
    if static_map is not None and map_points is not None:
        metrics["map"] = map_errors(map_points, static_map)
    return metrics


def evaluate_run(run_dir: Path) -> dict:
    """Score a finished (or interrupted) run folder against its sensor's ground truth.

    The sensor is rebuilt from the resolved config in ``summary.json`` and its frames
    replayed; the run's ``removed.npz``, ``trajectory.tum`` and map are scored with
    the same code the live :class:`MetricsObserver` uses. Writes ``metrics.json``.
    """
    from .config import validate_config
    from .errors import InputError
    from .outputs import REMOVED_FILE, TRAJECTORY_FILE
    from .run_folder import RunFolder

    folder = RunFolder(Path(run_dir))
    summary = folder.summary()
    config = summary["config"]
    sensor = validate_config({"sensor": config["sensor"]}).stages["sensor"].build()
    removed = folder.removed()
    _, poses = folder.trajectory()
    if len(poses) != len(removed):
        raise InputError(
            f"{folder.path}: {TRAJECTORY_FILE} has {len(poses)} poses but {REMOVED_FILE} has {len(removed)} frames"
        )
    pose_of = dict(zip(sorted(removed), poses))
    counts, estimated, truth = RemovalCounts(), [], []
    last = max(removed) if removed else -1
    for frame in FrameSource(sensor).frames():
        if frame.index > last:
            break
        if frame.index not in removed:
            continue
        counts.add(frame, removed[frame.index])
        if frame.ground_truth is not None and frame.ground_truth.pose is not None:
            estimated.append(pose_of[frame.index])
            truth.append(frame.ground_truth.pose)
    static_map = sensor.static_map() if hasattr(sensor, "static_map") else None
    map_format = config.get("output", {}).get("map_format", "ply")
    map_points = folder.map_points(map_format) if static_map is not None else None
    metrics = assemble_metrics(counts, estimated, truth, map_points, static_map)
    if metrics:
        metrics["frames"] = len(removed)
        write_json(folder.path / METRICS_FILE, metrics)
    return metrics


def format_metrics(metrics: dict) -> str:
    """The metrics as a small plain-text table."""

    def number(value, digits=3):
        return "-" if value is None else f"{value:.{digits}f}"

    lines = []
    removal = metrics.get("removal")
    if removal:
        lines.append(f"{'removal':<14}{'recall':>9}{'precision':>11}{'static kept':>13}{'dyn. pts':>10}")
        for part in ("in_view", "out_of_view", "overall"):
            scores = removal[part]
            lines.append(
                f"  {part:<12}{number(scores['recall']):>9}{number(scores['precision']):>11}"
                f"{number(scores['static_preservation'], 4):>13}{scores['dynamic_points']:>10}"
            )
    trajectory = metrics.get("trajectory")
    if trajectory:
        lines.append(
            f"trajectory    ATE RMSE {number(trajectory['ate_rmse_m'])} m "
            f"(x-y {number(trajectory.get('ate_xy_rmse_m'))}, z {number(trajectory.get('ate_z_rmse_m'))}), "
            f"RPE {number(trajectory['rpe_translation_rmse_m'])} m / "
            f"{number(trajectory['rpe_rotation_mean_deg'], 2)} deg per frame"
        )
    map_metrics = metrics.get("map")
    if map_metrics:
        lines.append(
            f"map           error {number(map_metrics['map_error_mean_m'])} m (mean), "
            f"{number(map_metrics['map_outlier_fraction'])} of {map_metrics['map_points']} points "
            f"> {MAP_OUTLIER_DISTANCE} m from the static map"
        )
    return "\n".join(lines) if lines else "no ground truth to evaluate against"
