"""Benchmark of the SLAM backends on the simulated corridor, with and without people removal.

For every backend (``odometry``, ``simple-icp`` point to plane (its default) and
point to point (the paper's eq. 1), ``kiss-icp`` as it comes and with the floor and
ceiling left out of registration, ``open3d`` with and without loop closure,
``small-gicp`` with GICP (its default) and VGICP, ``genz-icp`` with its fixed (our default)
and adaptive correspondence threshold) in four modes, on the
simulator's ``experiment-1``, ``experiment-2``, ``long`` and ``l-corridor``. The
simulated robot drives on one floor with wheel odometry, so every scan-matching
backend runs with ``planar = true`` (``GROUND_ROBOT``), as its users would set it up;
everything else is each backend's default. The modes:

``none``
    no removal (detector and removal ``none``);
``camera``
    the paper's removal: detector ``ground-truth``, removal ``frustum``, the one camera;
``out-of-view``
    ``camera`` plus ``[removal.tracking]`` and ``[removal.moving]`` (people beside and
    behind the robot too);
``perfect``
    every LiDAR point of a person removed, from the simulator's per-point labels: not a
    method, the bound any removal can reach, which separates what removal misses from
    what removing people does to a backend.

Measured for each:

* ATE RMSE of the LiDAR poses against the ground truth (``dynfilter.evaluation.trajectory_errors``),
  and its part in the floor's plane (x-y: a ground robot's vertical drift left out);
* the paper's map error: mean distance of the map's points to the true static map
  (``dynfilter.evaluation.map_errors``);
* people points left in the map: map voxels (``map_voxel_size``) holding a person's
  LiDAR point that reached the backend, placed at the backend's own pose;
* milliseconds per frame of ``register`` (median): wall-clock, and CPU time of the
  process (``time.process_time``, all its threads), which other processes on a
  shared machine inflate far less. Backends run one after the other, never at once.

How it runs: for each preset and each removal mode the real pipeline
(``dynfilter.pipeline.run_pipeline``) runs once with the ``odometry`` backend; its
``removed.npz`` gives the removed indices of every frame. Then the sensor is
replayed once more (no images: its LiDAR scans are bit-identical) and each frame's
kept points go to every backend in every mode in lockstep, with the same motion
prior and point times the pipeline passes. The odometry backend's figures from both
paths are compared as a check that the lockstep loop feeds backends what the
pipeline does.

``--seeds N`` repeats each preset with simulator seeds 0..N-1 (other looks of the
people, other LiDAR noise and odometry drift): a 7-frame experiment's ATE moves by
centimetres from seed to seed, so the summary gives the mean over seeds and in how
many seeds each mode beat ``none``. ``--seeds-long`` sets the seeds of ``long`` and
``l-corridor`` apart (they take far longer).

Prints a table, writes compact JSON (``--out``, default ``bench_results/backends.json``:
figures per run and summaries, no trajectories) and a PNG of the trajectories (seed 0)
seen from above next to it. ``--quick`` runs 150
frames of the long sequences instead of 600 / 500, ``--frames N`` any number (1,300
frames of ``long`` drive out and back, which is where ``open3d +loops`` has loops to
close).

    python examples/bench_backends.py --quick
    python examples/bench_backends.py --presets experiment-1 experiment-2 --seeds 5
    python examples/bench_backends.py --presets long --frames 1300 --backends open3d "open3d +loops" \
        --modes out-of-view perfect --out bench_results/backends_long_out_and_back.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from dynfilter.config import build_provider as build
from dynfilter.engine import Engine, EngineState
from dynfilter.evaluation import map_errors, trajectory_errors
from dynfilter.geometry import transform_points
from dynfilter.outputs import read_removed
from dynfilter.pipeline import run_pipeline
from dynfilter.pointcloud import voxel_keys
from dynfilter.types import RemovalResult

#: The simulated robot is a wheeled ground robot on one floor with wheel odometry (the paper's
#: setting), so every scan-matching backend runs as its users would set it up: ``planar = true``.
GROUND_ROBOT = {"planar": True}
BACKENDS: dict[str, tuple[str, dict]] = {
    "odometry": ("odometry", {}),
    "simple-icp": ("simple-icp", GROUND_ROBOT),
    "simple-icp p2p": ("simple-icp", {**GROUND_ROBOT, "metric": "point-to-point"}),
    "kiss-icp": ("kiss-icp", GROUND_ROBOT),
    # The floor and ceiling rings (LiDAR 0.95 m above the floor, ceiling at 2.6 m) left out.
    "kiss-icp z-band": ("kiss-icp", {**GROUND_ROBOT, "registration_z_range": [-0.8, 1.5]}),
    "open3d": ("open3d", GROUND_ROBOT),
    "open3d +loops": ("open3d", {**GROUND_ROBOT, "loop_closure": True}),
    "small-gicp": ("small-gicp", GROUND_ROBOT),
    "small-gicp vgicp": ("small-gicp", {**GROUND_ROBOT, "method": "vgicp"}),
    "genz-icp": ("genz-icp", GROUND_ROBOT),
    # GenZ-ICP's own adaptive correspondence threshold instead of our fixed 0.1 m default.
    "genz-icp adaptive": ("genz-icp", {**GROUND_ROBOT, "fixed_threshold": 0.0}),
}
#: preset -> frames (None: the preset's own count), full and --quick.
PRESETS = {"experiment-1": (None, None), "experiment-2": (None, None), "long": (600, 150), "l-corridor": (500, 150)}
#: Modes that run the pipeline's removal: their detector and removal tables.
PIPELINE_MODES = {
    "camera": {"detector": {"name": "ground-truth"}, "removal": {"name": "frustum"}},
    "out-of-view": {
        "detector": {"name": "ground-truth"},
        "removal": {"name": "frustum", "tracking": {"enabled": True}, "moving": {"enabled": True}},
    },
}
MODES = ("none", *PIPELINE_MODES, "perfect")
MAP_VOXEL = 0.05


def sensor_table(preset: str, frames: int | None, cameras: int, seed: int, **extra) -> dict:
    table = {"name": "simulated-corridor", "preset": preset, "cameras": cameras, "seed": seed, **extra}
    if frames:
        table["frames"] = frames
    return table


def removal_pass(
    preset: str, frames: int | None, cameras: int, seed: int, mode: str, workdir: Path
) -> tuple[dict, dict]:
    """The real pipeline with one mode's removal and the odometry backend: removed indices and its summary."""
    config = {
        "sensor": sensor_table(preset, frames, cameras, seed),
        **PIPELINE_MODES[mode],
        "backend": {"name": "odometry"},
        "rerun": {"enabled": False},
    }
    output = workdir / f"{preset}-{seed}-{mode}-odometry"
    summary = run_pipeline(config, output_dir=output)
    return read_removed(output / "removed.npz"), summary


