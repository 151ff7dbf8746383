"""Scaling of ``dynfilter batch``: simulated recordings on 1 and 2 Ray workers, and Ray's overhead per task.

Writes ``--recordings`` (>= 16) KITTI-style folders of the seeded simulated world (LiDAR only:
``velodyne/*.bin``, ``times.txt``, ``calib.txt``, ``poses.txt`` as ground truth) and runs the same
pipeline (no detection, no removal, the backend of ``--backend``) over them four ways:

- ``dynfilter run`` in a loop, one subprocess per recording (what a user scripts without batch);
- ``run_pipeline`` in a loop in one process (no start-up cost at all: the floor);
- ``dynfilter batch --workers 1`` and ``--workers 2`` (the local Ray of this machine's cores).

Ray's overhead per task is (batch with 1 worker - run_pipeline loop) / recordings, against
``dynfilter run`` per recording: (run loop - run_pipeline loop) / recordings. Starting and
stopping the local Ray is timed apart (once per batch, not per recording). The figures go to
``bench_results/batch.json`` (``examples/bench_io.py``'s compact writer), with the load average:
on a machine shared with other jobs they are upper bounds.

    python examples/bench_batch.py --recordings 16 --frames 30
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

#: velo -> cam0 of the written folders (x-fwd/y-left/z-up -> x-right/y-down/z-fwd), as KITTI's Tr.
TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.1], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 0.0, 1.0]])
P2 = np.array([[250.0, 0.0, 160.0, 0.0], [0.0, 250.0, 120.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def _row(matrix) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(matrix).ravel())


def write_simulated_recording(root: Path, frames: int, seed: int) -> Path:
    """A KITTI odometry-style folder of ``frames`` LiDAR scans of the simulated world ``seed`` (people
    walking in it), with its ground-truth poses as ``poses.txt`` (camera 0 poses, as KITTI's)."""
    from dynfilter.config import build_provider
    from dynfilter.geometry import invert

    sensor = build_provider("sensor", "simulated-world", seed=seed, frames=frames, render_images=False, scan_skew=False)
    root = Path(root)
    (root / "velodyne").mkdir(parents=True)
    times, poses = [], []
    for k, frame in enumerate(sensor.frames()):
        intensity = frame.intensity if frame.intensity is not None else np.zeros(len(frame.points), np.float32)
        finite = np.isfinite(frame.points).all(axis=1)
        np.c_[frame.points[finite], intensity[finite]].astype(np.float32).tofile(root / "velodyne" / f"{k:06d}.bin")
        times.append(frame.timestamp)
        poses.append(TR @ frame.ground_truth.pose @ invert(TR))
    (root / "calib.txt").write_text("".join(f"P{i}: {_row(P2)}\n" for i in range(4)) + f"Tr: {_row(TR[:3])}\n")
    (root / "times.txt").write_text("".join(f"{t - times[0]:.6f}\n" for t in times))
    (root / "poses.txt").write_text("".join(f"{_row(pose[:3])}\n" for pose in poses))
    return root


def write_corrupt_recording(root: Path, frames: int = 4) -> Path:
    """A KITTI folder (calibration and times in order) whose scans are junk, not N x 4 float32."""
    root = Path(root)
    (root / "velodyne").mkdir(parents=True)
    (root / "calib.txt").write_text("".join(f"P{i}: {_row(P2)}\n" for i in range(4)) + f"Tr: {_row(TR[:3])}\n")
    (root / "times.txt").write_text("".join(f"{0.1 * k:.6f}\n" for k in range(frames)))
    rng = np.random.default_rng(7)
    for k in range(frames):
        (root / "velodyne" / f"{k:06d}.bin").write_bytes(rng.bytes(1001))
    return root


def write_pipeline(path: Path, backend: str = "kiss-icp", flush_every: int = 5) -> Path:
    """The pipeline every recording runs: no detection or removal (LiDAR only), ``backend``, no rerun."""
    path.write_text(
        f'[detector]\nname = "none"\n\n[removal]\nname = "none"\n\n[backend]\nname = "{backend}"\n\n'
        f"[output]\nflush_every = {flush_every}\n\n[rerun]\nenabled = false\n",
        encoding="utf-8",
    )
    return path


def _timed(function) -> float:
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recordings", type=int, default=16)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--backend", default="kiss-icp")
    parser.add_argument("--output", type=Path, default=REPO / "bench_results" / "batch.json")
    args = parser.parse_args(argv)
    if args.recordings < 16:
        parser.error("--recordings: at least 16 (the issue's minimum)")

    sys.path.insert(0, str(REPO / "examples"))
    import ray
    from bench_io import write_summary

    from dynfilter.batch import BatchSettings, run_batch
    from dynfilter.batch.gather import connect_ray
    from dynfilter.pipeline import run_pipeline

    scratch = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    try:
        print(f"writing {args.recordings} simulated recordings of {args.frames} frames ...", flush=True)
        recordings = [
            write_simulated_recording(scratch / "recordings" / f"world-{seed:03d}", args.frames, seed)
            for seed in range(args.recordings)
        ]
        pipeline = write_pipeline(scratch / "pipeline.toml", args.backend)
        load_start = os.getloadavg()
        wall: dict[str, float] = {}

        def run_loop():
            for recording in recordings:
                subprocess.run(
                    [sys.executable, "-m", "dynfilter.cli", "run", str(pipeline), "--set", "sensor.name='kitti'",
                     "--set", f"sensor.path='{recording}'", "--no-progress",
                     "--output", str(scratch / "run-loop" / recording.name)],
                    check=True, capture_output=True,
                )  # fmt: skip

        tables = tomllib.loads(pipeline.read_text(encoding="utf-8"))

        def pipeline_loop():
            for recording in recordings:
                config = {**tables, "sensor": {"name": "kitti", "path": str(recording)}}
                run_pipeline(config, scratch / "pipeline-loop" / recording.name)

        print("dynfilter run in a loop (a subprocess each) ...", flush=True)
        wall["dynfilter run loop"] = _timed(run_loop)
        print("run_pipeline in a loop (one process) ...", flush=True)
        wall["run_pipeline loop"] = _timed(pipeline_loop)
        ray_start_stop_s = {}
        for workers in (1, 2):
            print(f"dynfilter batch --workers {workers} ...", flush=True)
            settings = BatchSettings(
                config=pipeline,
                inputs=tuple(str(r) for r in recordings),
                output_dir=scratch / f"batch-{workers}",
                workers=workers,
                progress=False,
            )
            # Ray started here as run_batch would start it, so its start and stop are timed apart
            # from the tasks: a fixed cost per batch, not per recording.
            start = time.perf_counter()
            connect_ray(None)
            started = time.perf_counter()
            results_batch = run_batch(settings)
            finished = time.perf_counter()
            ray.shutdown()
            stopped = time.perf_counter()
            assert results_batch["batch"]["complete"] == args.recordings, results_batch["recordings"]
            label = f"batch, {workers} worker{'s' if workers > 1 else ''}"
            wall[label] = finished - started
            ray_start_stop_s[label] = (started - start) + (stopped - finished)
        n = args.recordings
        floor = wall["run_pipeline loop"]
        results = {
            "recordings": n,
            "frames_per_recording": args.frames,
            "backend": args.backend,
            "cores": os.cpu_count(),
            "load_average_at_start": [round(v, 2) for v in load_start],
            "load_average_at_end": [round(v, 2) for v in os.getloadavg()],
            "wall_s": {key: round(value, 2) for key, value in wall.items()},
            "s_per_recording": {key: round(value / n, 3) for key, value in wall.items()},
            "ray_start_and_stop_s": {key: round(value, 2) for key, value in ray_start_stop_s.items()},
            "speedup_2_workers_over_1": round(wall["batch, 1 worker"] / wall["batch, 2 workers"], 3),
            "ray_overhead_s_per_task": round((wall["batch, 1 worker"] - floor) / n, 3),
            "dynfilter_run_overhead_s_per_recording": round((wall["dynfilter run loop"] - floor) / n, 3),
        }
        print(f"\n{'way':<26}{'wall s':>9}{'s/recording':>13}  (batch: Ray start + stop apart, below)")
        for key, value in wall.items():
            print(f"{key:<26}{value:>9.1f}{value / n:>13.2f}")
        ray_s, run_s = results["ray_overhead_s_per_task"], results["dynfilter_run_overhead_s_per_recording"]
        print(
            f"2 workers over 1: x{results['speedup_2_workers_over_1']:.2f}; Ray overhead {ray_s:.2f} s/task against "
            f"{run_s:.2f} s/recording for dynfilter run (both over run_pipeline in one process); "
            f"Ray start + stop {ray_start_stop_s}; load {load_start}"
        )
        write_summary(args.output, results)
        print(f"wrote {args.output}")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
