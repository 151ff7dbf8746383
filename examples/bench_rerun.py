"""What the rerun recording costs: MB per frame and the rerun logger's milliseconds per frame.

    python examples/bench_rerun.py                  # walkers, KITTI raw, and the 2,000-frame flatness run
    python examples/bench_rerun.py --cases walkers  # one case
    python examples/bench_rerun.py --label before   # store under another label (e.g. on an older checkout)

Each case is a real ``dynfilter run`` (the same engine, rerun on, its default options
unless the case sets some); the rerun logger's ``dynfilter_frame_done`` is timed per
frame, in wall time and in the CPU time of the calling thread (robust to a busy machine;
rerun writes the file in its own thread). "late/early" is the CPU median of the last 200
frames over that of frames 100-300 (the acceptance: within 20 %). Results go to
``bench_results/rerun.json`` (merged by label).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from dynfilter.config import validate_config
from dynfilter.outputs import RECORDING_FILE
from dynfilter.pipeline import Pipeline

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DYNFILTER_SHARED", REPO.parent / "shared"))
RESULTS = REPO / "bench_results" / "rerun.json"

REMOVAL = {
    "detector": {"name": "ground-truth"},
    "removal": {"name": "rgbd-cluster-nn"},
    "backend": {"name": "simple-icp"},
}
CASES = {
    # the walkers preset, images on (640 x 480 RGB-D front camera)
    "walkers": ({"sensor": {"name": "simulated-corridor", "preset": "walkers"}, **REMOVAL}, 300),
    # KITTI raw: HDL-64 scans of 70k-114k points and 1242 x 375 images, no people, no poses
    "kitti_raw": (
        {
            "sensor": {"name": "kitti", "path": str(SHARED / "data" / "kitti_raw_traffic")},
            "backend": {"name": "simple-icp"},
        },
        20,
    ),
    # 2,000 frames back and forth, images on: does the logger's time grow with the run?
    "long_2000": (
        {
            "sensor": {"name": "simulated-corridor", "preset": "long", "frames": 2000},
            "detector": {"name": "ground-truth"},
            "removal": {"name": "rgbd-cluster-nn"},
            "backend": {"name": "odometry"},
        },
        2000,
    ),
}


class _TimedPipeline(Pipeline):
    """A pipeline whose rerun logger's per-frame hook is timed (the observer's own cost)."""

    logger_ms: list[float]
    logger_cpu_ms: list[float]

    def _observers(self):
        observers = super()._observers()
        self.logger_ms, self.logger_cpu_ms = [], []
        for observer in observers:
            if type(observer).__name__ == "RerunLogger":
                observer.dynfilter_frame_done = self._timed(observer.dynfilter_frame_done)
        return observers

    def _timed(self, hook):
        @functools.wraps(hook)  # keeps pluggy's hookimpl marker
        def timed(*args, **kwargs):
            start, cpu_start = time.perf_counter(), time.thread_time()
            hook(*args, **kwargs)
            self.logger_ms.append((time.perf_counter() - start) * 1000.0)
            # CPU time of this thread: what the logger costs, whatever else the machine runs
            self.logger_cpu_ms.append((time.thread_time() - cpu_start) * 1000.0)

        return timed


def run_case(name: str, rerun_options: dict) -> dict:
    raw, frames = CASES[name]
    raw = {**raw, "rerun": {"enabled": True, **rerun_options}, "output": {"evaluate": False}}
    with tempfile.TemporaryDirectory() as scratch:
        pipeline = _TimedPipeline(validate_config(raw), Path(scratch) / name, max_frames=frames)
        summary = pipeline.run()
        size = (Path(scratch) / name / RECORDING_FILE).stat().st_size
    ms, cpu = np.asarray(pipeline.logger_ms), np.asarray(pipeline.logger_cpu_ms)
    row = {
        "frames": summary["frames"],
        "mb_per_frame": round(size / 1e6 / summary["frames"], 4),
        "recording_mb": round(size / 1e6, 2),
        "logger_ms_median": round(float(np.median(ms)), 2),
        "logger_ms_p95": round(float(np.percentile(ms, 95)), 2),
        "logger_cpu_ms_median": round(float(np.median(cpu)), 2),
        "logger_cpu_ms_p95": round(float(np.percentile(cpu, 95)), 2),
        "load_average_1min": os.getloadavg()[0],
    }
    if len(cpu) >= 600:
        early, late = float(np.median(cpu[100:300])), float(np.median(cpu[-200:]))
        row.update(
            logger_cpu_ms_frames_100_300=round(early, 2),
            logger_cpu_ms_last_200=round(late, 2),
            late_over_early=round(late / early, 3),
        )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    parser.add_argument("--label", default="after", help="key in bench_results/rerun.json")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [rerun] option for every case, e.g. --set images=false",
    )
    args = parser.parse_args()
    options = {}
    for text in args.overrides:
        key, _, value = text.partition("=")
        try:
            options[key] = json.loads(value)  # numbers, true/false
        except json.JSONDecodeError:
            options[key] = value  # a string such as full
    rows = {name: run_case(name, options) for name in args.cases}
    print(
        f"{'case':<11}{'frames':>7}{'MB/frame':>10}{'rrd MB':>9}{'cpu ms med':>11}{'cpu p95':>8}"
        f"{'wall med':>9}{'late/early':>12}"
    )
    for name, row in rows.items():
        print(
            f"{name:<11}{row['frames']:>7}{row['mb_per_frame']:>10.3f}{row['recording_mb']:>9.1f}"
            f"{row['logger_cpu_ms_median']:>11.2f}{row['logger_cpu_ms_p95']:>8.2f}{row['logger_ms_median']:>9.2f}"
            f"{row.get('late_over_early', ''):>12}"
        )
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    results.setdefault(args.label, {}).update(rows)
    if options:
        results[args.label]["rerun_options"] = options
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
