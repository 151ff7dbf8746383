"""Filtered scans in front of a SLAM dynfilter did not write: KISS-ICP's own ``kiss_icp_pipeline`` (issue 18, item 3).

A ``walkers`` run of the simulated corridor (``--frames``, 300 by default: standing people,
walkers overtaking, meeting and following the robot) is exported through ``[output.scans]``
twice for each of two pipelines: with removal (the four-camera rig, the ground-truth detector and
the removal it gets by default: rgbd-cluster-nn with tracking and moving clusters) and without
(``[removal] name = "none"``), each as a KITTI-style folder and as a ROS 2 (sqlite3) bag.
``kiss_icp_pipeline``, unmodified, runs on each export (``FOLDER/velodyne``; the bag) with each
config of ``--kiss-config``; its poses (``<seq>_poses.npy``) give

* ATE: RMSE of its positions against the ground truth (both start at the first LiDAR pose);
* person points in its map: the scans it read (read back from the export: the .bin files,
  the bag's PointCloud2 messages) placed with its poses and thinned to one point per 5 cm
  voxel; a voxel is a person voxel when a point in it lies within 0.1 m of a ground-truth
  person point of its own scan (the frame's points whose ``point_instance_ids`` is a person).
  Person points are told in each scan's own frame, so that a drifting run's pose errors are
  not counted as people in its map.

KISS-ICP configs (``--kiss-config``, both by default):

``default``
    no ``--config``: KISS-ICP's defaults, ``max_range`` 100 m and so ``voxel_size`` 1 m
    (max_range / 100), made for cars on roads, not for a 2.8 m wide corridor.
``indoor``
    :data:`INDOOR_KISS_YAML`, written into the work folder and passed as ``--config``: the
    values dynfilter's own ``kiss-icp`` backend runs KISS-ICP with (its option defaults, for every
    key KISS-ICP's config has: voxel 0.25 m, range 0.3-30 m, one thread), chosen by that rule and
    not by trying values on this run; ``tests/test_bench_scans_out.py`` checks that KISS-ICP's own
    ``load_config`` reads it as the backend's config. This is the acceptance row: an indoor robot's
    user passes a config like it.

Neither config lets KISS-ICP track this corridor: its point-to-point ICP matches the VLP-16's
rings on the floor and ceiling, which look the same wherever the robot is and pull it towards
zero motion; KISS-ICP's config has no key to leave them out (dynfilter's backend registers only
LiDAR heights ``registration_z_range``, [-0.5, 1.3] m, for this reason). So the KITTI folders
are also run once more, as a diagnostic (rows ``kitti-band``, not the acceptance figure): the
same ``indoor`` config on a copy of each folder keeping only the points in that height band,
the band of dynfilter's backend defaults, to show what the ATE does once KISS-ICP tracks.

For scale, rows ``ground-truth`` (KITTI only): perfect removal, the unfiltered folder's scans
minus exactly their ground-truth person points, through the same configs (and the band).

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
#: The rows' variants: the two pipelines' and "ground-truth", perfect removal for scale (module docstring).
ROW_VARIANTS = ("removal", "ground-truth", "none")
IMAGE_SIZE = {"image_width": 320, "image_height": 240}
EXPORTS = ("kitti", "ros2-bag")
KISS_CONFIGS = ("default", "indoor")
#: The diagnostic rows' LiDAR-frame height band: dynfilter's kiss-icp backend's registration_z_range.
HEIGHT_BAND_M = (-0.5, 1.3)
#: ``kiss_icp_pipeline --config`` for the ``indoor`` rows: dynfilter's kiss-icp backend's defaults
#: (plugins/backends/kiss_icp.py) for every key of KISS-ICP's config (module docstring).
INDOOR_KISS_YAML = """\
data:
  max_range: 30.0
  min_range: 0.3
  deskew: true
mapping:
  voxel_size: 0.25
  max_points_per_voxel: 20
adaptive_threshold:
  initial_threshold: 2.0
  min_motion_th: 0.1