class PerfectRemoval:
    """Removes every point the simulator labels as a person (the upper bound of any removal)."""

    def remove(self, frame, detections) -> RemovalResult:
        return RemovalResult.from_mask(frame.ground_truth.point_instance_ids != 0)


class Tracker:
    """One backend in one mode, driven by the engine: its poses, timings and the people points it was given.

    ``removed`` (frame index -> removed indices, from the mode's pipeline pass) is replayed
    by the engine; "perfect" removes the ground-truth people; "none" removes nothing.
    """

    def __init__(self, label: str, mode: str, removed: dict | None):
        name, options = BACKENDS[label]
        self.label, self.mode = label, mode
        self.backend = build("backend", name, **options)
        removal = PerfectRemoval() if mode == "perfect" else None
        self.engine = Engine(self.backend, removal=removal, replay=removed)
        self.state = EngineState()
        self.poses: list[np.ndarray] = []
        self.times_ms: list[float] = []
        self.cpu_ms: list[float] = []
        self.people_keys: list[np.ndarray] = []
        self.gate_rejections = 0

    def step(self, frame, people) -> None:
        cpu_start = time.process_time()
        result = self.engine.step(frame, self.state, detections=[])
        self.cpu_ms.append((time.process_time() - cpu_start) * 1000.0)
        self.times_ms.append(result.timings_ms["register"])
        pose = np.array(result.pose)
        self.poses.append(pose)
        report = result.registration
        self.gate_rejections += int(report is not None and report.status == "gate-rejected")
        people_points = frame.points[result.kept & people]
        if len(people_points):
            self.people_keys.append(np.unique(voxel_keys(transform_points(pose, people_points), MAP_VOXEL)))

    def result(self, truth: list[np.ndarray], static_map: np.ndarray) -> dict:
        map_points = self.backend.map_points()
        people = np.unique(np.concatenate(self.people_keys)) if self.people_keys else np.empty(0, np.int64)
        people_in_map = int(np.isin(voxel_keys(map_points, MAP_VOXEL), people).sum()) if len(map_points) else 0
        return {
            "backend": self.label,
            "mode": self.mode,
            "trajectory": trajectory_errors(self.poses, truth),
            "map": map_errors(map_points, static_map),
            "people_points_in_map": people_in_map,
            # Pose-graph backends (open3d with loop_closure) list the loops they accepted.
            "loops_closed": len(getattr(self.backend, "loops", ())),
            "gate_rejections": self.gate_rejections,
            "ms_per_frame_median": float(np.median(self.times_ms)),
            "ms_per_frame_mean": float(np.mean(self.times_ms)),
            "cpu_ms_per_frame_median": float(np.median(self.cpu_ms)),
            "xy": [pose[:2, 3].tolist() for pose in self.poses],
        }


