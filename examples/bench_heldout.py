"""Held-out benchmark: every backend in its default configuration on worlds it was not designed on.

The worlds are the seeded procedural scenes of the ``simulated-world`` sensor
(``plugins/sensors/simulator/procedural.py``: straight corridors, L and T junctions,
a hall; repetitive doors, featureless stretches, glass, 2-5 walkers and 3-7 standers,
robot 0.3-1.0 m/s). ``seed % 4`` picks the kind, so each half holds three of each.

SEED SPLIT (decided once, before any figure was seen; also in docs/benchmarks-heldout.md):

    tuning seeds  0-11   tune defaults and backends on these only
    report seeds 12-23   report only; nobody tunes on them

For each seed and each backend (``odometry``, ``simple-icp``, ``kiss-icp``, ``open3d``,
``small-gicp``, ``genz-icp``, each with no option set) the real pipeline runs
(``dynfilter.pipeline.run_pipeline`` on a config dict, rerun off) with detector
``ground-truth`` (perfect camera detections) and no ``[removal]`` table, i.e. the
default removal a user gets by naming a detector. Measured per run, by the pipeline's
own evaluation (``dynfilter.evaluation``: ``trajectory_errors``, ``map_errors``):
ATE RMSE, the paper's map error (mean distance of the map's points to the true
static map), the consistency gate's firings (``summary["gate_rejections"]`` where the
backend reports them, else 0) and the backend's ``register`` milliseconds per frame.
Removal does not depend on the backend (it sees the frame and its detections only), so
the first run's removed indices are replayed to the other backends through the
pipeline's own replay (as ``dynfilter run --resume`` does; ``--no-reuse`` runs detection
and removal every time): the removal figures are the first run's, identical for all.

Rendering a world's frame (VLP-16 + RGB-D camera) costs more than any backend, so
each seed's frames are rendered once into a frame cache (``--cache``; one .npz per
frame) and replayed to every backend through the ``world-replay`` sensor below: the
same arrays the simulator gives, through the same pipeline. ``--render-only`` fills
the cache and stops. The camera renders at 320 x 240 (``IMAGE_SIZE``; the sensor's
default is 640 x 480): the camera's rays are most of a frame's cost, and the
ground-truth detector and the default removal read only instance ids and depth in
the boxes, which this resolution still resolves for every person in range.

    python examples/bench_heldout.py --split tuning --frames 300
    python examples/bench_heldout.py --split report --seeds 12 13 --backends odometry kiss-icp
    python examples/bench_heldout.py --split report --render-only

Prints a table per backend (mean and worst ATE, mean map error, gate firings as % of
frames, ms/frame, on how many seeds it beat the odometry) and writes compact JSON
(``--out``, default ``bench_results/heldout.json``; summaries only).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynfilter import hookimpl
from dynfilter.config import apply_overrides, build_provider, validate_config
from dynfilter.outputs import read_removed
from dynfilter.pipeline import Pipeline, run_pipeline
from dynfilter.plugins import Registry, plugin_manager
from dynfilter.providers import Provider, option
from dynfilter.types import CameraIntrinsics, CameraView, Frame, GroundTruth

SEED_SPLIT = {"tuning": tuple(range(0, 12)), "report": tuple(range(12, 24))}
BACKENDS = ("odometry", "simple-icp", "kiss-icp", "open3d", "small-gicp", "genz-icp")
REPO = Path(__file__).resolve().parents[1]
IMAGE_SIZE = (320, 240)


# ------------------------------------------------------------------ the frame cache


def _frame_arrays(frame: Frame) -> dict[str, np.ndarray]:
    arrays = {
        "index": np.int64(frame.index),
        "timestamp": np.float64(frame.timestamp),
        "points": frame.points,
        "intensity": frame.intensity,
        "ring": frame.ring,
        "point_times": frame.point_times,
        "odometry": frame.odometry,
        "gt_pose": frame.ground_truth.pose,
        "gt_ids": frame.ground_truth.point_instance_ids.astype(np.int16),
    }
    for k, view in enumerate(frame.cameras):
        i = view.intrinsics
        arrays.update(
            {
                f"cam{k}_name": np.str_(view.name),
                f"cam{k}_image": view.image,
                f"cam{k}_depth": view.depth,
                f"cam{k}_ids": view.gt_instance_ids.astype(np.int16),
                f"cam{k}_T": view.T_camera_lidar,
                f"cam{k}_time": np.float64(view.timestamp),
                f"cam{k}_intrinsics": np.array([i.width, i.height, i.fx, i.fy, i.cx, i.cy]),
            }
        )
    return arrays


def _frame_from(arrays, instance_classes: dict[int, str]) -> Frame:
    views = []
    k = 0
    while f"cam{k}_name" in arrays:
        w, h, fx, fy, cx, cy = arrays[f"cam{k}_intrinsics"]
        views.append(
            CameraView(
                str(arrays[f"cam{k}_name"]),
                arrays[f"cam{k}_image"],
                CameraIntrinsics(int(w), int(h), float(fx), float(fy), float(cx), float(cy)),
                arrays[f"cam{k}_T"],
                float(arrays[f"cam{k}_time"]),
                depth=arrays[f"cam{k}_depth"],
                gt_instance_ids=arrays[f"cam{k}_ids"].astype(np.int32),
            )
        )
        k += 1
    truth = GroundTruth(
        pose=arrays["gt_pose"],
        point_instance_ids=arrays["gt_ids"].astype(np.int32),
        instance_classes=dict(instance_classes),
    )
    return Frame(
        index=int(arrays["index"]),
        timestamp=float(arrays["timestamp"]),
        points=arrays["points"],
        cameras=views,
        intensity=arrays["intensity"],
        ring=arrays["ring"],
        point_times=arrays["point_times"],
        odometry=arrays["odometry"],
        ground_truth=truth,
    )


def cache_folder(root: Path, seed: int, frames: int) -> Path:
    return root / f"world-{seed:03d}-{frames}-{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}"


def render(seed: int, frames: int, folder: Path) -> float:
    """Render world ``seed``'s first ``frames`` frames into ``folder``; ms per frame (0 if cached)."""
    if (folder / "meta.json").is_file():
        return 0.0
    folder.mkdir(parents=True, exist_ok=True)
    sensor = build_provider(
        "sensor", "simulated-world", seed=seed, frames=frames, image_width=IMAGE_SIZE[0], image_height=IMAGE_SIZE[1]
    )
    start = time.perf_counter()
    for frame in sensor.frames():
        np.savez(folder / f"{frame.index:05d}.npz", **_frame_arrays(frame))
    elapsed = (time.perf_counter() - start) * 1000.0 / frames
    np.save(folder / "static_map.npy", sensor.static_map())
    meta = {
        "seed": seed,
        "frames": frames,
        "world": sensor.world.__dict__,
        "render_ms_per_frame": elapsed,
        "image_size": list(IMAGE_SIZE),
        "instance_classes": {str(k): v for k, v in sensor.instance_classes.items()},
    }
    (folder / "meta.json").write_text(json.dumps(meta, indent=1))  # written last: the cache is complete
    return elapsed