registration:
  max_num_iterations: 500
  convergence_criterion: 0.0001
  max_num_threads: 1
"""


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


def ground_truth(frames: int) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray], int]:
    """GT poses (N x 4 x 4), each frame's GT person points (LiDAR frame) and person mask, points per run."""
    sensor = build_provider("sensor", "simulated-corridor", preset="walkers", frames=frames, render_images=False)
    poses, people, masks, points = [], [], [], 0
    for frame in sensor.frames():
        truth = frame.ground_truth
        persons = [i for i, name in truth.instance_classes.items() if name == "person"]
        masks.append(np.isin(truth.point_instance_ids, persons))
        people.append(frame.points[masks[-1]])
        poses.append(truth.pose)
        points += len(frame.points)
    return np.stack(poses), people, masks, points


def exported_scans(export: str, path: Path) -> list[np.ndarray]:
    """The scans KISS-ICP read, in its order, read back from the export."""
    if export != "ros2-bag":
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


def filtered_copy(path: Path, out: Path, keep) -> Path:
    """A copy of the KITTI folder ``path``'s scans at ``out``, each (N x 4) cut to the mask ``keep(index, scan)``."""
    shutil.rmtree(out, ignore_errors=True)
    (out / "velodyne").mkdir(parents=True)
    for index, scan_file in enumerate(sorted((path / "velodyne").glob("*.bin"))):
        scan = np.fromfile(scan_file, dtype=np.float32).reshape(-1, 4)
        mask = keep(index, scan)
        assert mask.shape == (len(scan),)
        scan[mask].tofile(out / "velodyne" / scan_file.name)
    return out


def height_band_copy(path: Path, out: Path, band: tuple[float, float] = HEIGHT_BAND_M) -> Path:
    """A copy of the KITTI folder ``path`` at ``out`` whose scans keep only the points with z in ``band``."""
    return filtered_copy(path, out, lambda _, scan: (scan[:, 2] >= band[0]) & (scan[:, 2] <= band[1]))


def kiss_config_file(kiss_config: str, work: Path) -> Path | None:
    """The ``--config`` file for ``kiss_config`` (written into ``work``), None for KISS-ICP's defaults."""
    if kiss_config == "default":
        return None
    config_file = work / "kiss_icp_indoor.yaml"
    config_file.write_text(INDOOR_KISS_YAML, encoding="utf-8")
    return config_file