def lockstep_pass(
    preset: str,
    frames: int | None,
    cameras: int,
    seed: int,
    removed: dict[str, dict],
    labels: list[str],
    modes: tuple[str, ...],
) -> dict:
    """Every backend, every mode, fed frame by frame from one replay of the sensor."""
    sensor = build(
        "sensor",
        "simulated-corridor",
        **{k: v for k, v in sensor_table(preset, frames, cameras, seed, render_images=False).items() if k != "name"},
    )
    trackers = [Tracker(label, mode, removed.get(mode)) for label in labels for mode in modes]
    truth = []
    for frame in sensor.frames():
        people = frame.ground_truth.point_instance_ids != 0
        for tracker in trackers:
            tracker.step(frame, people)
        truth.append(frame.ground_truth.pose)
    static_map = sensor.static_map()
    return {
        "truth_xy": [pose[:2, 3].tolist() for pose in truth],
        "runs": [tracker.result(truth, static_map) for tracker in trackers],
    }


#: What the summary averages over seeds: its key, the key counting seeds that beat ``none``,
#: and where the figure is in one run's result.
SUMMARISED = (
    ("ate_rmse_m_mean", "ate_lower_than_none_in", ("trajectory", "ate_rmse_m")),
    ("ate_xy_rmse_m_mean", "ate_xy_lower_than_none_in", ("trajectory", "ate_xy_rmse_m")),
    ("map_error_m_mean", "map_error_lower_than_none_in", ("map", "map_error_mean_m")),
)


def summarise(seed_runs: list[dict], modes: tuple[str, ...]) -> list[dict]:
    """Per backend and mode: ATE and map error averaged over seeds, and seeds that beat ``none``."""
    rows = []
    labels = list(dict.fromkeys(run["backend"] for run in seed_runs[0]["runs"]))
    for label in labels:
        by_mode = {
            mode: [next(r for r in data["runs"] if r["backend"] == label and r["mode"] == mode) for data in seed_runs]
            for mode in modes
        }
        for mode in modes:
            row = {"backend": label, "mode": mode, "seeds": len(seed_runs)}
            for mean_key, wins_key, (group, key) in SUMMARISED:
                values = np.array([r[group][key] for r in by_mode[mode]])
                row[mean_key] = float(values.mean())
                row[wins_key] = int(np.sum(values < np.array([r[group][key] for r in by_mode["none"]])))
            row.update(
                {
                    "people_points_in_map_mean": float(np.mean([r["people_points_in_map"] for r in by_mode[mode]])),
                    "loops_closed_mean": float(np.mean([r["loops_closed"] for r in by_mode[mode]])),
                    "ms_per_frame_median": float(np.median([r["ms_per_frame_median"] for r in by_mode[mode]])),
                    "cpu_ms_per_frame_median": float(np.median([r["cpu_ms_per_frame_median"] for r in by_mode[mode]])),
                }
            )
            rows.append(row)
    return rows