@dataclass(frozen=True)
class WorldReplayParams:
    folder: str = option("", "the cached world's folder")
    frames: int = option(0, "frames to replay (0: all)", min=0)


class WorldReplay:
    """Sensor ``world-replay``: a rendered world's frames from the frame cache, as the simulator gave them."""

    platform = "ground-robot"  # as the simulator declares (dynfilter.providers.GROUND_ROBOT): a wheeled robot

    def __init__(self, params: WorldReplayParams):
        self.folder = Path(params.folder)
        meta = json.loads((self.folder / "meta.json").read_text())
        self.world = meta["world"]
        self.instance_classes = {int(k): v for k, v in meta["instance_classes"].items()}
        self.frame_count = min(params.frames, meta["frames"]) if params.frames else meta["frames"]

    def __len__(self) -> int:
        return self.frame_count

    def static_map(self) -> np.ndarray:
        return np.load(self.folder / "static_map.npy")

    def frames(self):
        for index in range(self.frame_count):
            with np.load(self.folder / f"{index:05d}.npz") as arrays:
                yield _frame_from({key: arrays[key] for key in arrays.files}, self.instance_classes)


@hookimpl
def dynfilter_providers():
    return [
        Provider(
            "sensor",
            "world-replay",
            WorldReplay,
            "a held-out world replayed from the frame cache",
            WorldReplayParams,
        )
    ]


def replay_registry() -> Registry:
    """The installed plugins plus this module's ``world-replay`` sensor."""
    manager = plugin_manager()
    manager.register(sys.modules[__name__], name="bench_heldout")
    return Registry(manager)


# ------------------------------------------------------------------ runs


def _gate_firings(summary: dict) -> int:
    gate = summary.get("gate_rejections", 0)
    if isinstance(gate, dict):
        gate = gate.get("count", gate.get("total", 0))
    if isinstance(gate, (list, tuple)):
        gate = len(gate)
    return int(gate or 0)


