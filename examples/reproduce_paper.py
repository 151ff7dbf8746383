"""Reproduce the paper's Tables 1 and 2 on the simulated corridor.

Runs, on ``experiment-1`` (four people standing) and ``experiment-2`` (one of
them walking): odometry only, simple ICP without removal, and simple ICP with
removal. Prints each table with the paper's figures beside ours, writes JSON and
saves a PNG per experiment with the three maps and trajectories seen from above.

    python examples/reproduce_paper.py [--detector ground-truth|yolo] [--removal rgbd-cluster-nn]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dynfilter.config import build_provider
from dynfilter.outputs import read_map, read_trajectory
from dynfilter.pipeline import run_pipeline

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_io import write_summary  # noqa: E402  (beside this script: the one way results are written)

#: Mean map error (m) in the paper: odometry, ICP without removal, ICP with removal.
PAPER = {
    "experiment-1": {"odometry": 0.462, "icp": 0.491, "icp+removal": 0.269},
    "experiment-2": {"odometry": 0.478, "icp": 0.131, "icp+removal": 0.097},
}
ROWS = ("odometry", "icp", "icp+removal")
LABELS = {"odometry": "odometry only", "icp": "ICP without removal", "icp+removal": "ICP with removal"}


#: The paper's ICP: point to point (eq. 1), wheel odometry as the initial guess; scan to scan, since the
#: stop-and-go robot moves 4.5 m between scans (more than the keyframe distance).
PAPER_ICP = {"name": "simple-icp", "metric": "point-to-point"}


def configs(preset: str, detector: str, removal: str) -> dict[str, dict]:
    sensor = {"name": "simulated-corridor", "preset": preset}
    off = {"rerun": {"enabled": False}}
    return {
        "odometry": {"sensor": sensor, "backend": {"name": "odometry"}, **off},
        "icp": {"sensor": sensor, "backend": PAPER_ICP, **off},
        "icp+removal": {
            "sensor": sensor,
            "detector": {"name": detector},
            "removal": {"name": removal},
            "backend": PAPER_ICP,
            **off,
        },
    }


def plot(preset: str, runs: dict[str, Path], static_map: np.ndarray | None, path: Path, errors: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def horizontal_slice(points: np.ndarray) -> np.ndarray:
        # From 0.3 m to 2.1 m above the floor (the LiDAR is about 0.95 m up): walls, people, no floor or ceiling.
        return points[(points[:, 2] > -0.65) & (points[:, 2] < 1.15)]

    figure, axes = plt.subplots(len(runs), 1, figsize=(12, 3.2 * len(runs)), sharex=True, sharey=True)
    for axis, (row, run_dir) in zip(np.atleast_1d(axes), runs.items()):
        if static_map is not None:
            truth = horizontal_slice(static_map)
            step = max(1, len(truth) // 60000)
            axis.scatter(truth[::step, 0], truth[::step, 1], s=0.2, c="0.8", label="true static map")
        points = horizontal_slice(read_map(run_dir / "map.ply"))
        axis.scatter(points[:, 0], points[:, 1], s=0.3, c="tab:blue", label="map")
        _, poses = read_trajectory(run_dir / "trajectory.tum")
        xy = np.array([p[:2, 3] for p in poses])
        axis.plot(xy[:, 0], xy[:, 1], "r.-", label="trajectory")
        axis.set_title(f"{preset}: {LABELS[row]} (map error {errors[row]:.3f} m)")
        axis.set_aspect("equal")
        axis.set_ylabel("y (m)")
    np.atleast_1d(axes)[-1].set_xlabel("x (m)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--detector", default="ground-truth", help="detector for the removal rows")
    parser.add_argument("--removal", default="rgbd-cluster-nn", help="removal strategy for the removal rows")
    parser.add_argument("--out", type=Path, default=Path("bench_results/paper"), help="output folder")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    results: dict = {}
    for preset in PAPER:
        results[preset] = {}
        runs = {}
        for row, config in configs(preset, args.detector, args.removal).items():
            run_dir = args.out / preset / row.replace("+", "_")
            summary = run_pipeline(config, output_dir=run_dir)
            metrics = summary["metrics"]
            results[preset][row] = {
                "map_error_m": metrics["map"]["map_error_mean_m"],
                "map_outlier_fraction": metrics["map"]["map_outlier_fraction"],
                "ate_rmse_m": metrics["trajectory"]["ate_rmse_m"],
                "recall_in_view": metrics["removal"]["in_view"]["recall"],
                "static_preservation_in_view": metrics["removal"]["in_view"]["static_preservation"],
                "recall_overall": metrics["removal"]["overall"]["recall"],
                "dynamic_points_kept": metrics["removal"]["dynamic_points_kept"],
                "ms_per_frame": sum(t["median"] for t in summary["timings_ms"].values()),
            }
            runs[row] = run_dir
        static_map = build_provider("sensor", "simulated-corridor", preset=preset).static_map()
        errors = {row: results[preset][row]["map_error_m"] for row in ROWS}
        plot(preset, runs, static_map, args.out / f"{preset}.png", errors)

    for number, preset in enumerate(PAPER, start=1):
        print(
            f"\nTable {number}: {preset} -- mean map error (m); removal rows: detector {args.detector}, "
            f"removal {args.removal}"
        )
        print(
            f"{'method':<22}{'paper':>8}{'ours':>8}{'>0.2 m':>8}{'ATE m':>8}{'recall in view':>16}"
            f"{'static kept':>13}{'ms/frame':>10}"
        )
        for row in ROWS:
            r = results[preset][row]
            recall = "-" if row != "icp+removal" else f"{r['recall_in_view']:.3f}"
            static = "-" if row != "icp+removal" else f"{r['static_preservation_in_view']:.4f}"
            print(
                f"{LABELS[row]:<22}{PAPER[preset][row]:>8.3f}{r['map_error_m']:>8.3f}"
                f"{r['map_outlier_fraction']:>8.3f}{r['ate_rmse_m']:>8.3f}{recall:>16}{static:>13}"
                f"{r['ms_per_frame']:>10.1f}"
            )
        print(f"plot: {args.out / f'{preset}.png'}")
    write_summary(
        args.out / "paper_tables.json",
        {"paper": PAPER, "ours": results, "detector": args.detector, "removal": args.removal},
    )
    print(f"\nJSON: {args.out / 'paper_tables.json'}")


if __name__ == "__main__":
    main()