def print_table(results: dict) -> None:
    header = (
        f"{'preset':<13} {'backend':<19} {'mode':<12} {'ATE m':>7} {'vs none':>8} {'ATE x-y':>7} "
        f"{'vs none':>8} {'map err m':>9} {'vs none':>8} {'people in map':>13} {'loops':>5} {'ms/frame':>8} "
        f"{'cpu ms':>7}"
    )
    print(header)
    print("-" * len(header))
    for preset, data in results["presets"].items():
        rows = data["summary"]
        for row in rows:
            none = next(r for r in rows if r["backend"] == row["backend"] and r["mode"] == "none")

            def change(key, row=row, none=none):
                return "" if row["mode"] == "none" else f"{100.0 * (row[key] / none[key] - 1.0):+.0f}%"

            seeds = (
                ""
                if row["seeds"] == 1 or row["mode"] == "none"
                else (
                    f" ({row['ate_lower_than_none_in']}/{row['seeds']}, "
                    f"{row['ate_xy_lower_than_none_in']}/{row['seeds']}, "
                    f"{row['map_error_lower_than_none_in']}/{row['seeds']})"
                )
            )
            print(
                f"{preset:<13} {row['backend']:<19} {row['mode']:<12} {row['ate_rmse_m_mean']:>7.3f} "
                f"{change('ate_rmse_m_mean'):>8} {row['ate_xy_rmse_m_mean']:>7.3f} {change('ate_xy_rmse_m_mean'):>8} "
                f"{row['map_error_m_mean']:>9.3f} {change('map_error_m_mean'):>8} "
                f"{row['people_points_in_map_mean']:>13.0f} {row['loops_closed_mean']:>5.0f} "
                f"{row['ms_per_frame_median']:>8.1f} "
                f"{row['cpu_ms_per_frame_median']:>7.1f}{seeds}"
            )
        for check in data["pipeline_checks"]:
            print(
                f"{preset:<13} seed {check['seed']} (pipeline odometry+{check['mode']} removal: "
                f"ATE {check['pipeline_ate_m']:.3f}, "
                f"map err {check['pipeline_map_error_m']:.3f}; lockstep: {check['lockstep_ate_m']:.3f}, "
                f"{check['lockstep_map_error_m']:.3f})"
            )
    print("(a/n, b/n, c/n): seeds in which the mode's ATE, x-y ATE, map error was lower than without removal")