def run_one(
    registry: Registry,
    folder: Path,
    frames: int,
    backend: str,
    overrides,
    work: Path,
    replay: dict[int, np.ndarray] | None = None,
) -> dict:
    """One pipeline run; with ``replay`` (a previous run's removed indices of the same frames)
    detection and removal are taken from that run, as ``dynfilter run --resume`` does."""
    raw = {
        "sensor": {"name": "world-replay", "folder": str(folder), "frames": frames},
        "detector": {"name": "ground-truth"},
        "backend": {"name": backend},
        "rerun": {"enabled": False},
        "output": {"dir": str(work), "flush_every": 0},
    }
    config = validate_config(apply_overrides(raw, overrides), registry=registry)
    start, cpu = time.perf_counter(), time.process_time()
    summary = run_pipeline(config) if replay is None else Pipeline(config, work, replay=replay).run()
    wall_ms = (time.perf_counter() - start) * 1000.0 / max(summary["frames"], 1)
    cpu_ms = (time.process_time() - cpu) * 1000.0 / max(summary["frames"], 1)
    timings = summary["timings_ms"]
    metrics = summary.get("metrics", {})
    trajectory, mapping = metrics.get("trajectory", {}), metrics.get("map", {})
    removal = metrics.get("removal", {})
    return {
        "frames": summary["frames"],
        "ate_rmse_m": trajectory.get("ate_rmse_m"),
        "ate_max_m": trajectory.get("ate_max_m"),
        "final_error_m": trajectory.get("final_translation_error_m"),
        "map_error_m": mapping.get("map_error_mean_m"),
        "map_outliers": mapping.get("map_outlier_fraction"),
        "gate_firings": _gate_firings(summary),
        "fallbacks": int(summary.get("backend_fallbacks", 0) or 0),
        "planar": summary.get("planar"),
        "register_ms": timings.get("register", {}).get("mean"),
        "remove_ms": timings.get("remove", {}).get("mean") if replay is None else None,
        "pipeline_ms": wall_ms,
        "cpu_ms": cpu_ms,
        "in_view_recall": removal.get("in_view", {}).get("recall"),
        "recall": removal.get("overall", {}).get("recall"),
        "static_preservation": removal.get("overall", {}).get("static_preservation"),
        "removal": summary["config"].get("removal", {}).get("name"),
        "skipped": len(summary["skipped_frames"]),
    }


def summarise(per_seed: dict[int, dict], odometry: dict[int, dict] | None) -> dict:
    """Over the seeds the backend finished (a failed run counts against it in ``failed_seeds``)."""
    failed = sorted(s for s, row in per_seed.items() if "failed" in row)
    per_seed = {s: row for s, row in per_seed.items() if "failed" not in row}
    if not per_seed:
        return {"seeds": 0, "failed_seeds": failed, "accepted": False}
    seeds = sorted(per_seed)
    ate = np.array([per_seed[s]["ate_rmse_m"] for s in seeds])
    frames = sum(per_seed[s]["frames"] for s in seeds)
    gates = sum(per_seed[s]["gate_firings"] for s in seeds)
    worst = seeds[int(np.argmax(ate))]
    summary = {
        "seeds": len(seeds),
        "failed_seeds": failed,
        "ate_mean_m": float(ate.mean()),
        "ate_worst_m": float(ate.max()),
        "worst_seed": worst,
        "map_error_mean_m": float(np.mean([per_seed[s]["map_error_m"] for s in seeds])),
        "gate_firings_pct": 100.0 * gates / max(frames, 1),
        "fallbacks_pct": 100.0 * sum(per_seed[s].get("fallbacks", 0) for s in seeds) / max(frames, 1),
        "register_ms": float(np.mean([per_seed[s]["register_ms"] for s in seeds])),
        "pipeline_ms": float(np.mean([per_seed[s]["pipeline_ms"] for s in seeds])),
        "in_view_recall": float(np.mean([per_seed[s]["in_view_recall"] or 0.0 for s in seeds])),
        "recall": float(np.mean([per_seed[s]["recall"] or 0.0 for s in seeds])),
        "static_preservation": float(np.mean([per_seed[s]["static_preservation"] or 0.0 for s in seeds])),
    }
    if odometry:
        common = [s for s in seeds if s in odometry and "failed" not in odometry[s]]
        odo = np.array([odometry[s]["ate_rmse_m"] for s in common])
        mine = np.array([per_seed[s]["ate_rmse_m"] for s in common])
        summary["beats_odometry_seeds"] = int(np.sum(mine < odo))
        summary["ate_over_odometry"] = float(mine.mean() / odo.mean()) if len(common) else None
        # The acceptance: below the odometry on every seed, mean <= 0.5x, gate <= 2 % of frames.
        summary["accepted"] = bool(
            not failed
            and len(common) == len(seeds)
            and np.all(mine < odo)
            and mine.mean() <= 0.5 * odo.mean()
            and summary["gate_firings_pct"] <= 2.0
        )
    return summary


