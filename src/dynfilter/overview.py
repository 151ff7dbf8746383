"""Observer leaving something to look at after every run, without a viewer.

In the run folder, at the end of the run (also an interrupted one):

``overview.png``
    The map from above (grey), the estimated trajectory (green), the ground-truth
    trajectory when the sensor knows it (black, dashed) and the removed points of every
    frame in the map frame, coloured by ground-truth object where the sensor knows
    which object a point belongs to (red otherwise). ``[output] overview = false``
    switches it off.
``gt.tum``
    When the sensor has ground-truth poses: the true ``T_map_lidar`` of the same frames,
    with the same timestamps as ``trajectory.tum``, so ``evo_ape tum gt.tum trajectory.tum``
    gives the ATE RMSE that ``metrics.json`` holds (unaligned, both in the map frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .hookspecs import hookimpl
from .outputs import GT_TRAJECTORY_FILE, OVERVIEW_FILE, atomic_path, write_trajectory
from .pointcloud import column_max, column_min

__all__ = ["OverviewObserver", "OVERVIEW_FILE", "GT_TRAJECTORY_FILE", "draw_overview"]

#: Removed points kept for the picture (every frame's, thinned evenly once there are more).
MAX_REMOVED_POINTS = 200_000
#: Map points drawn (thinned evenly beyond).
MAX_MAP_POINTS = 400_000
#: The figure's resolution (dots per inch), width and fixed margins (inches: tick labels and title;
#: the legend on the right).
DPI = 120
FIGURE_WIDTH_IN = 10.0
LEFT_IN, RIGHT_IN, BOTTOM_IN, TOP_IN = 0.8, 1.9, 0.55, 0.4
MAP_GREY = (0.6, 0.6, 0.6, 1.0)
#: Points farther from the origin than this (m, along an axis) are not drawn.
DRAWN_LIMIT_M = 1e15
OBJECT_COLOURS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


class OverviewObserver:
    def __init__(self, output_dir: Path, options: dict):
        self.output_dir = Path(output_dir)
        self.draw = bool(options.get("overview", True))
        self.timestamps: list[float] = []
        self.positions: list[np.ndarray] = []
        self.truth_timestamps: list[float] = []
        self.truth_poses: list[np.ndarray] = []
        self._removed: list[np.ndarray] = []  # map-frame points
        self._removed_ids: list[np.ndarray] = []  # their ground-truth object ids (-1: not known)
        self._removed_count = 0
        self._keep_every = 1  # every k-th removed point is kept, k doubling as they pile up

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        frame, pose = result.frame, np.asarray(result.pose)
        self.timestamps.append(float(frame.timestamp))
        self.positions.append(pose[:3, 3].copy())
        truth = frame.ground_truth
        if truth is not None and truth.pose is not None:
            self.truth_timestamps.append(float(frame.timestamp))
            self.truth_poses.append(np.array(truth.pose, dtype=np.float64))
        if self.draw:
            self._add_removed(frame, result.removal.removed, pose)

    def _add_removed(self, frame, removed: np.ndarray, pose: np.ndarray) -> None:
        removed = removed[:: self._keep_every]
        if not len(removed):
            return
        points = frame.points[removed].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        ids = np.full(len(removed), -1, dtype=np.int64)
        truth = frame.ground_truth
        if truth is not None and truth.point_instance_ids is not None:
            ids = np.asarray(truth.point_instance_ids)[removed].astype(np.int64)
        self._removed.append(points.astype(np.float32))
        self._removed_ids.append(ids)
        self._removed_count += len(points)
        if self._removed_count > MAX_REMOVED_POINTS:  # halve what is kept, and keep half as many from now on
            self._removed = [p[::2] for p in self._removed]
            self._removed_ids = [i[::2] for i in self._removed_ids]
            self._removed_count = sum(len(p) for p in self._removed)
            self._keep_every *= 2

    @hookimpl
    def dynfilter_run_finished(self, run, summary, interrupted) -> None:
        if self.truth_poses:
            write_trajectory(self.output_dir / GT_TRAJECTORY_FILE, self.truth_timestamps, self.truth_poses)
        if not self.draw or not self.positions:
            return
        removed = np.concatenate(self._removed) if self._removed else np.empty((0, 3), np.float32)
        ids = np.concatenate(self._removed_ids) if self._removed_ids else np.empty(0, np.int64)
        truth = np.array([pose[:3, 3] for pose in self.truth_poses]).reshape(-1, 3)
        draw_overview(
            self.output_dir / OVERVIEW_FILE,
            np.asarray(run.current_map()),
            np.array(self.positions),
            truth,
            removed,
            ids,
            title=_title(summary),
        )


def _title(summary: dict) -> str:
    sensor = summary.get("plugins", {}).get("sensor", {}).get("name", "")
    return (
        f"{sensor}: {summary['frames']} frames, {summary['points_removed']} points removed"
        f"{'' if summary.get('complete', True) else ' (interrupted)'}"
    )


def draw_overview(
    path: Path,
    map_points: np.ndarray,
    estimated: np.ndarray,
    truth: np.ndarray,
    removed: np.ndarray,
    removed_ids: np.ndarray,
    *,
    title: str = "",
) -> None:
    """The top view (x right, y up, metres, equal axes) as a PNG at ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    removed, removed_ids = np.asarray(removed), np.asarray(removed_ids)
    if len(removed_ids) != len(removed):
        raise ValueError(f"removed_ids: {len(removed_ids)} ids for {len(removed)} removed points")
    map_xy = _finite_xy(map_points, "map_points", MAX_MAP_POINTS)
    others = {"estimated": estimated, "truth": truth, "removed": removed}
    shown = [xy for xy in (map_xy, *(_finite_xy(points, name) for name, points in others.items())) if len(xy)]
    low = np.min([column_min(xy) for xy in shown], axis=0) if shown else np.zeros(2)
    high = np.max([column_max(xy) for xy in shown], axis=0) if shown else np.ones(2)
    span = high - low
    # The figure takes the map's shape (a corridor is long and thin), within sensible bounds.
    height = float(np.clip(9.0 * (span[1] + 1.0) / (span[0] + 1.0) + 1.5, 3.5, 10.0))
    figure = Figure(figsize=(FIGURE_WIDTH_IN, height), dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    if len(map_xy):
        axes_inches = (FIGURE_WIDTH_IN - LEFT_IN - RIGHT_IN, height - BOTTOM_IN - TOP_IN)
        _draw_occupancy(axes, map_xy, (axes_inches[0] * DPI, axes_inches[1] * DPI))
    if len(removed):
        objects = removed_ids > 0  # a ground-truth dynamic object (STATIC_ID is 0; -1: not known)
        if objects.any():
            # One colour per object, cycling through tab10 without its green, red and grey (taken above).
            colours = np.array(OBJECT_COLOURS)[removed_ids[objects] % len(OBJECT_COLOURS)]
            axes.scatter(
                removed[objects, 0],
                removed[objects, 1],
                s=1.0,
                c=colours,
                linewidths=0,
                rasterized=True,
                label="removed, by true object",
            )
        others = ~objects
        if others.any():
            label = "removed, truly static" if (removed_ids[others] == 0).all() else "removed"
            axes.scatter(
                removed[others, 0], removed[others, 1], s=1.0, c="tab:red", linewidths=0, rasterized=True, label=label
            )
    if len(truth):
        axes.plot(truth[:, 0], truth[:, 1], "--", color="black", linewidth=1.2, label="ground truth")
    axes.plot(estimated[:, 0], estimated[:, 1], "-", color="tab:green", linewidth=1.6, label="estimated")
    axes.plot(estimated[:1, 0], estimated[:1, 1], "o", color="tab:green", markersize=5)
    axes.set_aspect("equal", adjustable="datalim")
    axes.set_xlabel("x (m, map frame)")
    axes.set_ylabel("y (m)")
    axes.set_title(title, fontsize=10)
    # Beside the axes, never over the map: loc="best" tests every scattered point (0.35 s on 120 frames).
    axes.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, markerscale=6)
    axes.grid(True, linewidth=0.3)
    # Fixed margins instead of tight_layout, which draws the whole figure once more to measure them.
    figure.subplots_adjust(
        left=LEFT_IN / FIGURE_WIDTH_IN,
        right=1.0 - RIGHT_IN / FIGURE_WIDTH_IN,
        bottom=BOTTOM_IN / height,
        top=1.0 - TOP_IN / height,
    )
    with atomic_path(Path(path)) as temporary:
        # zlib level 1: half the default level's encoding time (40 against 80 ms at 1200 x 1200); the
        # occupancy picture is still smaller than the scatter-drawn one was at the default level
        figure.savefig(temporary, format="png", pil_kwargs={"compress_level": 1})


