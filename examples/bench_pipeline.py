"""End-to-end speed: the whole pipeline against the SLAM backend alone, on the same frames.

Frames of the simulated corridor (VLP-16 scan + one 640x480 RGB-D image) are
rendered once and kept in memory, so that the simulator's own cost is not counted
(a real sensor hands frames over for free). Then, side by side in one process:

* ``backend only``      -- no detection, no removal, KISS-ICP;
* ``full, sequential``  -- YOLOX-Nano, removal, KISS-ICP, one stage after another;
* ``full, overlapped``  -- the same with ``[pipeline] overlap = true``;
* ``full + rerun``      -- overlapped, logging to rerun (map every 10 frames).

Prints ms per frame (wall, median and p95 of the per-frame sum, per stage) and
frames/s, and the ratio full / backend-only; writes JSON.

    DYNFILTER_MODEL_DIR=../shared/models python examples/bench_pipeline.py [--frames 100] [--removal rgbd-cluster-nn] [--out bench_results/pipeline.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


from dynfilter import Provider, hookimpl
from dynfilter.config import build_provider, validate_config
from dynfilter.pipeline import STAGES, Pipeline
from dynfilter.plugins import Registry, plugin_manager

_FRAMES: list = []


class FramesInMemory:
    """Replays frames rendered beforehand."""

    def __init__(self):
        self._frames = _FRAMES

    def __len__(self):
        return len(self._frames)

    def frames(self):
        yield from self._frames


class _BenchPlugin:
    @hookimpl
    def dynfilter_providers(self):
        return [Provider("sensor", "frames-in-memory", FramesInMemory, "benchmark: frames rendered beforehand", ())]


def render_frames(preset: str, count: int) -> list:
    sensor = build_provider("sensor", "simulated-corridor", preset=preset, frames=count)
    return list(sensor.frames())


def run(registry: Registry, tables: dict, scratch: Path, name: str) -> dict:
    config = validate_config({"sensor": {"name": "frames-in-memory"}, **tables}, registry=registry)
    start = time.perf_counter()
    summary = Pipeline(config, scratch / name).run()
    wall = time.perf_counter() - start
    timings = summary["timings_ms"]
    return {
        "frames": summary["frames"],
        "wall_ms_per_frame": 1000.0 * wall / summary["frames"],
        "frames_per_s": summary["frames"] / wall,
        "stages_ms": {stage: {"median": t["median"], "p95": t["p95"]} for stage, t in timings.items()},
        "processing_median_ms": sum(t["median"] for s, t in timings.items() if s != "read"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--preset", default="walkers")
    parser.add_argument("--removal", default="rgbd-cluster-nn")
    parser.add_argument("--repeats", type=int, default=2, help="alternate the variants this many times; best kept")
    parser.add_argument("--out", type=Path, default=Path("bench_results/pipeline.json"))
    args = parser.parse_args()

    print(f"rendering {args.frames} frames of {args.preset} ...", flush=True)
    _FRAMES.extend(render_frames(args.preset, args.frames))
    manager = plugin_manager()
    manager.register(_BenchPlugin(), name="bench-pipeline")
    registry = Registry(manager)

    off = {"rerun": {"enabled": False}, "output": {"flush_every": 0}}
    full = {"detector": {"name": "yolo"}, "removal": {"name": args.removal}, "backend": {"name": "kiss-icp"}}
    pinned = {"detector": {"name": "yolo", "intra_op_threads": 1}, "removal": {"name": args.removal},
              "backend": {"name": "kiss-icp", "num_threads": 1}}
    variants = {
        "backend only": {"backend": {"name": "kiss-icp"}, **off},
        "full, sequential": {**full, **off},
        "full, overlapped": {**full, **off, "pipeline": {"overlap": True}},
        # On 2 cores, overlapping pays only when the two threads do not fight for both cores:
        # one intra-op thread for the detector, one for the backend.
        "full, overlapped, 1+1 threads": {**pinned, **off, "pipeline": {"overlap": True}},
        "full + rerun": {**pinned, "output": {"flush_every": 0}, "pipeline": {"overlap": True},
                         "rerun": {"enabled": True, "map_every": 10}},
    }
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as scratch:
        for repeat in range(args.repeats):  # alternate, so that load changes hit every variant alike
            for name, tables in variants.items():
                result = run(registry, tables, Path(scratch), f"{name}-{repeat}".replace(" ", "_").replace(",", ""))
                if name not in results or result["wall_ms_per_frame"] < results[name]["wall_ms_per_frame"]:
                    results[name] = result

    stages = list(STAGES)
    print(f"\n{'variant':<31}{'wall ms/frame':>14}{'frames/s':>10}" + "".join(f"{s + ' med/p95':>18}" for s in stages))
    for name, r in results.items():
        cells = "".join(f"{r['stages_ms'][s]['median']:>10.1f}/{r['stages_ms'][s]['p95']:<7.1f}" if s in r["stages_ms"]
                        else f"{'-':>18}" for s in stages)
        print(f"{name:<31}{r['wall_ms_per_frame']:>14.1f}{r['frames_per_s']:>10.1f}{cells}")
    base = results["backend only"]["wall_ms_per_frame"]
    for name in ("full, sequential", "full, overlapped", "full, overlapped, 1+1 threads"):
        print(f"{name}: {results[name]['wall_ms_per_frame'] / base:.2f} x the backend alone")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"frames": args.frames, "preset": args.preset, "removal": args.removal,
                                    "results": results,
                                    "ratio_full_sequential": results["full, sequential"]["wall_ms_per_frame"] / base,
                                    "ratio_full_overlapped": results["full, overlapped"]["wall_ms_per_frame"] / base,
                                    "ratio_full_overlapped_1_1": results["full, overlapped, 1+1 threads"]["wall_ms_per_frame"] / base},
                                   indent=2))
    print(f"JSON: {args.out}")


if __name__ == "__main__":
    main()
