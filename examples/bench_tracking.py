"""Benchmark: people outside the camera's view (LiDAR tracks and moving clusters).

Runs the simulated corridor's continuous sequences through the removal stage --
the ``ground-truth`` detector, a camera strategy (``frustum`` by default), then
optionally the :class:`~dynfilter.removal.detection_tracking.DetectionSeededTracker` and the
:class:`~dynfilter.removal.moving_objects.MovingObjectFilter` -- and measures,
against the simulator's per-point ground truth:

* person-point recall over the whole scan and outside every camera's view;
* static preservation (the fraction of static points kept);
* people points left in the kept scans, and people voxels (0.1 m) left in the
  map built from the kept scans at the ground-truth poses;
* CPU milliseconds per frame of the tracking + moving-cluster stages (median,
  thread time, so that other processes on the machine do not inflate it).

Variants per sequence: camera only, + tracking, + moving, + both. Writes a table
to stdout, JSON (``--out``) and a PNG plot beside it.

    python examples/bench_tracking.py                      # walkers + continuous, 1 camera; walkers, 4 cameras
    python examples/bench_tracking.py --sequences walkers:1 --frames 150
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynfilter.config import build_provider as make
from dynfilter.geometry import transform_points
from dynfilter.pointcloud import voxel_keys
from dynfilter.projection import in_view_mask
from dynfilter.removal.detection_tracking import DetectionSeededTracker
from dynfilter.removal.lidar_clusters import clear_cache, fit_ground_plane
from dynfilter.removal.moving_objects import MovingObjectFilter
from dynfilter.types import STATIC_ID

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_io import write_summary  # noqa: E402  (beside this script: the one way results are written)

VARIANTS = ("camera", "camera+tracking", "camera+moving", "camera+tracking+moving")
MAP_VOXEL = 0.1
FLOOR_BAND = 0.1


@dataclass
class Tally:
    """Point counts of one variant over a sequence."""

    person: int = 0
    person_removed: int = 0
    person_out: int = 0
    person_out_removed: int = 0
    static: int = 0
    static_kept: int = 0
    person_voxels: set = field(default_factory=set)
    person_voxels_above_floor: set = field(default_factory=set)
    ms: list = field(default_factory=list)

    def add(self, removed_mask, person, static, out_of_view, person_keys, above_floor):
        self.person += int(person.sum())
        self.person_removed += int((removed_mask & person).sum())
        self.person_out += int((person & out_of_view).sum())
        self.person_out_removed += int((removed_mask & person & out_of_view).sum())
        self.static += int(static.sum())
        self.static_kept += int((~removed_mask & static).sum())
        left = ~removed_mask[person]
        self.person_voxels.update(np.unique(person_keys[left]).tolist())
        self.person_voxels_above_floor.update(np.unique(person_keys[left & above_floor]).tolist())

    def summary(self) -> dict:
        return {
            "recall": self.person_removed / max(self.person, 1),
            "recall_out_of_view": self.person_out_removed / max(self.person_out, 1),
            "static_preservation": self.static_kept / max(self.static, 1),
            "person_points_left": self.person - self.person_removed,
            "person_voxels_in_map": len(self.person_voxels),
            "person_voxels_in_map_above_floor": len(self.person_voxels_above_floor),
            "person_points": self.person,
            "person_points_out_of_view": self.person_out,
            "ms_per_frame_median": float(np.median(self.ms)) if self.ms else 0.0,
            "ms_per_frame_p90": float(np.percentile(self.ms, 90)) if self.ms else 0.0,
        }


def run_sequence(preset: str, cameras: int, frames: int, strategy_name: str, seed: int) -> dict:
    """All variants on one simulated sequence (the frames are generated once)."""
    sensor = make("sensor", "simulated-corridor", preset=preset, frames=frames, cameras=cameras, seed=seed)
    detector = make("detector", "ground-truth")
    strategy = make("removal", strategy_name)
    stages = {}
    for variant in VARIANTS:
        # Each stage with its declared defaults (the params' defaults; ``enabled`` is the stage's switch).
        tracker = DetectionSeededTracker() if "tracking" in variant else None
        moving = MovingObjectFilter() if "moving" in variant else None
        stages[variant] = (tracker, moving)
    tallies = {variant: Tally() for variant in VARIANTS}
    max_tracks = 0
    started = time.perf_counter()
    count = 0
    for frame in sensor.frames():
        count += 1
        truth = frame.ground_truth
        ids = truth.point_instance_ids
        person = np.isin(ids, [i for i, c in truth.instance_classes.items() if c == "person"])
        static = ids == STATIC_ID
        out_of_view = ~in_view_mask(frame.points, frame.cameras)
        person_keys = voxel_keys(transform_points(truth.pose, frame.points[person]), MAP_VOXEL)
        # Shoe soles are floor to any LiDAR: the "above floor" map count leaves out what is
        # less than FLOOR_BAND above the floor plane fitted to the scan.
        a, b, c = fit_ground_plane(frame.points[::8])
        person_points = frame.points[person]
        above_floor = person_points[:, 2] - (a * person_points[:, 0] + b * person_points[:, 1] + c) > FLOOR_BAND
        detections = detector.detect(frame)
        camera = strategy.remove(frame, detections)
        for variant, (tracker, moving) in stages.items():
            result = camera
            clear_cache()  # every variant pays for its own clustering
            t0 = time.thread_time()
            if tracker is not None:
                result = tracker.update(frame, detections, result)
            if moving is not None:
                result = moving.update(frame, result)
            elapsed = (time.thread_time() - t0) * 1000.0
            if tracker is not None or moving is not None:
                tallies[variant].ms.append(elapsed)
            if tracker is not None:
                max_tracks = max(max_tracks, len(result.tracks))
            removed = np.zeros(len(frame.points), dtype=bool)
            removed[result.removed] = True
            tallies[variant].add(removed, person, static, out_of_view, person_keys, above_floor)
    results = {variant: tally.summary() for variant, tally in tallies.items()}
    base = results["camera"]
    for summary in results.values():
        summary["map_people_reduction"] = 1.0 - (summary["person_voxels_in_map"] / max(base["person_voxels_in_map"], 1))
        summary["map_people_above_floor_reduction"] = 1.0 - (
            summary["person_voxels_in_map_above_floor"] / max(base["person_voxels_in_map_above_floor"], 1)
        )
        summary["scan_people_reduction"] = 1.0 - summary["person_points_left"] / max(base["person_points_left"], 1)
    return {
        "preset": preset,
        "cameras": cameras,
        "frames": count,
        "strategy": strategy_name,
        "seconds": time.perf_counter() - started,
        "max_tracks": max_tracks,
        "variants": results,
    }


def print_table(runs: list[dict]) -> None:
    header = (
        f"{'sequence':<12}{'cams':>5}{'variant':>25}{'recall':>8}{'out-view':>9}{'static':>8}"
        f"{'pts left':>9}{'pts -%':>7}{'map vox':>8}{'vox -%':>7}{'>10cm':>6}{'-%':>6}{'ms med':>7}"
    )
    print(header)
    print("-" * len(header))
    legend = (
        "recall: removed person points / person points; out-view: the same outside every camera's "
        "image; static: kept static / static points; pts left: person points kept in the scans (-% vs "
        "camera only); map vox: 0.1 m map voxels with a kept person point at the true pose (>10cm: "
        "leaving out the shoe soles on the floor); ms med: median CPU ms per frame of the added stages"
    )
    for run in runs:
        for variant, s in run["variants"].items():
            print(
                f"{run['preset']:<12}{run['cameras']:>5}{variant:>25}{s['recall']:>8.3f}"
                f"{s['recall_out_of_view']:>9.3f}{s['static_preservation']:>8.4f}{s['person_points_left']:>9d}"
                f"{100 * s['scan_people_reduction']:>7.1f}{s['person_voxels_in_map']:>8d}"
                f"{100 * s['map_people_reduction']:>7.1f}{s['person_voxels_in_map_above_floor']:>6d}"
                f"{100 * s['map_people_above_floor_reduction']:>6.1f}{s['ms_per_frame_median']:>7.2f}"
            )
    print(legend)


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4.5))
    labels = [f"{run['preset']}\n{run['cameras']} cam" for run in runs]
    x = np.arange(len(runs))
    width = 0.8 / len(VARIANTS)
    metrics = [
        ("recall", "person-point recall"),
        ("recall_out_of_view", "recall outside the cameras' view"),
        ("static_preservation", "static preservation"),
        ("person_voxels_in_map_above_floor", "people voxels left in the map (> 10 cm up)"),
    ]
    for axis, (key, title) in zip(axes, metrics):
        for k, variant in enumerate(VARIANTS):
            values = [run["variants"][variant][key] for run in runs]
            axis.bar(x + (k - 1.5) * width, values, width, label=variant)
        axis.set_xticks(x, labels)
        axis.set_title(title)
        if key == "static_preservation":
            lowest = min(run["variants"][variant][key] for run in runs for variant in VARIANTS)
            axis.set_ylim(min(0.99, lowest - 0.002), 1.0)
    axes[0].legend(fontsize=8)
    fig.suptitle("dynfilter: people outside the camera's view (ground-truth detector)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--sequences", nargs="+", default=["walkers:1", "continuous:1", "walkers:4"], help="PRESET:CAMERAS pairs"
    )
    parser.add_argument("--frames", type=int, default=0, help="frames per sequence (0: the preset's length)")
    parser.add_argument("--strategy", default="frustum", help="camera removal strategy (frustum, rgbd-cluster-nn)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench_results/tracking.json"))
    args = parser.parse_args()

    runs = []
    for item in args.sequences:
        preset, _, cameras = item.partition(":")
        run = run_sequence(preset, int(cameras or 1), args.frames, args.strategy, args.seed)
        runs.append(run)
        print(f"{preset} ({run['cameras']} camera(s)): {run['frames']} frames in {run['seconds']:.0f} s", flush=True)
    print()
    print_table(runs)
    write_summary(args.out, {"runs": runs})
    plot(runs, args.out.with_suffix(".png"))
    print(f"\nwrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
