"""Filtered scans in front of a SLAM dynfilter did not write: KISS-ICP's own ``kiss_icp_pipeline`` (issue 18, item 3).

A ``walkers`` run of the simulated corridor (``--frames``, 300 by default: standing people,
walkers overtaking, meeting and following the robot) is exported through ``[output.scans]``
twice for each of two pipelines: with removal (the four-camera rig, the ground-truth detector and
the removal it gets by default: rgbd-cluster-nn with tracking and moving clusters) and without
(``[removal] name = "none"``), each as a KITTI-style folder and as a ROS 2 (sqlite3) bag.
``kiss_icp_pipeline``, unmodified, runs on each export (``FOLDER/velodyne``; the bag); its
poses (``<seq>_poses.npy``) give

* ATE: RMSE of its positions against the ground truth (both start at the first LiDAR pose);
* person points in its map: the scans it read (read back from the export: the .bin files,
  the bag's PointCloud2 messages) placed with its poses and thinned to one point per 5 cm
  voxel; a voxel is a person voxel when a point in it lies within 0.1 m of a ground-truth
  person point of its own scan (the frame's points whose ``point_instance_ids`` is a person).
  Person points are told in each scan's own frame: KISS-ICP's own pipeline, with no odometry,
  drifts along the straight corridor (bench_results/kiss_icp_own.json), and a map-frame test
  would count its pose errors, not the people in its map.

    python examples/bench_scans_out.py --frames 300 --out bench_results/scans_out.json
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from dynfilter.config import build_provider
from dynfilter.evaluation import trajectory_errors
from dynfilter.geometry import transform_points
from dynfilter.pipeline import run_pipeline

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_io import write_summary  # noqa: E402

PERSON_RADIUS_M = 0.1
MAP_VOXEL_M = 0.05
VARIANTS = ("removal", "none")
IMAGE_SIZE = {"image_width": 320, "image_height": 240}
EXPORTS = ("kitti", "ros2-bag")


def pipeline_config(variant: str, export: str, frames: int, path: Path) -> dict:
    # The rig's four cameras see all round: a front camera alone leaves the walkers behind the robot to
    # tracking and moving clusters (removal recall 0.59 on 20 frames, against 0.98 with the rig).
    sensor = {"name": "simulated-corridor", "preset": "walkers", "frames": frames, "cameras": 4, **IMAGE_SIZE}
    config = {"sensor": sensor, "backend": {"name": "kiss-icp"}}
    if variant == "removal":
        config["detector"] = {"name": "ground-truth"}  # and the removal a detector gets by default
    else:
        # Nothing to detect for: no images rendered (the LiDAR scans are the same, from the same seeds).
        config["removal"] = {"name": "none"}
        sensor["render_images"] = False
    scans = {"format": "kitti"} if export == "kitti" else {"format": "rosbag", "storage": "sqlite3"}
    config["output"] = {"flush_every": 50, "overview": False, "evaluate": False, "scans": {**scans, "path": str(path)}}
    config["rerun"] = {"enabled": False}
    return config


def ground_truth(frames: int) -> tuple[np.ndarray, list[np.ndarray], int]:
    """GT poses (N x 4 x 4), each frame's GT person points (LiDAR frame), points per run."""
    sensor = build_provider("sensor", "simulated-corridor", preset="walkers", frames=frames, render_images=False)
    poses, people, points = [], [], 0
    for frame in sensor.frames():
        truth = frame.ground_truth
        persons = [i for i, name in truth.instance_classes.items() if name == "person"]
        people.append(frame.points[np.isin(truth.point_instance_ids, persons)])
        poses.append(truth.pose)
        points += len(frame.points)
    return np.stack(poses), people, points


def exported_scans(export: str, path: Path) -> list[np.ndarray]:
    """The scans KISS-ICP read, in its order, read back from the export."""
    if export == "kitti":
        files = sorted((path / "velodyne").glob("*.bin"))
        return [np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3] for f in files]
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from dynfilter_sensors.ros_messages import pointcloud2_arrays

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(path) as reader:
        return [
            pointcloud2_arrays(typestore.deserialize_cdr(raw, connection.msgtype))["points"]
            for connection, _, raw in reader.messages()
            if connection.msgtype == "sensor_msgs/msg/PointCloud2"
        ]


