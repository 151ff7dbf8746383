"""The scan-matching backends on the held-out procedural worlds (sensor ``simulated-world``).

For tuning the backends' defaults (issue 14): each backend configuration registers
the LiDAR frames of each world (all points, people included -- the worst case for a
backend -- or with ``--perfect`` every person point removed), with the point times and
the wheel-odometry prior the pipeline passes, and is scored against the ground truth:
ATE RMSE (``dynfilter.evaluation.trajectory_errors``), the worst per-frame translation
error, the consistency gate's firings (frames the backend reported ``gate-rejected``)
and ``register`` milliseconds per frame (median, wall clock).

Seed split (``examples/bench_heldout.py``): tuning seeds 0-11, report seeds 12-23.
Tune only with ``--seeds`` from 0-11; the report seeds are for the final table only.

Frames are simulated once per (seed, frames) and cached as .npz under ``--cache``
(LiDAR only, no images), so configurations can be compared on identical scans.
Every configuration is a backend name and option overrides; ``planar`` is resolved
as the pipeline does for this sensor (a ground robot: true) unless a config sets it.

    python examples/bench_backend_worlds.py --seeds 0 1 2 3 --frames 300 \
        --configs odometry simple-icp "simple-icp gate=false" kiss-icp --out bench_results/worlds_tuning.json
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

import numpy as np

from dynfilter.config import build_provider
from dynfilter.evaluation import trajectory_errors
from dynfilter.geometry import invert

CACHE = Path("/tmp/dynfilter-world-cache")


def world_frames(seed: int, frames: int, cache: Path) -> dict[str, list]:
    """The world's LiDAR frames (points, times, odometry, truth pose, person mask), cached."""
    path = cache / f"world-{seed:03d}-{frames}.npz"
    if not path.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        sensor = build_provider("sensor", "simulated-world", seed=seed, frames=frames, render_images=False)
        arrays: dict[str, list] = {"points": [], "times": [], "odometry": [], "truth": [], "person": []}
        for frame in sensor.frames():
            arrays["points"].append(frame.points)
            arrays["times"].append(frame.point_times)
            arrays["odometry"].append(frame.odometry)
            arrays["truth"].append(frame.ground_truth.pose)
            arrays["person"].append(frame.ground_truth.point_instance_ids != 0)
        ragged = {key: np.array(arrays[key], dtype=object) for key in ("points", "times", "person")}
        partial = path.with_suffix(".partial.npz")  # renamed when complete: another run may read the cache
        np.savez_compressed(
            partial,
            **ragged,
            odometry=np.array(arrays["odometry"], dtype=np.float64),
            truth=np.array(arrays["truth"], dtype=np.float64),
            world=json.dumps(sensor.world.__dict__),
        )
        partial.rename(path)
    data = np.load(path, allow_pickle=True)
    frames = {key: [np.asarray(item) for item in data[key]] for key in ("points", "times", "person")}
    frames["points"] = [np.asarray(p, dtype=np.float32) for p in frames["points"]]
    frames["times"] = [np.asarray(t, dtype=np.float64) for t in frames["times"]]
    frames["person"] = [np.asarray(m, dtype=bool) for m in frames["person"]]
    return frames | {
        "odometry": list(data["odometry"].astype(np.float64)),
        "truth": list(data["truth"].astype(np.float64)),
        "world": json.loads(str(data["world"])),
    }


def parse_config(text: str) -> tuple[str, dict]:
    """``"simple-icp gate=false degeneracy_ratio=0.01"`` -> ("simple-icp", {...}), values read as TOML."""
    name, *pairs = text.split()
    options = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        options[key] = tomllib.loads(f"v = {value}")["v"]
    return name, options


def run(config: str, world: dict, perfect: bool) -> dict:
    name, options = parse_config(config)
    if name != "odometry":
        options.setdefault("planar", True)  # the pipeline's "auto" on a ground robot
    backend = build_provider("backend", name, **options)
    poses, milliseconds, rejected = [], [], 0
    for k, points in enumerate(world["points"]):
        times = world["times"][k]
        if perfect:
            kept = ~world["person"][k]
            points, times = points[kept], times[kept]
        prior = None if k == 0 else invert(world["odometry"][k - 1]) @ world["odometry"][k]
        start = time.perf_counter()
        poses.append(np.asarray(backend.register(points, point_times=times, motion_prior=prior)))
        milliseconds.append((time.perf_counter() - start) * 1000.0)
        report = getattr(backend, "last_registration", None)
        rejected += int(report is not None and report.status == "gate-rejected")
    errors = trajectory_errors(poses, world["truth"])
    return {
        "ate_m": round(errors["ate_rmse_m"], 4),
        "worst_m": round(errors["ate_max_m"], 4),
        "gate_rejections": rejected,
        "frames": len(poses),
        "ms_per_frame": round(float(np.median(milliseconds)), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(12)))
    parser.add_argument("--frames", type=int, default=300, help="frames simulated (and cached) per world")
    parser.add_argument("--first", type=int, default=0, help="register only the first N of them (0: all)")
    parser.add_argument("--configs", nargs="+", required=True)
    parser.add_argument("--perfect", action="store_true", help="remove every person point (perfect removal)")
    parser.add_argument("--cache", type=Path, default=CACHE)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    table: dict[str, dict] = {config: {} for config in args.configs}
    for seed in args.seeds:
        world = world_frames(seed, args.frames, args.cache)
        if args.first:
            world = {key: value[: args.first] if isinstance(value, list) else value for key, value in world.items()}
        for config in args.configs:
            result = run(config, world, args.perfect)
            table[config][seed] = result
            print(
                f"seed {seed:2d} {world['world']['kind']:10s} {config:45s} ATE {result['ate_m']:.4f} "
                f"worst {result['worst_m']:.3f} gate {result['gate_rejections']:3d} "
                f"{result['ms_per_frame']:.1f} ms",
                flush=True,
            )
    summary = {}
    odometry = table.get("odometry")
    for config, runs in table.items():
        ates = [r["ate_m"] for r in runs.values()]
        frames = sum(r["frames"] for r in runs.values())
        summary[config] = {
            "mean_ate_m": round(float(np.mean(ates)), 4),
            "worst_ate_m": round(float(np.max(ates)), 4),
            "gate_rejections": sum(r["gate_rejections"] for r in runs.values()),
            "gate_rejection_rate": round(sum(r["gate_rejections"] for r in runs.values()) / frames, 4),
            "ms_per_frame": round(float(np.median([r["ms_per_frame"] for r in runs.values()])), 1),
            "seeds_worse_than_odometry": (
                None if odometry is None else [s for s, r in runs.items() if r["ate_m"] >= odometry[s]["ate_m"]]
            ),
        }
        print(
            f"{config:45s} mean ATE {summary[config]['mean_ate_m']:.4f}  worst {summary[config]['worst_ate_m']:.4f}"
            f"  gate {summary[config]['gate_rejections']}  {summary[config]['ms_per_frame']} ms  "
            f"worse than odometry on {summary[config]['seeds_worse_than_odometry']}"
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps(
                {
                    "seeds": args.seeds,
                    "frames": args.first or args.frames,
                    "perfect_removal": args.perfect,
                    "summary": summary,
                    "per_seed": table,
                },
                indent=1,
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