def print_table(results: dict) -> None:
    header = (
        f"{'backend':<12} {'mean ATE':>9} {'worst ATE':>10} {'(seed)':>6} {'map err':>8} "
        f"{'gate %':>7} {'fallb %':>7} {'reg ms':>7} {'beats odo':>9} {'x odo':>6} {'accepted':>8}"
    )
    print(header)
    print("-" * len(header))
    for backend, entry in results.items():
        s = entry["summary"]
        if not s["seeds"]:
            print(f"{backend:<12} failed on every seed ({s['failed_seeds']})")
            continue
        beats = f"{s.get('beats_odometry_seeds', '-')}/{s['seeds']}" if backend != "odometry" else "-"
        ratio = (
            f"{s['ate_over_odometry']:.2f}" if s.get("ate_over_odometry") is not None and backend != "odometry" else "-"
        )
        accepted = ("yes" if s.get("accepted") else "no") if backend != "odometry" else "-"
        print(
            f"{backend:<12} {s['ate_mean_m']:>9.3f} {s['ate_worst_m']:>10.3f} {s['worst_seed']:>6} "
            f"{s['map_error_mean_m']:>8.3f} {s['gate_firings_pct']:>7.2f} {s.get('fallbacks_pct', 0.0):>7.2f} "
            f"{s['register_ms']:>7.1f} "
            f"{beats:>9} {ratio:>6} {accepted:>8}"
            + (f"  FAILED on seeds {s['failed_seeds']}" if s["failed_seeds"] else "")
        )