def kiss_icp_poses(export: str, path: Path, work: Path) -> tuple[np.ndarray, float]:
    out = work / "kiss"
    shutil.rmtree(out, ignore_errors=True)
    data = path / "velodyne" if export == "kitti" else path
    start = time.perf_counter()
    subprocess.run(
        ["kiss_icp_pipeline", str(data)],
        check=True,
        env={**os.environ, "kiss_icp_out_dir": str(out)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    seconds = time.perf_counter() - start
    (poses_file,) = (out / "latest").glob("*_poses.npy")
    return np.load(poses_file), seconds


def person_points_in_map(scans: list[np.ndarray], poses: np.ndarray, people: list[np.ndarray]) -> tuple[int, int]:
    """(person voxels, voxels) of the map: the scans placed with ``poses``, one point per voxel."""
    placed, person = [], []
    for pose, scan, truth in zip(poses, scans, people):
        placed.append(transform_points(pose, scan))
        if len(truth) and len(scan):
            distances, _ = cKDTree(truth).query(scan, distance_upper_bound=PERSON_RADIUS_M)
            person.append(np.isfinite(distances))
        else:
            person.append(np.zeros(len(scan), dtype=bool))
    voxels = np.floor(np.concatenate(placed) / MAP_VOXEL_M).astype(np.int64)
    _, voxel_of = np.unique(voxels, axis=0, return_inverse=True)
    voxel_of = voxel_of.ravel()
    return len(np.unique(voxel_of[np.concatenate(person)])), int(voxel_of.max()) + 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--out", type=Path, default=Path("bench_results/scans_out.json"))
    parser.add_argument("--work", type=Path, help="keep the exports here (default: a temporary folder)")
    args = parser.parse_args(argv)
    if shutil.which("kiss_icp_pipeline") is None:
        parser.error("kiss_icp_pipeline (pip install kiss-icp) is not on PATH")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_scans_out."))
    gt_poses, people, points = ground_truth(args.frames)
    rows = []
    for variant in VARIANTS:
        for export in EXPORTS:
            path = work / f"{variant}-{export}"
            start = time.perf_counter()
            summary = run_pipeline(
                pipeline_config(variant, export, args.frames, path),
                output_dir=work / f"run-{variant}-{export}",
                overwrite=True,
            )
            run_seconds = time.perf_counter() - start
            assert summary["frames"] == args.frames and summary["points_in"] == points
            poses, kiss_seconds = kiss_icp_poses(export, path, work)
            scans = exported_scans(export, path)
            assert len(scans) == len(poses) == args.frames
            person, total = person_points_in_map(scans, poses, people)
            errors = trajectory_errors(list(poses), list(gt_poses))
            rows.append(
                {
                    "variant": variant,
                    "export": export,
                    "points_removed": summary["points_removed"],
                    "map_voxels": total,
                    "person_map_voxels": person,
                    "ate_rmse_m": errors["ate_rmse_m"],
                    "final_error_m": errors["final_translation_error_m"],
                    "pipeline_s": run_seconds,
                    "kiss_icp_s": kiss_seconds,
                }
            )
            print(f"{variant:8} {export:9} person voxels {person:6d} of {total:7d}  ATE {errors['ate_rmse_m']:.3f} m")
    by = {(row["variant"], row["export"]): row for row in rows}
    for export in EXPORTS:
        filtered, unfiltered = by[("removal", export)], by[("none", export)]
        filtered["person_reduction"] = 1.0 - filtered["person_map_voxels"] / max(unfiltered["person_map_voxels"], 1)
        filtered["ate_change_m"] = filtered["ate_rmse_m"] - unfiltered["ate_rmse_m"]
    print()
    print(f"{'export':10}{'removal':>9}{'person voxels':>15}{'map voxels':>12}{'ATE m':>8}{'fewer person':>14}")
    for row in rows:
        reduction = f"{100 * row['person_reduction']:.1f} %" if "person_reduction" in row else "-"
        print(
            f"{row['export']:10}{row['variant']:>9}{row['person_map_voxels']:>15d}{row['map_voxels']:>12d}"
            f"{row['ate_rmse_m']:>8.3f}{reduction:>14}"
        )
    write_summary(
        args.out,
        {
            "benchmark": "bench_scans_out",
            "frames": args.frames,
            "preset": "walkers",
            "person_radius_m": PERSON_RADIUS_M,
            "map_voxel_m": MAP_VOXEL_M,
            "gt_person_points": int(sum(map(len, people))),
            "runs": rows,
        },
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
