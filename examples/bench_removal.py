"""Benchmark of the removal strategies on the simulated corridor, against ground truth.

For every strategy (``frustum``, ``rgbd-cluster-nn``), with and without region
growing, with camera-to-LiDAR offsets of 0, 50 and 100 ms, with one camera and
with the four-camera rig, on ``experiment-1``, ``experiment-2`` and the longer
``walkers`` sequence, using the ``ground-truth`` detector:

* per-point recall and precision of the people's points inside the cameras' view,
  recall over all LiDAR points, static preservation (fraction of static points
  kept) inside and outside the view, people points left in the kept scans;
* the removal stage's time per frame (median, p95) as run in the sweep, and in a
  separate timing pass (VLP-16 scan + one 640 x 480 RGB-D image, each frame
  timed as the best of ``--repeats`` runs, wall clock and CPU time, so that other
  processes on a shared machine count as little as possible).

Prints a table, writes JSON (``--out``, default ``bench_results/removal.json``)
and a PNG plot next to it. ``--quick`` runs fewer frames of the long sequence.

    python examples/bench_removal.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from dynfilter.config import build_provider as build
from dynfilter.evaluation import RemovalCounts

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_io import write_summary  # noqa: E402  (beside this script: the one way results are written)

STRATEGIES = ("frustum", "rgbd-cluster-nn")
OFFSETS_MS = (0.0, 50.0, 100.0)
PRESETS = ("experiment-1", "experiment-2", "walkers")


def variants(extra: list[dict]) -> dict[str, tuple[str, dict]]:
    """Label -> (strategy, options): every strategy with and without growing, plus ``extra``."""
    result = {}
    for name in STRATEGIES:
        for grow in (False, True):
            result[f"{name}{' +grow' if grow else ''}"] = (name, {"grow": grow})
    for options in extra:
        options = dict(options)
        name = options.pop("strategy")
        label = name + " " + " ".join(f"{k}={v}" for k, v in options.items())
        result[label] = (name, options)
    return result


def run_sequence(
    preset: str, cameras: int, offset_ms: float, frames: int, configs: dict, detector_name: str, seed: int
) -> dict:
    """Stream one simulated run through every configured strategy; scores and timings per strategy."""
    sensor = build(
        "sensor",
        "simulated-corridor",
        preset=preset,
        cameras=cameras,
        camera_time_offset_ms=offset_ms,
        frames=frames,
        seed=seed,
    )
    detector = build("detector", detector_name)
    removers = {label: build("removal", name, **options) for label, (name, options) in configs.items()}
    counts = {label: RemovalCounts() for label in configs}
    times = {label: [] for label in configs}
    points = []
    for frame in sensor.frames():
        detections = detector.detect(frame)
        points.append(len(frame.points))
        for label, remover in removers.items():
            start = time.perf_counter()
            result = remover.remove(frame, detections)
            times[label].append((time.perf_counter() - start) * 1000.0)
            counts[label].add(frame, result.removed)
    rows = {}
    for label in configs:
        scores = counts[label].scores()
        rows[label] = {
            "preset": preset,
            "cameras": cameras,
            "offset_ms": offset_ms,
            "strategy": label,
            "frames": scores["frames"],
            "recall_in_view": scores["in_view"]["recall"],
            "precision_in_view": scores["in_view"]["precision"],
            "recall_all": scores["overall"]["recall"],
            "precision_all": scores["overall"]["precision"],
            "static_preservation_in_view": scores["in_view"]["static_preservation"],
            "static_preservation_out_of_view": scores["out_of_view"]["static_preservation"],
            "people_points_kept": scores["dynamic_points_kept"],
            "people_points": scores["overall"]["dynamic_points"],
            "ms_median": float(np.median(times[label])),
            "ms_p95": float(np.percentile(times[label], 95)),
            "points_per_scan": float(np.mean(points)),
        }
    return rows


def timing_pass(preset: str, frames: int, repeats: int, offset_ms: float, configs: dict) -> dict:
    """Removal time per frame, best of ``repeats`` runs per frame (one camera, VLP-16)."""
    sensor = build(
        "sensor", "simulated-corridor", preset=preset, cameras=1, camera_time_offset_ms=offset_ms, frames=frames
    )
    detector = build("detector", "ground-truth")
    cached = [(frame, detector.detect(frame)) for frame in sensor.frames()]
    result = {}
    for label, (name, options) in configs.items():
        remover = build("removal", name, **options)
        best, best_cpu = [], []
        for frame, detections in cached:
            runs, cpu = [], []
            for _ in range(repeats):
                start, start_cpu = time.perf_counter(), time.process_time()
                remover.remove(frame, detections)
                runs.append((time.perf_counter() - start) * 1000.0)
                cpu.append((time.process_time() - start_cpu) * 1000.0)
            best.append(min(runs))
            best_cpu.append(min(cpu))
        result[label] = {
            "preset": preset,
            "frames": len(cached),
            "repeats": repeats,
            "detections_per_frame": float(np.mean([len(d) for _, d in cached])),
            "points_per_scan": float(np.mean([len(f.points) for f, _ in cached])),
            "ms_median": float(np.median(best)),
            "ms_p95": float(np.percentile(best, 95)),
            "cpu_ms_median": float(np.median(best_cpu)),
            "cpu_ms_p95": float(np.percentile(best_cpu, 95)),
        }
    return result


def _fmt(value, digits=3) -> str:
    return "  -  " if value is None else f"{value:.{digits}f}"


def print_table(rows: list[dict]) -> None:
    header = (
        f"{'preset':13s} {'cam':>3s} {'off':>4s} {'strategy':34s} {'R_view':>6s} {'P_view':>6s} "
        f"{'R_all':>6s} {'SP_view':>7s} {'SP_out':>7s} {'kept':>6s} {'ms_med':>6s} {'ms_p95':>6s}"
    )
    print(header)
    print("-" * len(header))
    for row in rows:
        print(
            f"{row['preset']:13s} {row['cameras']:3d} {row['offset_ms']:4.0f} {row['strategy']:34s} "
            f"{_fmt(row['recall_in_view']):>6s} {_fmt(row['precision_in_view']):>6s} "
            f"{_fmt(row['recall_all']):>6s} {_fmt(row['static_preservation_in_view'], 4):>7s} "
            f"{_fmt(row['static_preservation_out_of_view'], 4):>7s} {row['people_points_kept']:6d} "
            f"{row['ms_median']:6.2f} {row['ms_p95']:6.2f}"
        )


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = sorted({row["strategy"] for row in rows})
    groups = sorted({(row["preset"], row["cameras"]) for row in rows})
    fig, axes = plt.subplots(len(groups), 2, figsize=(12, 2.6 * len(groups)), squeeze=False)
    for g, (preset, cameras) in enumerate(groups):
        for col, (metric, title) in enumerate(
            (("recall_in_view", "person recall in view"), ("recall_all", "person recall, all points"))
        ):
            ax = axes[g][col]
            for label in labels:
                pts = sorted(
                    (r["offset_ms"], r[metric])
                    for r in rows
                    if r["strategy"] == label
                    and r["preset"] == preset
                    and r["cameras"] == cameras
                    and r[metric] is not None
                )
                if pts:
                    ax.plot(*zip(*pts), marker="o", label=label)
            ax.set_title(f"{preset}, {cameras} camera(s): {title}", fontsize=9)
            ax.set_xlabel("camera-to-LiDAR offset, ms")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer frames of the long sequence")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--cameras", nargs="+", type=int, default=[1, 4])
    parser.add_argument("--offsets", nargs="+", type=float, default=list(OFFSETS_MS))
    parser.add_argument(
        "--frames", type=int, default=None, help="frames of the continuous presets (default 150, --quick 30)"
    )
    parser.add_argument("--detector", default="ground-truth")
    parser.add_argument(
        "--extra",
        default="[]",
        help='JSON list of extra variants, e.g. \'[{"strategy": "frustum", "compensate_motion": false}]\'',
    )
    parser.add_argument("--repeats", type=int, default=5, help="timing pass: runs per frame (best counts)")
    parser.add_argument("--no-timing", action="store_true", help="skip the separate timing pass")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench_results/removal.json"))
    args = parser.parse_args()

    continuous_frames = args.frames or (30 if args.quick else 150)
    configs = variants(json.loads(args.extra))
    rows = []
    for preset in args.presets:
        frames = 0 if preset.startswith("experiment") else continuous_frames
        for cameras in args.cameras:
            for offset in args.offsets:
                start = time.perf_counter()
                results = run_sequence(preset, cameras, offset, frames, configs, args.detector, args.seed)
                rows += results.values()
                print(
                    f"# {preset} cameras={cameras} offset={offset:.0f} ms: {time.perf_counter() - start:.0f} s",
                    flush=True,
                )
    print()
    print_table(rows)
    timing = {}
    if not args.no_timing:
        defaults = {label: c for label, c in configs.items() if label in STRATEGIES or "+grow" in label}
        timing = timing_pass("experiment-2", 0, args.repeats, 100.0, defaults)
        timing_walkers = timing_pass("walkers", 20 if args.quick else 40, args.repeats, 100.0, defaults)
        print(f"\nremoval time per frame, one 640x480 RGB-D camera + VLP-16, best of {args.repeats} runs per frame:")
        for name, table in (("experiment-2", timing), ("walkers", timing_walkers)):
            for label, t in table.items():
                print(
                    f"  {name:13s} {label:34s} median {t['ms_median']:.2f} ms  p95 {t['ms_p95']:.2f} ms  "
                    f"(CPU {t['cpu_ms_median']:.2f} / {t['cpu_ms_p95']:.2f} ms; "
                    f"{t['detections_per_frame']:.1f} detections/frame, {t['points_per_scan']:.0f} points)"
                )
        timing = {"experiment-2": timing, "walkers": timing_walkers}
    report = {
        "rows": rows,
        "timing": timing,
        "detector": args.detector,
        "quick": args.quick,
        "load_average": os.getloadavg(),
        "cpu_count": os.cpu_count(),
    }
    write_summary(args.out, report)
    plot(rows, args.out.with_suffix(".png"))
    print(f"\nwrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
