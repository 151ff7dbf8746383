"""Benchmark of the ``yolo`` detector: speed, and recall/precision on the shared real data.

Speed (ms, median and p95 over ``--repeats`` runs after a warm-up):

* one image at the model's input size (416 x 416 for YOLOX-Nano), with 1 and 2
  onnxruntime intra-op threads -- the whole ``detect`` call and the inference alone;
* a frame of four camera images (640 x 480);
* one street image (616 x 514) without and with tiling.

Quality: the COCO / KITTI tracking 2D tables and the Argoverse per-point removal
table of ``eval_real_data.py`` (``--no-quality`` skips them).

Run: ``python examples/bench_detector.py [--out bench_results/detector.json]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_real_data  # noqa: E402  (beside this script)
from bench_io import write_summary  # noqa: E402  (the one way results are written)

from dynfilter.image_detection import image_frame, load_image  # noqa: E402
from dynfilter.types import Frame  # noqa: E402

TARGET_MS = 20.0


def timed(call, repeats: int, warmup: int = 3) -> dict:
    """Wall-clock median/p95 ms, and the median process CPU ms (all threads) per call.

    On a shared, loaded machine the wall clock includes waiting for a core; the
    CPU time does not, so with one thread it is what the call costs on an idle core.
    """
    for _ in range(warmup):
        call()
    samples, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        call()
        samples.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return {
        "median_ms": float(np.median(samples)),
        "p95_ms": float(np.percentile(samples, 95)),
        "cpu_median_ms": float(np.median(cpu)),
        "runs": repeats,
    }


def four_camera_frame(images: list[np.ndarray]) -> Frame:
    frame = image_frame(images[0])
    for index, image in enumerate(images[1:], start=1):
        view = image_frame(image).cameras[0]
        view.name = f"camera{index}"
        frame.cameras.append(view)
    return frame


def speed(repeats: int) -> list[dict]:
    eval_real_data._ensure_model_dir()
    shared = eval_real_data.shared_dir() / "data"
    coco = sorted((shared / "coco_person" / "images").glob("*.jpg"))
    street = load_image(shared / "argoverse_kitti_peds" / "image_2" / "000000.png")
    rows = []
    for threads in (1, 2):
        detector = eval_real_data.build("detector", "yolo", intra_op_threads=threads)
        size = (detector.input_height, detector.input_width)
        square = np.ascontiguousarray(load_image(coco[0])[: size[0], : size[1]])
        square = np.pad(square, ((0, size[0] - square.shape[0]), (0, size[1] - square.shape[1]), (0, 0)))
        tensor = np.zeros((1, 3, *size), np.float32)
        rows.append(
            {
                "case": f"{size[0]}x{size[1]} image, detect()",
                "threads": threads,
                "images": 1,
                **timed(lambda: detector.detect(image_frame(square)), repeats),
            }
        )
        rows.append(
            {
                "case": f"{size[0]}x{size[1]} inference only",
                "threads": threads,
                "images": 1,
                **timed(lambda: detector.session.run(None, {detector.input_name: tensor}), repeats),
            }
        )
    detector = eval_real_data.build("detector", "yolo", intra_op_threads=2)
    batch = [load_image(path)[:480, :640] for path in coco[:4]]
    frame = four_camera_frame(batch)
    row = {
        "case": "4 cameras (<=640x480), one frame",
        "threads": 2,
        "images": 4,
        **timed(lambda: detector.detect(frame), max(5, repeats // 2)),
    }
    row["per_image_median_ms"] = row["median_ms"] / 4
    rows.append(row)
    for tiles in ("none", "2x1", "2x2", "3x2"):
        tiled = eval_real_data.build("detector", "yolo", intra_op_threads=2, tiles=tiles)
        rows.append(
            {
                "case": f"616x514 street image, tiles {tiles}",
                "threads": 2,
                "images": 1,
                "views": 1 + (0 if tiled.tile_grid is None else tiled.tile_grid.count),
                **timed(lambda: tiled.detect(image_frame(street)), max(5, repeats // 2)),
            }
        )
    return rows


SPEED_COLUMNS = ["case", "threads", "images", "median_ms", "p95_ms", "cpu_median_ms"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench_results/detector.json"))
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--no-quality", action="store_true", help="only the speed table")
    args = parser.parse_args(argv)

    timings = speed(args.repeats)
    print("Speed (YOLOX-Nano, onnxruntime CPU)")
    print(eval_real_data.format_rows(timings, SPEED_COLUMNS))
    single = next(r for r in timings if r["threads"] == 2 and "detect()" in r["case"])
    verdict = "meets" if single["median_ms"] <= TARGET_MS else "MISSES"
    print(
        f"median {single['median_ms']:.1f} ms per model-size image with 2 threads: {verdict} the "
        f"{TARGET_MS:.0f} ms target"
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    if load is not None:
        print(f"(load average {load:.1f} on {os.cpu_count()} cores while measuring)")
    results = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "load_average_1min": load,
        },
        "speed": timings,
        "target_ms": TARGET_MS,
        "meets_target": single["median_ms"] <= TARGET_MS,
    }
    if not args.no_quality:
        quality = eval_real_data.run_all()
        print()
        eval_real_data.print_results(quality)
        results["quality"] = quality
    write_summary(args.out, results)
    print(f"\nwritten: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