def kiss_icp_poses(export: str, path: Path, work: Path, config_file: Path | None) -> tuple[np.ndarray, float]:
    out = work / "kiss"
    shutil.rmtree(out, ignore_errors=True)
    data = path if export == "ros2-bag" else path / "velodyne"
    start = time.perf_counter()
    subprocess.run(
        ["kiss_icp_pipeline", str(data), *(["--config", str(config_file)] if config_file else [])],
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


def measure(kiss_config: str, variant: str, export: str, path: Path, work: Path, truth: tuple) -> dict:
    """One ``kiss_icp_pipeline`` run on the export at ``path``: its person voxels and ATE."""
    gt_poses, people = truth
    poses, kiss_seconds = kiss_icp_poses(export, path, work, kiss_config_file(kiss_config, work))
    scans = exported_scans(export, path)
    assert len(scans) == len(poses) == len(gt_poses)
    person, total = person_points_in_map(scans, poses, people)
    errors = trajectory_errors(list(poses), list(gt_poses))
    print(
        f"{kiss_config:8} {variant:8} {export:10} person voxels {person:6d} of {total:7d}  "
        f"ATE {errors['ate_rmse_m']:.3f} m",
        flush=True,
    )
    return {
        "kiss_config": kiss_config,
        "variant": variant,
        "export": export,
        "map_voxels": total,
        "person_map_voxels": person,
        "ate_rmse_m": errors["ate_rmse_m"],
        "final_error_m": errors["final_translation_error_m"],
        "kiss_icp_s": kiss_seconds,
    }


def row_order(row: dict) -> tuple:
    """Rows by KISS-ICP config, export (the diagnostic kitti-band last), then with removal before without."""
    exports = (*EXPORTS, "kitti-band")
    return KISS_CONFIGS.index(row["kiss_config"]), exports.index(row["export"]), ROW_VARIANTS.index(row["variant"])


def compare(rows: list[dict]) -> None:
    """Add to each filtered row its person-voxel reduction and ATE change against the same unfiltered run."""
    by = {(row["kiss_config"], row["variant"], row["export"]): row for row in rows}
    for (kiss_config, variant, export), filtered in by.items():
        unfiltered = by.get((kiss_config, "none", export))
        if variant != "none" and unfiltered:
            filtered["person_reduction"] = 1.0 - filtered["person_map_voxels"] / max(unfiltered["person_map_voxels"], 1)
            filtered["ate_change_m"] = filtered["ate_rmse_m"] - unfiltered["ate_rmse_m"]


def print_table(rows: list[dict]) -> None:
    print()
    columns = ("person voxels", "map voxels", "ATE m", "final error m", "fewer person", "ATE change m")
    print("| kiss config | export | removal | " + " | ".join(columns) + " |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        reduction = f"{100 * row['person_reduction']:.1f} %" if "person_reduction" in row else "-"
        change = f"{row['ate_change_m']:+.3f}" if "ate_change_m" in row else "-"
        print(
            f"| {row['kiss_config']} | {row['export']} | {row['variant']} | {row['person_map_voxels']} | "
            f"{row['map_voxels']} | {row['ate_rmse_m']:.3f} | {row['final_error_m']:.3f} | {reduction} | {change} |"
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--out", type=Path, default=Path("bench_results/scans_out.json"))
    parser.add_argument("--work", type=Path, help="keep the exports here (default: a temporary folder)")
    parser.add_argument(
        "--kiss-config", nargs="+", choices=KISS_CONFIGS, default=list(KISS_CONFIGS), help="(module docstring)"
    )
    parser.add_argument("--no-band", action="store_true", help="leave out the kitti-band diagnostic rows")
    args = parser.parse_args(argv)
    if shutil.which("kiss_icp_pipeline") is None:
        parser.error("kiss_icp_pipeline (pip install kiss-icp) is not on PATH")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_scans_out."))
    work.mkdir(parents=True, exist_ok=True)
    gt_poses, people, person_masks, points = ground_truth(args.frames)
    truth = (gt_poses, people)
    rows, runs = [], []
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
            runs.append(
                {
                    "variant": variant,
                    "export": export,
                    "points_removed": summary["points_removed"],
                    "pipeline_s": run_seconds,
                }
            )
            rows += [measure(kiss_config, variant, export, path, work, truth) for kiss_config in args.kiss_config]
            if export == "kitti" and not args.no_band:
                band_copy = height_band_copy(path, work / f"{variant}-kitti-band")
                rows.append(measure("indoor", variant, "kitti-band", band_copy, work, truth))
    # Perfect removal, for scale: the unfiltered KITTI scans (every point, in the sensor's order) minus
    # exactly the ground-truth person points.
    perfect = filtered_copy(work / "none-kitti", work / "ground-truth-kitti", lambda k, _: ~person_masks[k])
    rows += [measure(kiss_config, "ground-truth", "kitti", perfect, work, truth) for kiss_config in args.kiss_config]
    if not args.no_band:
        band_copy = height_band_copy(perfect, work / "ground-truth-kitti-band")
        rows.append(measure("indoor", "ground-truth", "kitti-band", band_copy, work, truth))
    rows.sort(key=row_order)
    compare(rows)
    print_table(rows)
    write_summary(
        args.out,
        {
            "benchmark": "bench_scans_out",
            "frames": args.frames,
            "preset": "walkers",
            "person_radius_m": PERSON_RADIUS_M,
            "map_voxel_m": MAP_VOXEL_M,
            "gt_person_points": int(sum(map(len, people))),
            "indoor_kiss_yaml": INDOOR_KISS_YAML,
            "height_band_m": list(HEIGHT_BAND_M),
            "pipeline_runs": runs,
            "runs": rows,
        },
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
