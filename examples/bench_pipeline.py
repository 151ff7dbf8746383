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

    DYNFILTER_MODEL_DIR=../shared/models python examples/bench_pipeline.py [--frames 100] \
        [--removal rgbd-cluster-nn] [--out bench_results/pipeline.json]

``--recorded``: the same question on files read from disk. The simulated run (with
depth) is written once as a KITTI odometry-style folder (``velodyne/*.bin``,
``image_2`` and 16-bit ``depth_2`` PNGs) and as a ROS 2 bag (PointCloud2, rgb8 and
16UC1 images, CameraInfo); on each, and on the shared KITTI raw HDL-64 frames, these
run interleaved (``--repeats`` rounds, medians over the rounds):

* ``kiss-icp API``  -- ``kiss_icp.kiss_icp.KissICP`` itself on the same scans (read
  as KISS-ICP's KITTI loader reads them, or from the bag), with the voxel size, range
  and threads of dynfilter's ``kiss-icp`` defaults: the reference;
* ``dynfilter kiss-icp, no detection``;
* ``dynfilter full (defaults)`` -- YOLOX-Nano, ``rgbd-cluster-nn``, ``kiss-icp``, every
  option at its default (so overlapped where there are 2+ cores) except the observers, as in
  every dynfilter variant: ``[rerun] enabled = false``, ``[output] flush_every = 0``
  (``QUIET_TABLES``: the reference logs and writes nothing);
* ``dynfilter full, overlap = false``;
* ``dynfilter full, verify off`` -- the defaults with ``[removal.verify] enabled = false``: what the
  LiDAR verification of every detection costs.

Wall and CPU (``time.process_time``) ms per frame of the whole run, per-stage medians and p95 (the
pipeline's own timings; ``read`` is the time the main loop waits for a frame), the ratio to the
reference; and the run split in two: the frame loop (``summary.json``'s ``throughput``: the mean
wall time of one pass, frame in to observers done -- what a robot streaming for hours sees) and the
one-off finish (final map, overview, trajectory files), each with its ratio. The reference has no
finish. Writes ``bench_results/pipeline_recorded.json``.

    DYNFILTER_MODEL_DIR=../shared/models python examples/bench_pipeline.py --recorded [--frames 120] [--repeats 3]

``--components``: the parts alone, added to that JSON under ``components``: the kitti
reader on a VLP-16 + 640x480 RGB-D folder (decoding in the caller, and the wait of a
consumer busy 30 ms per frame with reading ahead), ground-truth labelling of the
Argoverse frame's pedestrian boxes (all at once, box by box), the default removal of 0..8
people (ground-truth boxes, ``tests/removal_scenes.py``; the strategy alone and followed by the
LiDAR verification, as the remove stage runs them), and one bare YOLOX-Nano
inference on 1 and 2 threads (the least a detecting pipeline can cost per frame here).

    DYNFILTER_MODEL_DIR=../shared/models python examples/bench_pipeline.py --components
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from dynfilter import Provider, hookimpl
from dynfilter.config import build_provider, validate_config
from dynfilter.pipeline import STAGES, Pipeline
from dynfilter.plugins import Registry, load_registry, plugin_manager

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
        return [Provider("sensor", "frames-in-memory", FramesInMemory, "benchmark: frames rendered beforehand")]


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


# ---------------------------------------------------------------------------------------------------
# Recorded mode: the same comparison on files read from disk, against KISS-ICP's own API.
# ---------------------------------------------------------------------------------------------------

RECORDED_VARIANTS = (
    "kiss-icp API",
    "dynfilter kiss-icp, no detection",
    "dynfilter full (defaults)",
    "dynfilter full, overlap = false",
)
#: The full pipeline of the issue: YOLOX-Nano, the paper's removal, KISS-ICP, each with its defaults.
FULL_TABLES = {"detector": {"name": "yolo"}, "removal": {"name": "rgbd-cluster-nn"}, "backend": {"name": "kiss-icp"}}
QUIET_TABLES = {"rerun": {"enabled": False}, "output": {"flush_every": 0}}


def write_kitti_recording(frames: list, root: Path) -> Path:
    """A KITTI odometry-style folder of simulated frames: velodyne/*.bin, image_2 + 16-bit depth_2 PNGs,
    calib.txt (P2 = K [I | 0], Tr = T_camera_lidar) and times.txt."""
    import cv2
    import numpy as np

    for folder in ("velodyne", "image_2", "depth_2"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for k, frame in enumerate(frames):
        intensity = frame.intensity if frame.intensity is not None else np.zeros(len(frame.points), np.float32)
        np.c_[frame.points, intensity].astype(np.float32).tofile(root / "velodyne" / f"{k:06d}.bin")
        view = frame.cameras[0]
        cv2.imwrite(str(root / "image_2" / f"{k:06d}.png"), cv2.cvtColor(view.image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth_2" / f"{k:06d}.png"), depth_millimetres(view.depth))
    view = frames[0].cameras[0]
    P2 = np.hstack([view.intrinsics.matrix, np.zeros((3, 1))])
    row = lambda m: " ".join(f"{v:.12e}" for v in np.asarray(m).ravel())  # noqa: E731
    (root / "calib.txt").write_text(
        "".join(f"P{i}: {row(P2)}\n" for i in range(4)) + f"Tr: {row(view.T_camera_lidar[:3])}\n"
    )
    t0 = frames[0].timestamp
    (root / "times.txt").write_text("".join(f"{f.timestamp - t0:.6f}\n" for f in frames))
    return root


def depth_millimetres(depth):
    import numpy as np

    valid = np.isfinite(depth) & (depth > 0)
    return np.where(valid, np.clip(np.round(depth * 1000.0), 0, 65535), 0).astype(np.uint16)


def write_ros2_bag(frames: list, path: Path) -> Path:
    """A ROS 2 bag (sqlite3) of the same frames: PointCloud2 (x y z intensity), rgb8 Image, 16UC1 depth,
    CameraInfo; the extrinsics go to the sensor's ``T_camera_lidar`` option."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from dynfilter_sensors import ros_messages as rm

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    topics = {
        "/points": "sensor_msgs/msg/PointCloud2",
        "/color": "sensor_msgs/msg/Image",
        "/depth": "sensor_msgs/msg/Image",
        "/camera_info": "sensor_msgs/msg/CameraInfo",
    }
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        connections = {t: writer.add_connection(t, kind, typestore=typestore) for t, kind in topics.items()}
        for frame in frames:
            t = 100.0 + frame.timestamp
            view = frame.cameras[0]
            messages = [
                ("/points", rm.make_pointcloud2(typestore, t, "lidar", frame.points, frame.intensity)),
                ("/color", rm.make_image(typestore, t, "camera", view.image, "rgb8")),
                ("/depth", rm.make_image(typestore, t, "camera", depth_millimetres(view.depth), "16UC1")),
                ("/camera_info", rm.make_camera_info(typestore, t, "camera", view.intrinsics)),
            ]
            for topic, message in messages:
                writer.write(connections[topic], int(round(t * 1e9)), typestore.serialize_cdr(message, topics[topic]))
    return path


def bag_sensor_table(path: Path, T_camera_lidar) -> dict:
    return {
        "name": "rosbag",
        "path": str(path),
        "lidar_topic": "/points",
        "image_topic": "/color",
        "depth_topic": "/depth",
        "camera_info_topic": "/camera_info",
        "T_camera_lidar": [float(v) for v in T_camera_lidar.ravel()],
    }


def kitti_scans(root: Path):
    """The reference's reader: KITTI .bin scans as KISS-ICP's own KITTI dataloader reads them."""
    import numpy as np

    for path in sorted((root / "velodyne").glob("*.bin")) or sorted((root / "velodyne_points" / "data").glob("*.bin")):
        yield np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def bag_scans(path: Path):
    """The reference's reader for the bag: the PointCloud2 messages, x y z."""
    import numpy as np
    from rosbags.highlevel import AnyReader

    from dynfilter_sensors.ros_messages import pointcloud2_arrays

    with AnyReader([Path(path)]) as reader:
        connections = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        for connection, _, raw in reader.messages(connections=connections):
            yield pointcloud2_arrays(reader.deserialize(raw, connection.msgtype))["points"].astype(np.float64)


def run_kiss_icp_api(scans, backend_options: dict) -> dict:
    """KISS-ICP's own pipeline object on the scans: the same voxel size, range and threads as the
    dynfilter backend's defaults; read and register timed per frame, wall and CPU."""
    import numpy as np
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()
    config.data.max_range, config.data.min_range = backend_options["max_range"], backend_options["min_range"]
    config.data.deskew = False  # the .bin scans have no point times
    config.mapping.voxel_size = backend_options["voxel_size"]
    config.registration.max_num_threads = backend_options["num_threads"]
    odometry = KissICP(config)
    timings = {"read": [], "register": []}
    frames = 0
    wall, cpu = time.perf_counter(), time.process_time()
    iterator = iter(scans)
    while True:
        start = time.perf_counter()
        try:
            points = next(iterator)
        except StopIteration:
            break
        timings["read"].append((time.perf_counter() - start) * 1000.0)
        start = time.perf_counter()
        odometry.register_frame(points, np.empty(0))
        timings["register"].append((time.perf_counter() - start) * 1000.0)
        frames += 1
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return _recorded_result(frames, wall, cpu, timings)


def _recorded_result(frames: int, wall: float, cpu: float, timings: dict) -> dict:
    import numpy as np

    return {
        "frames": frames,
        "wall_ms_per_frame": 1000.0 * wall / frames,
        "cpu_ms_per_frame": 1000.0 * cpu / frames,
        "frames_per_s": frames / wall,
        "loop_ms_per_frame": 1000.0 * wall / frames,  # replaced by the pipeline's own loop time for dynfilter
        "finish_s": 0.0,
        "stages_ms": {
            stage: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
            for stage, v in timings.items()
            if len(v)
        },
    }


def run_dynfilter(tables: dict, scratch: Path) -> dict:
    """One pipeline run (built first, so that loading the model is not counted); wall and CPU per frame."""
    config = validate_config({**QUIET_TABLES, **tables})
    pipeline = Pipeline(config, scratch)
    wall, cpu = time.perf_counter(), time.process_time()
    summary = pipeline.run()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    result = _recorded_result(summary["frames"], wall, cpu, {})
    result["stages_ms"] = {
        stage: {"median": t["median"], "p95": t["p95"]} for stage, t in summary["timings_ms"].items()
    }
    result["threads"] = summary["threads"]
    result["points_removed"] = summary["points_removed"]
    # The frame loop alone (a robot's steady state) and the one-off finish (final map, overview, files).
    result["loop_ms_per_frame"] = summary["throughput"]["frame_wall_ms"]["mean"]
    result["finish_s"] = summary["throughput"]["finish_s"]
    return result


def recorded_variants(sensor: dict, reference_scans, backend_options: dict) -> dict:
    """Variant name -> a function running it once."""
    return {
        "kiss-icp API": lambda scratch: run_kiss_icp_api(reference_scans(), backend_options),
        "dynfilter kiss-icp, no detection": lambda scratch: run_dynfilter(
            {"sensor": sensor, "backend": {"name": "kiss-icp"}}, scratch
        ),
        "dynfilter full (defaults)": lambda scratch: run_dynfilter({"sensor": sensor, **FULL_TABLES}, scratch),
        "dynfilter full, overlap = false": lambda scratch: run_dynfilter(
            {"sensor": sensor, **FULL_TABLES, "pipeline": {"overlap": False}}, scratch
        ),
        # What the LiDAR verification of every detection (issue 16, on by default) costs indoors.
        "dynfilter full, verify off": lambda scratch: run_dynfilter(
            {"sensor": sensor, **FULL_TABLES, "removal": {**FULL_TABLES["removal"], "verify": {"enabled": False}}},
            scratch,
        ),
    }


def interleaved(variants: dict, repeats: int, scratch: Path) -> dict:
    """Every variant ``repeats`` times, alternating; per variant the median over repeats of each figure."""
    import numpy as np

    runs: dict[str, list[dict]] = {name: [] for name in variants}
    for repeat in range(repeats):
        for name, run_once in variants.items():
            folder = scratch / f"{name}-{repeat}".replace(" ", "_").replace(",", "").replace("=", "")
            runs[name].append(run_once(folder))
            print(
                f"  {name:<34} repeat {repeat + 1}: {runs[name][-1]['wall_ms_per_frame']:7.1f} ms/frame wall, "
                f"{runs[name][-1]['cpu_ms_per_frame']:7.1f} CPU",
                flush=True,
            )
    table = {}
    for name, results in runs.items():
        median = lambda key: float(np.median([r[key] for r in results]))  # noqa: E731
        stages = {
            stage: {q: float(np.median([r["stages_ms"][stage][q] for r in results])) for q in ("median", "p95")}
            for stage in results[0]["stages_ms"]
        }
        table[name] = {
            "frames": results[0]["frames"],
            "repeats": len(results),
            "wall_ms_per_frame": median("wall_ms_per_frame"),
            "cpu_ms_per_frame": median("cpu_ms_per_frame"),
            "frames_per_s": median("frames_per_s"),
            "loop_ms_per_frame": median("loop_ms_per_frame"),
            "finish_s": median("finish_s"),
            "wall_ms_per_frame_runs": [round(r["wall_ms_per_frame"], 2) for r in results],
            "stages_ms": stages,
            **({"threads": results[0]["threads"]} if "threads" in results[0] else {}),
        }
    reference = table["kiss-icp API"]["wall_ms_per_frame"]
    for row in table.values():
        row["ratio_to_kiss_icp_api"] = row["wall_ms_per_frame"] / reference
        row["loop_ratio_to_kiss_icp_api"] = row["loop_ms_per_frame"] / reference
        row["loop_frames_per_s"] = 1000.0 / row["loop_ms_per_frame"]
    return table


def print_recorded(title: str, table: dict) -> None:
    stages = list(STAGES)
    print(
        f"\n{title}\n{'variant':<34}{'wall ms':>9}{'CPU ms':>8}{'ratio':>7}{'Hz':>6}"
        f"{'loop ms':>9}{'ratio':>7}{'Hz':>6}{'finish s':>9}" + "".join(f"{s + ' med/p95':>16}" for s in stages)
    )
    for name, r in table.items():
        cells = "".join(
            f"{r['stages_ms'][s]['median']:>8.1f}/{r['stages_ms'][s]['p95']:<7.1f}"
            if s in r["stages_ms"]
            else f"{'-':>16}"
            for s in stages
        )
        print(
            f"{name:<34}{r['wall_ms_per_frame']:>9.1f}{r['cpu_ms_per_frame']:>8.1f}"
            f"{r['ratio_to_kiss_icp_api']:>7.2f}{r['frames_per_s']:>6.1f}"
            f"{r['loop_ms_per_frame']:>9.1f}{r['loop_ratio_to_kiss_icp_api']:>7.2f}{r['loop_frames_per_s']:>6.1f}"
            f"{r['finish_s']:>9.2f}{cells}"
        )


def main_recorded(args) -> None:
    """Write the walkers run as a KITTI folder and a ROS 2 bag, then compare on those and on KITTI raw."""
    import os

    from dynfilter.thread_plan import limit_blas_threads

    limit_blas_threads()  # as the pipeline does; the reference gets it too
    backend_options = {
        option.name: option.default for option in load_registry().get("backend", "kiss-icp").provider.options
    }
    results: dict = {
        "preset": args.preset,
        "frames": args.frames,
        "repeats": args.repeats,
        "cores": os.cpu_count(),
        "load_average_at_start": os.getloadavg(),
        "datasets": {},
    }
    with tempfile.TemporaryDirectory() as scratch_name:
        scratch = Path(scratch_name)
        print(f"rendering {args.frames} frames of {args.preset} (with depth) and writing them to disk ...", flush=True)
        frames = render_frames(args.preset, args.frames)
        kitti = write_kitti_recording(frames, scratch / "kitti")
        bag = write_ros2_bag(frames, scratch / "bag")
        T_camera_lidar = frames[0].cameras[0].T_camera_lidar
        del frames
        datasets = {
            "walkers KITTI folder (VLP-16 + 640x480 RGB-D PNGs)": (
                {"name": "kitti", "path": str(kitti)},
                lambda: kitti_scans(kitti),
            ),
            "walkers ROS 2 bag (same frames)": (bag_sensor_table(bag, T_camera_lidar), lambda: bag_scans(bag)),
        }
        if args.kitti_raw.is_dir():
            datasets["KITTI raw HDL-64 (shared, colour only)"] = (
                {"name": "kitti", "path": str(args.kitti_raw)},
                lambda: kitti_scans(args.kitti_raw),
            )
        for index, (title, (sensor, reference)) in enumerate(datasets.items()):
            print(f"\n{title}", flush=True)
            runs = scratch / f"runs-{index}"  # each dataset's runs in folders of their own
            table = interleaved(recorded_variants(sensor, reference, backend_options), args.repeats, runs)
            print_recorded(title, table)
            results["datasets"][title] = table
        results["load_average_at_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"JSON: {args.out}")


# ---------------------------------------------------------------------------------------------------
# --components: the per-part targets, each timed alone (wall and CPU, medians of repeats).
# ---------------------------------------------------------------------------------------------------


def _timed(function, repeats: int) -> dict:
    import numpy as np

    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        function()
        wall.append((time.perf_counter() - start) * 1000.0)
        cpu.append((time.process_time() - start_cpu) * 1000.0)
    return {
        "wall_ms_median": float(np.median(wall)),
        "cpu_ms_median": float(np.median(cpu)),
        "wall_ms_p95": float(np.percentile(wall, 95)),
    }


def read_timings(root: Path, frames: int) -> dict:
    """The kitti reader on a VLP-16 + 640x480 RGB-D folder: decoding a frame in the caller's thread,
    and what a consumer busy ~30 ms per frame (a pipeline's detection and registration) waits with
    reading ahead -- the pipeline's ``read`` stage."""
    import numpy as np

    from dynfilter.config import build_provider

    count = min(frames, len(build_provider("sensor", "kitti", path=str(root))))

    def per_frame(timing: dict) -> dict:
        return {key: value / count for key, value in timing.items()}

    # Images unused (no detector, no rerun images): with decode_images = on-demand the PNGs are never
    # decoded; "eager" decodes them with each frame (what a run that uses the images pays).
    lazy = build_provider("sensor", "kitti", path=str(root))
    unused = per_frame(_timed(lambda: [lazy.read(k) for k in range(count)], 1))
    sensor = build_provider("sensor", "kitti", path=str(root), decode_images="eager")
    inline = per_frame(_timed(lambda: [sensor.read(k) for k in range(count)], 1))
    waits = []
    iterator = sensor.frames()
    while True:
        start = time.perf_counter()
        try:
            next(iterator)
        except StopIteration:
            break
        waits.append((time.perf_counter() - start) * 1000.0)
        busy_until = time.perf_counter() + 0.03
        while time.perf_counter() < busy_until:  # the consumer's work (holding the GIL, like Python code)
            pass
    return {
        "decode_in_caller_ms_per_frame": inline,
        "images_unused_on_demand_ms_per_frame": unused,
        "read_ahead_wait_ms": {"median": float(np.median(waits)), "p95": float(np.percentile(waits, 95))},
        "frames": len(waits),
    }


def labelling_timings(argoverse: Path, repeats: int) -> dict:
    """Ground-truth point labels of the Argoverse frame 000000's pedestrian boxes: all at once and box by box."""
    from dynfilter.geometry import transform_points
    from dynfilter_sensors import kitti_formats as kf

    points, _ = kf.read_velodyne_bin(argoverse / "velodyne" / "000000.bin")
    labels = kf.read_object_labels(argoverse / "label_2" / "000000.txt")
    people = [label for label in labels if label.is_person()]
    boxes = [(k, label) for k, label in enumerate(people, start=1) if label.has_valid_box_3d]
    calibration = kf.read_calibration(argoverse / "calib" / "000000.txt")
    points_rect = transform_points(calibration.T_cam0_velo, points)

    def box_by_box():
        import numpy as np

        ids = np.zeros(len(points_rect), dtype=np.int32)
        for instance_id, label in boxes:
            ids[kf.points_in_box_mask(points_rect, label) & (ids == 0)] = instance_id

    return {
        "points": len(points),
        "boxes": len(boxes),
        "all_at_once": _timed(lambda: kf.label_points_in_boxes(points_rect, boxes, 0), repeats),
        "box_by_box": _timed(box_by_box, max(1, repeats // 5)),
    }


def removal_timings(repeats: int) -> dict:
    """Default removal of 0..8 people, ground-truth boxes, on one synthetic frame (tests/removal_scenes.py:
    eight people in two rows in front of a wall, VLP-16-like scan, 640x480 RGB-D): the strategy
    (``rgbd-cluster-nn``) alone, and followed by the LiDAR verification of every detection (on by
    default: what the pipeline's remove stage runs)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from removal_scenes import eight_people_frame, registry_factory, truth_detections

    from dynfilter.removal.person_verification import PersonVerifier

    frame = eight_people_frame()
    detections = truth_detections(frame)
    strategy = registry_factory("removal", "rgbd-cluster-nn")
    verifier = PersonVerifier()
    table, verified = {}, {}
    for count in (0, 1, 2, 4, 8):
        chosen = detections[:count]
        table[str(count)] = _timed(lambda: strategy.remove(frame, chosen), repeats)
        verified[str(count)] = _timed(lambda: verifier.apply(frame, chosen, strategy.remove(frame, chosen)), repeats)

    def per_person(by_people: dict) -> dict:
        eight, one, none = (by_people[k]["cpu_ms_median"] for k in ("8", "1", "0"))
        return {
            "cpu_ms_per_additional_person": (eight - none) / 8,
            "cpu_ms_per_additional_person_1_to_8": (eight - one) / 7,
        }

    return {
        "scan_points": len(frame.points),
        "by_people": table,
        **per_person(table),
        "with_verification": {"by_people": verified, **per_person(verified)},
    }


def inference_timings(repeats: int) -> dict:
    """One bare YOLOX-Nano inference (onnxruntime ``session.run`` on a 416x416 input, nothing around it)
    on 1 and on 2 threads: the floor under any detecting pipeline's cost per frame on this machine."""
    import numpy as np

    from dynfilter.config import build_provider

    table = {}
    for threads in (1, 2):
        detector = build_provider("detector", "yolo", intra_op_threads=threads)
        tensor = np.full((1, 3, detector.input_height, detector.input_width), 114.0, dtype=np.float32)
        run = lambda: detector.session.run(None, {detector.input_name: tensor})  # noqa: E731
        for _ in range(5):  # warm-up: onnxruntime allocates on the first runs
            run()
        table[f"{threads}_threads"] = _timed(run, repeats)
    return table


def main_components(args) -> None:
    import os

    from dynfilter.thread_plan import limit_blas_threads

    limit_blas_threads()
    shared = Path(os.environ.get("DYNFILTER_SHARED", "../shared")) / "data"
    components: dict = {"load_average_at_start": os.getloadavg()}
    with tempfile.TemporaryDirectory() as scratch:
        frames = render_frames(args.preset, 30)
        root = write_kitti_recording(frames, Path(scratch) / "kitti")
        del frames
        components["read_vlp16_rgbd"] = read_timings(root, 30)
    components["gt_labelling_argoverse"] = labelling_timings(shared / "argoverse_kitti_peds", 20)
    components["removal_8_people"] = removal_timings(15)
    components["yolox_nano_bare_inference"] = inference_timings(40)
    components["load_average_at_end"] = os.getloadavg()
    print(json.dumps(components, indent=1))
    existing = json.loads(args.out.read_text()) if args.out.is_file() else {}
    existing["components"] = components
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(existing, indent=1))
    print(f"JSON: {args.out} (components)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=None, help="frames (default: 100; --recorded: 120)")
    parser.add_argument("--preset", default="walkers")
    parser.add_argument("--removal", default="rgbd-cluster-nn")
    parser.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="alternate the variants this many times (default 2, best kept; --recorded: 3, medians)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="JSON (default bench_results/pipeline.json; --recorded: pipeline_recorded.json)",
    )
    parser.add_argument("--recorded", action="store_true", help="read the frames from files written to disk")
    parser.add_argument(
        "--components",
        action="store_true",
        help="time the reader, GT labelling and removal alone; added to the --recorded JSON",
    )
    parser.add_argument(
        "--kitti-raw",
        type=Path,
        default=Path(os.environ.get("DYNFILTER_SHARED", "../shared")) / "data" / "kitti_raw_traffic",
        help="--recorded: the KITTI raw folder (skipped if absent)",
    )
    args = parser.parse_args()
    if args.components:
        args.out = args.out or Path("bench_results/pipeline_recorded.json")
        return main_components(args)
    if args.recorded:
        args.frames, args.repeats = args.frames or 120, args.repeats or 3
        args.out = args.out or Path("bench_results/pipeline_recorded.json")
        return main_recorded(args)
    args.frames, args.repeats = args.frames or 100, args.repeats or 2
    args.out = args.out or Path("bench_results/pipeline.json")

    print(f"rendering {args.frames} frames of {args.preset} ...", flush=True)
    _FRAMES.extend(render_frames(args.preset, args.frames))
    manager = plugin_manager()
    manager.register(_BenchPlugin(), name="bench-pipeline")
    registry = Registry(manager)

    off = {"rerun": {"enabled": False}, "output": {"flush_every": 0}}
    full = {"detector": {"name": "yolo"}, "removal": {"name": args.removal}, "backend": {"name": "kiss-icp"}}
    pinned = {
        "detector": {"name": "yolo", "intra_op_threads": 1},
        "removal": {"name": args.removal},
        "backend": {"name": "kiss-icp", "num_threads": 1},
    }
    variants = {
        "backend only": {"backend": {"name": "kiss-icp"}, **off},
        "full, sequential": {**full, **off},
        "full, overlapped": {**full, **off, "pipeline": {"overlap": True}},
        # On 2 cores, overlapping pays only when the two threads do not fight for both cores:
        # one intra-op thread for the detector, one for the backend.
        "full, overlapped, 1+1 threads": {**pinned, **off, "pipeline": {"overlap": True}},
        "full + rerun": {
            **pinned,
            "output": {"flush_every": 0},
            "pipeline": {"overlap": True},
            "rerun": {"enabled": True, "map_every": 10},
        },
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
        cells = "".join(
            f"{r['stages_ms'][s]['median']:>10.1f}/{r['stages_ms'][s]['p95']:<7.1f}"
            if s in r["stages_ms"]
            else f"{'-':>18}"
            for s in stages
        )
        print(f"{name:<31}{r['wall_ms_per_frame']:>14.1f}{r['frames_per_s']:>10.1f}{cells}")
    base = results["backend only"]["wall_ms_per_frame"]
    for name in ("full, sequential", "full, overlapped", "full, overlapped, 1+1 threads"):
        print(f"{name}: {results[name]['wall_ms_per_frame'] / base:.2f} x the backend alone")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "frames": args.frames,
                "preset": args.preset,
                "removal": args.removal,
                "results": results,
                "ratio_full_sequential": results["full, sequential"]["wall_ms_per_frame"] / base,
                "ratio_full_overlapped": results["full, overlapped"]["wall_ms_per_frame"] / base,
                "ratio_full_overlapped_1_1": results["full, overlapped, 1+1 threads"]["wall_ms_per_frame"] / base,
            },
            indent=2,
        )
    )
    print(f"JSON: {args.out}")


if __name__ == "__main__":
    main()
