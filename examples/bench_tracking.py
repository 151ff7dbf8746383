"""Benchmark: people outside the camera's view (LiDAR tracks and moving clusters).

Runs the simulated corridor's continuous sequences through the removal stage --
the ``ground-truth`` detector, a camera strategy (``frustum`` by default), then
optionally the :class:`~dynfilter.removal.tracking.DetectionSeededTracker` and the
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
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynfilter.geometry import transform_points
from dynfilter.plugins import load_registry
from dynfilter.pointcloud import voxel_keys
from dynfilter.projection import in_view_mask
from dynfilter.removal.moving_objects import MOVING_OPTIONS, MovingObjectFilter
from dynfilter.removal.tracking import TRACKING_OPTIONS, DetectionSeededTracker
from dynfilter.types import STATIC_ID

VARIANTS = ("camera", "camera+tracking", "camera+moving", "camera+tracking+moving")
MAP_VOXEL = 0.1


def make(kind: str, name: str, **options):
    """A provider's object from the registry, with its declared defaults filled in."""
    entry = load_registry().get(kind, name)
    defaults = {option.name: option.default for option in entry.provider.options}
    return entry.provider.factory(**{**defaults, **options})


def stage_options(options) -> dict:
    return {option.name: option.default for option in options if option.name != "enabled"}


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
    ms: list = field(default_factory=list)

    def add(self, removed_mask, person, static, out_of_view, person_keys):
        self.person += int(person.sum())
        self.person_removed += int((removed_mask & person).sum())
        self.person_out += int((person & out_of_view).sum())
        self.person_out_removed += int((removed_mask & person & out_of_view).sum())
        self.static += int(static.sum())
        self.static_kept += int((~removed_mask & static).sum())
        self.person_voxels.update(np.unique(person_keys[~removed_mask[person]]).tolist())

    def summary(self) -> dict:
        return {
            "recall": self.person_removed / max(self.person, 1),
            "recall_out_of_view": self.person_out_removed / max(self.person_out, 1),
            "static_preservation": self.static_kept / max(self.static, 1),
            "person_points_left": self.person - self.person_removed,
            "person_voxels_in_map": len(self.person_voxels),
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
    stages = {variant: (DetectionSeededTracker(**stage_options(TRACKING_OPTIONS)) if "tracking" in variant else None,
                        MovingObjectFilter(**stage_options(MOVING_OPTIONS)) if "moving" in variant else None)
              for variant in VARIANTS}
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
        detections = detector.detect(frame)
        camera = strategy.remove(frame, detections)
        for variant, (tracker, moving) in stages.items():
            result = camera
            t0 = time.thread_time()
            if tracker is not None:
                result = tracker.update(frame, detections, result)
            if moving is not None:
                result = moving.update(frame, result)
            elapsed = (time.thread_time() - t0) * 1000.0
            if tracker is not None or moving is not None:
                tallies[variant].ms.append(elapsed)
            if tracker is not None:
                max_tracks = max(max_tracks, len(result.extra["tracks"]))
            removed = np.zeros(len(frame.points), dtype=bool)
            removed[result.removed] = True
            tallies[variant].add(removed, person, static, out_of_view, person_keys)
    results = {variant: tally.summary() for variant, tally in tallies.items()}
    base = results["camera"]
    for variant, summary in results.items():
        summary["map_people_reduction"] = 1.0 - summary["person_voxels_in_map"] / max(base["person_voxels_in_map"], 1)
        summary["scan_people_reduction"] = 1.0 - summary["person_points_left"] / max(base["person_points_left"], 1)
    return {"preset": preset, "cameras": cameras, "frames": count, "strategy": strategy_name,
            "seconds": time.perf_counter() - started, "max_tracks": max_tracks, "variants": results}


def print_table(runs: list[dict]) -> None:
    header = (f"{'sequence':<14}{'cams':>5}{'variant':>26}{'recall':>8}{'out-of-view':>12}{'static':>8}"
              f"{'pts left':>9}{'map vox':>8}{'map -%':>8}{'ms med':>8}")
    print(header)
    print("-" * len(header))
    for run in runs:
        for variant, s in run["variants"].items():
            print(f"{run['preset']:<14}{run['cameras']:>5}{variant:>26}{s['recall']:>8.3f}"
                  f"{s['recall_out_of_view']:>12.3f}{s['static_preservation']:>8.4f}{s['person_points_left']:>9d}"
                  f"{s['person_voxels_in_map']:>8d}{100 * s['map_people_reduction']:>8.1f}"
                  f"{s['ms_per_frame_median']:>8.2f}")


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4.5))
    labels = [f"{run['preset']}\n{run['cameras']} cam" for run in runs]
    x = np.arange(len(runs))
    width = 0.8 / len(VARIANTS)
    metrics = [("recall", "person-point recall"), ("recall_out_of_view", "recall outside the cameras' view"),
               ("static_preservation", "static preservation"), ("person_voxels_in_map", "people voxels left in map")]
    for axis, (key, title) in zip(axes, metrics):
        for k, variant in enumerate(VARIANTS):
            values = [run["variants"][variant][key] for run in runs]
            axis.bar(x + (k - 1.5) * width, values, width, label=variant)
        axis.set_xticks(x, labels)
        axis.set_title(title)
        if key == "static_preservation":
            axis.set_ylim(0.98, 1.0)
    axes[0].legend(fontsize=8)
    fig.suptitle("dynfilter: people outside the camera's view (ground-truth detector)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", nargs="+", default=["walkers:1", "continuous:1", "walkers:4"],
                        help="PRESET:CAMERAS pairs")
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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"runs": runs}, indent=2))
    plot(runs, args.out.with_suffix(".png"))
    print(f"\nwrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