def _finite_xy(points: np.ndarray, name: str, most: int | None = None) -> np.ndarray:
    """The x/y columns (float64) of the drawable N x 3 (or wider: x y z first) points, thinned evenly to
    at most about ``most``; ValueError naming ``name`` for another shape."""
    points = np.asarray(points)
    if points.size == 0:
        return np.empty((0, 2))
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"{name}: expected N x 3 points (x y z first), got an array of shape {points.shape}")
    if most is not None:
        points = points[:: max(1, len(points) // most)]
    xy = points[:, :2].astype(np.float64)
    # Finite and within 1e15 m (a point at 1e308 would overflow the picture's arithmetic); the row-wise
    # test costs 17 ms on 0.5 M points, so only when some value fails.
    if not (np.abs(xy) <= DRAWN_LIMIT_M).all():
        xy = xy[(np.abs(xy) <= DRAWN_LIMIT_M).all(axis=1)]
    return xy


def _draw_occupancy(axes, map_xy: np.ndarray, axes_pixels: tuple[float, float]) -> None:
    """The map as an occupancy image (grey where a point falls, about one cell per screen pixel).

    One image instead of one marker per point: the same picture at this size, for a fraction of
    the time matplotlib takes to draw hundreds of thousands of markers.
    """
    low = column_min(map_xy)
    span = np.maximum(column_max(map_xy) - low, 1e-3)
    # The axes keep equal scales: the side with fewer pixels per metre sets the cell.
    cell = float(max(span[0] / axes_pixels[0], span[1] / axes_pixels[1]))
    rows, columns = (np.floor(span / cell).astype(np.int64) + 1)[::-1].tolist()
    column = np.minimum(((map_xy[:, 0] - low[0]) / cell).astype(np.int64), columns - 1)
    row = np.minimum(((map_xy[:, 1] - low[1]) / cell).astype(np.int64), rows - 1)
    occupied = np.zeros(rows * columns, dtype=bool)
    occupied[row * columns + column] = True
    image = np.zeros((rows, columns, 4), dtype=np.uint8)  # transparent where empty
    image[occupied.reshape(rows, columns)] = np.round(np.array(MAP_GREY) * 255).astype(np.uint8)
    extent = (low[0], low[0] + columns * cell, low[1], low[1] + rows * cell)
    axes.imshow(image, origin="lower", extent=extent, interpolation="nearest", zorder=0)
    axes.plot([], [], "s", color=MAP_GREY[:3], markersize=1, label="map")  # the legend's entry (x markerscale)