def _git_commit() -> str:
    """HEAD's short hash, with "+dirty" when tracked files differ from it."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_items(registry: Registry, args, seeds, results_dir: Path) -> None:
    """Run every (seed, backend) whose result is not in ``results_dir`` yet, odometry first per seed.

    A claim file marks an item a process is running, so several processes can share the work;
    a backend waits for its seed's odometry run when it is to replay that run's removal.
    """
    pending = [(seed, backend) for seed in seeds for backend in args.backends]
    while pending:
        progressed = False
        for seed, backend in list(pending):
            seed_dir = results_dir / f"seed-{seed:03d}"
            seed_dir.mkdir(parents=True, exist_ok=True)
            result, removed_file = seed_dir / f"{backend}.json", seed_dir / "removed.npz"
            if result.is_file():
                pending.remove((seed, backend))
                continue
            reuse = backend != "odometry" and not args.no_reuse
            if reuse and not removed_file.is_file():
                if (seed_dir / "odometry.json").is_file():
                    reuse = False  # the odometry run failed: this run removes for itself
                else:
                    continue  # the odometry run (another process's, maybe) is not done yet
            claim = seed_dir / f"{backend}.claim"
            try:
                os.close(os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                continue
            pending.remove((seed, backend))
            progressed = True
            work = Path(tempfile.mkdtemp(prefix=f"heldout-{seed}-{backend}-"))
            try:
                row = run_one(
                    registry,
                    cache_folder(args.cache, seed, args.frames),
                    args.frames,
                    backend,
                    args.overrides,
                    work,
                    read_removed(removed_file) if reuse else None,
                )
                if backend == "odometry" and (work / "removed.npz").is_file():
                    shutil.copyfile(work / "removed.npz", removed_file)
                print(
                    f"seed {seed:>2} {backend:<11} ATE {row['ate_rmse_m']:.3f} m  map {row['map_error_m']:.3f} m  "
                    f"gate {row['gate_firings']}  register {row['register_ms']:.1f} ms  cpu {row['cpu_ms']:.0f} ms"
                    f"  recall {row['in_view_recall'] or 0:.3f}",
                    flush=True,
                )
            except Exception as error:  # noqa: BLE001 -- a run that dies is a result, not the end of the benchmark
                row = {"failed": f"{type(error).__name__}: {error}"[:300]}
                print(f"seed {seed:>2} {backend:<11} FAILED: {row['failed']}", flush=True)
            finally:
                shutil.rmtree(work, ignore_errors=True)
                claim.unlink(missing_ok=True)
            row.update(commit=args.commit, overrides=args.overrides)
            result.write_text(json.dumps(row, indent=1) + "\n")
        if pending and not progressed:
            if all(
                (results_dir / f"seed-{s:03d}" / f"{b}.claim").is_file()
                or (results_dir / f"seed-{s:03d}" / "odometry.claim").is_file()
                for s, b in pending
            ):
                time.sleep(10.0)  # the rest is other processes' work (or waits on it)
            else:
                break


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", choices=tuple(SEED_SPLIT), default="tuning")
    parser.add_argument("--seeds", type=int, nargs="+", help="seeds of the split to run (default: all of it)")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="config override for every run, e.g. removal.tracking.enabled=true",
    )
    parser.add_argument(
        "--cache", type=Path, default=Path(os.environ.get("TMPDIR", tempfile.gettempdir())) / "dynfilter-heldout-cache"
    )
    parser.add_argument(
        "--results",
        type=Path,
        help="folder of per-seed results (default: in the cache, one per "
        "commit and overrides); a seed already there is not run again, so several processes can "
        "share the seeds and an interrupted run goes on where it stopped",
    )
    parser.add_argument("--render-only", action="store_true", help="fill the frame cache and stop")
    parser.add_argument(
        "--no-reuse",
        action="store_true",
        help="detect and remove in every run (default: the first run's removal is replayed to "
        "the other backends; removal does not depend on the backend)",
    )
    parser.add_argument(
        "--summarise-only", action="store_true", help="run nothing: tabulate the per-seed results already in --results"
    )
    parser.add_argument("--out", type=Path, default=REPO / "bench_results" / "heldout.json")
    args = parser.parse_args(argv)
    args.commit = _git_commit()  # the code this process loaded (later commits do not change it)
    seeds = args.seeds or list(SEED_SPLIT[args.split])
    outside = [s for s in seeds if s not in SEED_SPLIT[args.split]]
    if outside:
        parser.error(f"seeds {outside} are not in the {args.split} half {SEED_SPLIT[args.split]}")
    # The odometry is the reference every backend is held to, and runs first.
    args.backends = ["odometry", *[b for b in args.backends if b != "odometry"]]
    # Results of one code state and one set of overrides only: a new commit starts afresh.
    key = "-".join([args.split, str(args.frames), args.commit, *sorted(args.overrides)]).replace("/", "_")
    results_dir = args.results or args.cache / "results" / key
    registry = replay_registry()
    for seed in seeds:
        folder = cache_folder(args.cache, seed, args.frames)
        if not args.summarise_only:
            render(seed, args.frames, folder)
    if args.render_only:
        return 0
    if not args.summarise_only:
        run_items(registry, args, seeds, results_dir)
    done = {}
    for seed in seeds:
        rows = {
            b: json.loads((results_dir / f"seed-{seed:03d}" / f"{b}.json").read_text())
            for b in args.backends
            if (results_dir / f"seed-{seed:03d}" / f"{b}.json").is_file()
        }
        if "odometry" in rows:
            done[seed] = rows
    missing = {b: [s for s in seeds if s not in done or b not in done[s]] for b in args.backends}
    if not done:
        print(f"no results in {results_dir}")
        return 1
    results = {b: {"per_seed": {s: done[s][b] for s in done if b in done[s]}} for b in args.backends}
    results = {b: e for b, e in results.items() if e["per_seed"]}
    odometry = results["odometry"]["per_seed"]
    for entry in results.values():
        entry["summary"] = summarise(entry["per_seed"], odometry)
    not_run = {b: m for b, m in missing.items() if m}
    print(
        f"\n{args.split} seeds {sorted(done)}, {args.frames} frames each, default configurations"
        + (f", overrides {args.overrides}" if args.overrides else "")
        + (f"; NOT RUN: {not_run}" if not_run else "")
    )
    print_table(results)
    metas = {s: json.loads((cache_folder(args.cache, s, args.frames) / "meta.json").read_text()) for s in done}
    report = {
        "benchmark": "held-out worlds (examples/bench_heldout.py)",
        "seed_split": SEED_SPLIT,
        "split": args.split,
        "seeds": sorted(done),
        "not_run": not_run,
        "frames": args.frames,
        "overrides": args.overrides,
        "image_size": list(IMAGE_SIZE),
        "commits": {b: sorted({r.get("commit", "?") for r in e["per_seed"].values()}) for b, e in results.items()},
        "cores": os.cpu_count(),
        "worlds": {str(s): metas[s]["world"] for s in done},
        "render_ms_per_frame": {str(s): round(metas[s]["render_ms_per_frame"], 1) for s in done},
        "backends": {
            b: {"summary": e["summary"], "per_seed": {str(s): r for s, r in e["per_seed"].items()}}
            for b, e in results.items()
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nwritten {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