def plot(results: dict, path: Path) -> None:
    """Seed 0 of each preset: the trajectories from above, and each one's position error over the run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = list(results["presets"])
    figure, axes = plt.subplots(2, len(presets), figsize=(6.5 * len(presets) + 2.5, 9), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"] + ["#444444", "#bcbd22", "#17becf"]
    shown = ("none", "out-of-view") if "out-of-view" in results["modes"] else ("none", results["modes"][-1])
    for column, preset in enumerate(presets):
        data = results["presets"][preset]["seed_runs"][0]
        truth = np.array(data["truth_xy"])
        above, error = axes[0][column], axes[1][column]
        above.plot(truth[:, 0], truth[:, 1], "k-", linewidth=2.5, label="ground truth")
        labels = list(dict.fromkeys(run["backend"] for run in data["runs"]))
        for run in data["runs"]:
            if run["mode"] not in shown:
                continue
            xy = np.array(run["xy"])
            style = dict(
                color=colours[labels.index(run["backend"]) % len(colours)],
                linewidth=1.2,
                linestyle="-" if run["mode"] == shown[1] else ":",
            )
            above.plot(xy[:, 0], xy[:, 1], label=f"{run['backend']} ({run['mode']})", **style)
            error.plot(np.linalg.norm(xy - truth, axis=1), **style)
        above.set_title(f"{preset}, seed 0 (solid: {shown[1]} removal, dotted: {shown[0]})")
        above.set_xlabel("x (m, map frame)")
        above.set_ylabel("y (m)")
        above.axis("equal")
        above.grid(alpha=0.3)
        error.set_yscale("log")
        error.set_xlabel("frame")
        error.set_ylabel("position error (m, log)")
        error.grid(alpha=0.3, which="both")
    handles, names = axes[0][0].get_legend_handles_labels()
    figure.legend(handles, names, loc="center right", fontsize=8)
    figure.tight_layout(rect=(0, 0, 1 - 2.5 / (6.5 * len(presets) + 2.5), 1))
    figure.savefig(path, dpi=100)
    plt.close(figure)


def compact(results: dict) -> dict:
    """The results without the per-run trajectories (they are in the PNG): a summary, not a dump."""
    for preset in results["presets"].values():
        for data in preset["seed_runs"]:
            data.pop("truth_xy", None)
            for run in data["runs"]:
                run.pop("xy", None)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="150 frames of the long sequences")
    parser.add_argument(
        "--frames", type=int, default=None, help="frames of the long sequences instead (e.g. 1300: long out and back)"
    )
    parser.add_argument("--out", type=Path, default=Path("bench_results/backends.json"))
    parser.add_argument("--presets", nargs="*", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--backends", nargs="*", default=list(BACKENDS), choices=list(BACKENDS))
    parser.add_argument("--cameras", type=int, default=1, choices=(1, 4), help="1 camera (the paper) or the rig")
    parser.add_argument("--seeds", type=int, default=1, help="simulator seeds 0..N-1 of the experiments")
    parser.add_argument("--seeds-long", type=int, default=1, help="seeds of long and l-corridor")
    parser.add_argument(
        "--modes",
        nargs="*",
        default=list(MODES),
        choices=list(MODES),
        help="the modes to run (none always runs: it is what the others are compared with)",
    )
    args = parser.parse_args()
    modes = tuple(mode for mode in MODES if mode == "none" or mode in args.modes)
    labels = list(dict.fromkeys(["odometry", *args.backends]))  # odometry: the pipeline check

    results = {"quick": args.quick, "cameras": args.cameras, "modes": list(modes), "presets": {}}
    with tempfile.TemporaryDirectory(prefix="bench_backends_") as workdir:
        for preset in args.presets:
            frames = PRESETS[preset][1 if args.quick else 0]
            if args.frames and frames is not None:
                frames = args.frames
            seeds = args.seeds if preset.startswith("experiment") else args.seeds_long
            start = time.perf_counter()
            seed_runs, checks = [], []
            for seed in range(seeds):
                passes = {
                    mode: removal_pass(preset, frames, args.cameras, seed, mode, Path(workdir))
                    for mode in PIPELINE_MODES
                    if mode in modes
                }
                data = lockstep_pass(
                    preset,
                    frames,
                    args.cameras,
                    seed,
                    {mode: removed for mode, (removed, _) in passes.items()},
                    labels,
                    modes,
                )
                for checked, (_, summary) in passes.items():  # the odometry run of each pipeline mode
                    odometry = next(r for r in data["runs"] if r["backend"] == "odometry" and r["mode"] == checked)
                    checks.append(
                        {
                            "seed": seed,
                            "mode": checked,
                            "pipeline_ate_m": summary["metrics"]["trajectory"]["ate_rmse_m"],
                            "pipeline_map_error_m": summary["metrics"]["map"]["map_error_mean_m"],
                            "lockstep_ate_m": odometry["trajectory"]["ate_rmse_m"],
                            "lockstep_map_error_m": odometry["map"]["map_error_mean_m"],
                            "removal": summary["metrics"].get("removal"),
                        }
                    )
                seed_runs.append(data)
                print(
                    f"{preset} seed {seed}: {len(data['truth_xy'])} frames, {time.perf_counter() - start:.0f} s so far",
                    flush=True,
                )
            results["presets"][preset] = {
                "frames": len(seed_runs[0]["truth_xy"]),
                "seeds": seeds,
                "seconds": time.perf_counter() - start,
                "summary": summarise(seed_runs, modes),
                "pipeline_checks": checks,
                "seed_runs": seed_runs,
            }
    print_table(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot(results, args.out.with_suffix(".png"))
    args.out.write_text(json.dumps(compact(results), indent=1))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
