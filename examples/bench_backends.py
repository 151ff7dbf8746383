"""Benchmark of the SLAM backends on the simulated corridor, with and without people removal.

For every backend (``odometry``, ``simple-icp`` -- the paper's ICP -- and its
point-to-plane variant, ``kiss-icp``, ``open3d`` with and without loop closure,
``small-gicp``, ``genz-icp``), with removal (detector ``ground-truth``, removal
``frustum``) and without (detector and removal ``none``), on the simulator's
``experiment-1``, ``experiment-2``, ``long`` and ``l-corridor``:

* ATE RMSE of the LiDAR poses against the ground truth (``dynfilter.evaluation.trajectory_errors``);
* the paper's map error: mean distance of the map's points to the true static map
  (``dynfilter.evaluation.map_errors``);
* people points left in the map: map voxels (``map_voxel_size``) holding a person's
  LiDAR point that reached the backend, placed at the backend's own pose;
* milliseconds per frame of ``register`` (median): wall-clock, and CPU time of the
  process (``time.process_time``, all its threads), which other processes on a
  shared machine inflate far less. Backends run one after the other, never at once.

How it runs: for each preset the real pipeline (``dynfilter.pipeline.run_pipeline``)
runs once with removal and the ``odometry`` backend; its ``removed.npz`` gives the
removed indices of every frame. Then the sensor is replayed once more (no images:
its LiDAR scans are bit-identical) and each frame's kept points (all points
without removal) go to every backend in lockstep, with the same motion prior and
point times the pipeline passes. The odometry backend's figures from both paths are
compared as a check that the lockstep loop feeds backends what the pipeline does.

Prints a table, writes JSON (``--out``, default ``bench_results/backends.json``) and
a PNG of the trajectories seen from above next to it. ``--quick`` runs 150 frames
of the long sequences instead of 600 / 500.

    python examples/bench_backends.py --quick
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from dynfilter.evaluation import map_errors, trajectory_errors
from dynfilter.geometry import invert, transform_points
from dynfilter.outputs import read_removed
from dynfilter.pipeline import run_pipeline
from dynfilter.pointcloud import voxel_keys
from dynfilter.config import build_provider as build

BACKENDS: dict[str, tuple[str, dict]] = {
    "odometry": ("odometry", {}),
    "simple-icp": ("simple-icp", {}),
    "simple-icp p2plane": ("simple-icp", {"metric": "point-to-plane"}),
    "kiss-icp": ("kiss-icp", {}),
    "open3d": ("open3d", {}),
    "open3d +loops": ("open3d", {"loop_closure": True}),
    "small-gicp": ("small-gicp", {}),
    "genz-icp": ("genz-icp", {}),
}
#: preset -> frames (None: the preset's own count), full and --quick.
PRESETS = {"experiment-1": (None, None), "experiment-2": (None, None), "long": (600, 150),
           "l-corridor": (500, 150)}
MODES = {
    "removal": {"detector": {"name": "ground-truth"}, "removal": {"name": "frustum"}},
    "none": {"detector": {"name": "none"}, "removal": {"name": "none"}},
}
MAP_VOXEL = 0.05


def sensor_table(preset: str, frames: int | None, cameras: int, **extra) -> dict:
    table = {"name": "simulated-corridor", "preset": preset, "cameras": cameras, **extra}
    if frames:
        table["frames"] = frames
    return table


def removal_pass(preset: str, frames: int | None, cameras: int, workdir: Path) -> tuple[dict, dict]:
    """The real pipeline with removal and the odometry backend: removed indices and its summary."""
    config = {"sensor": sensor_table(preset, frames, cameras), **MODES["removal"],
              "backend": {"name": "odometry"}, "rerun": {"enabled": False}}
    output = workdir / f"{preset}-removal-odometry"
    summary = run_pipeline(config, output_dir=output)
    return read_removed(output / "removed.npz"), summary


class Tracker:
    """One backend in one mode: its poses, timings and the people points it was given."""

    def __init__(self, label: str, mode: str):
        name, options = BACKENDS[label]
        self.label, self.mode = label, mode
        self.backend = build("backend", name, **options)
        self.poses: list[np.ndarray] = []
        self.times_ms: list[float] = []
        self.cpu_ms: list[float] = []
        self.people_keys: list[np.ndarray] = []

    def step(self, points, point_times, prior, people_points) -> None:
        start, cpu_start = time.perf_counter(), time.process_time()
        pose = np.asarray(self.backend.register(points, point_times=point_times, motion_prior=prior))
        self.cpu_ms.append((time.process_time() - cpu_start) * 1000.0)
        self.times_ms.append((time.perf_counter() - start) * 1000.0)
        self.poses.append(pose)
        if len(people_points):
            self.people_keys.append(np.unique(voxel_keys(transform_points(pose, people_points), MAP_VOXEL)))

    def result(self, truth: list[np.ndarray], static_map: np.ndarray) -> dict:
        map_points = self.backend.map_points()
        people = np.unique(np.concatenate(self.people_keys)) if self.people_keys else np.empty(0, np.int64)
        people_in_map = int(np.isin(voxel_keys(map_points, MAP_VOXEL), people).sum()) if len(map_points) else 0
        return {
            "backend": self.label, "mode": self.mode,
            "trajectory": trajectory_errors(self.poses, truth),
            "map": map_errors(map_points, static_map),
            "people_points_in_map": people_in_map,
            "ms_per_frame_median": float(np.median(self.times_ms)),
            "ms_per_frame_mean": float(np.mean(self.times_ms)),
            "cpu_ms_per_frame_median": float(np.median(self.cpu_ms)),
            "xy": [pose[:2, 3].tolist() for pose in self.poses],
        }


def lockstep_pass(preset: str, frames: int | None, cameras: int, removed: dict, labels: list[str]) -> dict:
    """Every backend, both modes, fed frame by frame from one replay of the sensor."""
    sensor = build("sensor", "simulated-corridor", **{k: v for k, v in sensor_table(
        preset, frames, cameras, render_images=False).items() if k != "name"})
    trackers = [Tracker(label, mode) for label in labels for mode in MODES]
    truth, previous = [], None
    for frame in sensor.frames():
        finite = np.isfinite(frame.points).all(axis=1)
        kept_by_mode = {"none": finite.copy(), "removal": finite.copy()}
        kept_by_mode["removal"][removed.get(frame.index, np.empty(0, np.int64))] = False
        people = frame.ground_truth.point_instance_ids != 0
        prior = None
        if previous is not None and previous.odometry is not None and frame.odometry is not None:
            prior = invert(previous.odometry) @ frame.odometry
        for tracker in trackers:
            kept = kept_by_mode[tracker.mode]
            times = None if frame.point_times is None else frame.point_times[kept]
            tracker.step(frame.points[kept], times, prior, frame.points[kept & people])
        truth.append(frame.ground_truth.pose)
        previous = frame
    static_map = sensor.static_map()
    return {"truth_xy": [pose[:2, 3].tolist() for pose in truth],
            "runs": [tracker.result(truth, static_map) for tracker in trackers]}


def print_table(results: dict) -> None:
    header = (f"{'preset':<13} {'backend':<19} {'mode':<8} {'ATE m':>7} {'map err m':>9} "
              f"{'people in map':>13} {'ms/frame':>8} {'cpu ms':>7}")
    print(header)
    print("-" * len(header))
    for preset, data in results["presets"].items():
        for run in data["runs"]:
            print(f"{preset:<13} {run['backend']:<19} {run['mode']:<8} "
                  f"{run['trajectory']['ate_rmse_m']:>7.3f} {run['map']['map_error_mean_m']:>9.3f} "
                  f"{run['people_points_in_map']:>13d} {run['ms_per_frame_median']:>8.1f} "
                  f"{run['cpu_ms_per_frame_median']:>7.1f}")
        check = data["pipeline_check"]
        print(f"{preset:<13} (pipeline odometry+removal: ATE {check['pipeline_ate_m']:.3f}, "
              f"map err {check['pipeline_map_error_m']:.3f}; lockstep: {check['lockstep_ate_m']:.3f}, "
              f"{check['lockstep_map_error_m']:.3f})")


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = list(results["presets"])
    figure, axes = plt.subplots(1, len(presets), figsize=(6 * len(presets), 5), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for axis, preset in zip(axes[0], presets):
        data = results["presets"][preset]
        truth = np.array(data["truth_xy"])
        axis.plot(truth[:, 0], truth[:, 1], "k-", linewidth=2.5, label="ground truth")
        labels = list(dict.fromkeys(run["backend"] for run in data["runs"]))
        for run in data["runs"]:
            xy = np.array(run["xy"])
            colour = colours[labels.index(run["backend"]) % len(colours)]
            axis.plot(xy[:, 0], xy[:, 1], "-" if run["mode"] == "removal" else ":", color=colour,
                      label=f"{run['backend']} ({run['mode']})", linewidth=1.2)
        axis.set_title(f"{preset} (solid: with removal, dotted: without)")
        axis.set_xlabel("x (m, map frame)")
        axis.set_ylabel("y (m)")
        axis.axis("equal")
        axis.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="150 frames of the long sequences")
    parser.add_argument("--out", type=Path, default=Path("bench_results/backends.json"))
    parser.add_argument("--presets", nargs="*", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--backends", nargs="*", default=list(BACKENDS), choices=list(BACKENDS))
    parser.add_argument("--cameras", type=int, default=1, choices=(1, 4), help="1 camera (the paper) or the rig")
    parser.add_argument("--out-of-view", action="store_true",
                        help="removal also with [removal.tracking] and [removal.moving] (people outside the view)")
    args = parser.parse_args()
    if args.out_of_view:
        MODES["removal"]["removal"] = {"name": "frustum", "tracking": {"enabled": True}, "moving": {"enabled": True}}
    labels = list(dict.fromkeys(["odometry", *args.backends]))  # odometry: the pipeline check

    results = {"quick": args.quick, "cameras": args.cameras, "out_of_view": args.out_of_view, "presets": {}}
    with tempfile.TemporaryDirectory(prefix="bench_backends_") as workdir:
        for preset in args.presets:
            frames = PRESETS[preset][1 if args.quick else 0]
            start = time.perf_counter()
            removed, summary = removal_pass(preset, frames, args.cameras, Path(workdir))
            data = lockstep_pass(preset, frames, args.cameras, removed, labels)
            pipeline_metrics = summary.get("metrics", {})
            odometry = next(r for r in data["runs"] if r["backend"] == "odometry" and r["mode"] == "removal")
            data["pipeline_check"] = {
                "pipeline_ate_m": pipeline_metrics["trajectory"]["ate_rmse_m"],
                "pipeline_map_error_m": pipeline_metrics["map"]["map_error_mean_m"],
                "lockstep_ate_m": odometry["trajectory"]["ate_rmse_m"],
                "lockstep_map_error_m": odometry["map"]["map_error_mean_m"],
                "removal": pipeline_metrics.get("removal"),
            }
            data["frames"] = len(data["truth_xy"])
            data["seconds"] = time.perf_counter() - start
            results["presets"][preset] = data
            print(f"{preset}: {data['frames']} frames in {data['seconds']:.0f} s", flush=True)
    print_table(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    plot(results, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
