"""Real-data checks of the ``yolo`` detector and of person removal with it.

* COCO person images (``coco_person``): 2D box recall at IoU 0.5 at the score
  threshold that keeps precision >= 0.8, with and without tiling.
* KITTI tracking images (``kitti_tracking_mini``, sequence 0016: 8 pedestrians per
  frame): the same 2D check; cyclists and DontCare regions are not counted against
  the detector (a cyclist is a person to a COCO model).
* Argoverse street frames in KITTI layout (``argoverse_kitti_peds``): the full
  pipeline (``run_pipeline``: kitti sensor -> yolo -> removal -> backend), scored per
  LiDAR point against the points inside the dataset's 3D pedestrian boxes, for the
  people within ``max_range`` metres in the camera's view; plus a per-person table.

Run: ``python examples/eval_real_data.py [--out bench_results/real_data.json]``.
The shared data is found through ``$DYNFILTER_SHARED`` (default ``../shared``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from dynfilter.config import build_provider as build
from dynfilter.image_detection import (
    load_coco_boxes,
    load_image,
    load_kitti_tracking_boxes,
    match_boxes,
    recall_at_precision,
)
from dynfilter.projection import project_points
from dynfilter.types import STATIC_ID

REPO = Path(__file__).resolve().parents[1]
MIN_PRECISION = 0.8
#: Low threshold the detectors run at, so that any higher threshold can be chosen afterwards.
SWEEP_THRESHOLD = 0.05
#: The person classes the KITTI sensor labels (instance_classes values).
PERSON = "person"
#: A person counts as detected when a detection box holds this share of its in-view points.
DETECTED_SHARE = 0.3
#: ...and its label is suspect when, detected, less than this share lies in the best box.
SUSPECT_SHARE = 0.5


def shared_dir() -> Path:
    return Path(os.environ.get("DYNFILTER_SHARED", REPO.parent / "shared")).resolve()


def _ensure_model_dir() -> None:
    os.environ.setdefault("DYNFILTER_MODEL_DIR", str(shared_dir() / "models"))


# -- 2D checks -------------------------------------------------------------------------
def coco_items(root: Path | None = None) -> list[tuple]:
    """``(name, image, gt_boxes, ignore_boxes)`` for the 20 COCO person images."""
    root = root or shared_dir() / "data" / "coco_person"
    truth = {}
    for name in ("coco_train.json", "coco_validation.json"):
        truth.update(load_coco_boxes(root / "annotations" / name))
    return [
        (name, load_image(root / "images" / name), boxes, np.empty((0, 4))) for name, boxes in sorted(truth.items())
    ]


def kitti_tracking_items(sequence: str = "0016", root: Path | None = None) -> list[tuple]:
    """``(name, image, pedestrian boxes, cyclist + DontCare boxes)`` of one KITTI tracking sequence."""
    root = root or shared_dir() / "data" / "kitti_tracking_mini"
    files = sorted((root / "image_02" / sequence).glob("*.png"))
    frames = [int(f.stem) for f in files]
    label = root / "label_02" / f"{sequence}.txt"
    people = load_kitti_tracking_boxes(label, frames)
    ignore = load_kitti_tracking_boxes(label, frames, types=("Cyclist", "DontCare"))
    return [(f"{sequence}/{f.name}", load_image(f), people[int(f.stem)], ignore[int(f.stem)]) for f in files]


def box_check(
    items: list[tuple],
    tiles: str,
    *,
    model: str = "yolox-nano",
    at_threshold: float = 0.3,
    min_precision: float = MIN_PRECISION,
) -> dict:
    """Recall/precision of one detector setting on ``items``; the best threshold and a fixed one."""
    _ensure_model_dir()
    detector = build("detector", "yolo", model=model, tiles=tiles, score_threshold=SWEEP_THRESHOLD)
    per_image, views = [], 0
    for _, image, truth, ignore in items:
        found = detector.detect_images([image])[0]
        views += int(detector.last_timings_ms["views"])
        boxes = np.array([d.box for d in found], dtype=np.float64).reshape(-1, 4)
        per_image.append((boxes, np.array([d.score for d in found]), truth, ignore))
    matched = match_boxes(per_image)
    best = recall_at_precision(matched, min_precision)
    recall, precision, count = matched.at(at_threshold)
    return {
        "tiles": tiles,
        "images": len(items),
        "ground_truth": matched.ground_truth,
        "views_per_image": views / max(len(items), 1),
        "threshold_for_precision": best["threshold"],
        "recall_at_precision": best["recall"],
        "precision_at_that": best["precision"],
        f"recall_at_{at_threshold}": recall,
        f"precision_at_{at_threshold}": precision,
        f"detections_at_{at_threshold}": count,
    }


# -- per-point removal on real street data -----------------------------------------------
def argoverse_config(detector: dict, removal: dict, output_dir: Path, data: Path | None = None) -> dict:
    data = data or shared_dir() / "data" / "argoverse_kitti_peds"
    return {
        "sensor": {"name": "kitti", "path": str(data)},
        "detector": detector,
        "removal": removal,
        "backend": {"name": "simple-icp"},
        "output": {"dir": str(output_dir), "evaluate": True},
        "rerun": {"enabled": False},
    }


def person_rows(frame, removed: np.ndarray, detections, max_range: float) -> tuple[list[dict], dict]:
    """Per-person rows and the frame's point counts, for the people within ``max_range`` in view.

    A point is *evaluated* when it projects into the camera and lies within
    ``max_range`` (horizontal range from the LiDAR); a person is *evaluated* when the
    median range of its points is within ``max_range``. ``removed`` is a bool mask.
    """
    truth = frame.ground_truth
    ids = np.asarray(truth.point_instance_ids)
    view = frame.cameras[0]
    projection = project_points(frame.points, view.T_camera_lidar, view.intrinsics)
    in_view = projection.in_image
    ranges = np.linalg.norm(frame.points[:, :2], axis=1)
    evaluated = in_view & (ranges <= max_range)
    people = [i for i, c in truth.instance_classes.items() if c == PERSON]
    person_point = np.isin(ids, people)
    rows, counted_people = [], np.zeros(len(ids), dtype=bool)
    for instance in people:
        mine = ids == instance
        if not mine.any():
            continue
        distance = float(np.median(ranges[mine]))
        visible = mine & in_view
        pixels = projection.uv[visible]
        # The share of the person's in-view points inside the detection box holding most of them.
        share = 0.0
        for d in detections:
            x1, y1, x2, y2 = d.box
            if len(pixels):
                share = max(
                    share,
                    float(
                        np.mean((pixels[:, 0] >= x1) & (pixels[:, 0] < x2) & (pixels[:, 1] >= y1) & (pixels[:, 1] < y2))
                    ),
                )
        detected = share >= DETECTED_SHARE
        within = distance <= max_range
        if within:
            counted_people |= visible
        rows.append(
            {
                "frame": frame.index,
                "id": int(instance),
                "distance_m": round(distance, 1),
                "points_in_box": int(mine.sum()),
                "in_view_points": int(visible.sum()),
                "evaluated": bool(within and visible.any()),
                "detected": detected,
                "share_in_detection": round(share, 2),
                # Detected, yet most labelled points lie outside the person's box: the
                # 3D label holds something else too (e.g. an open car door).
                "label_suspect": bool(detected and share < SUSPECT_SHARE and visible.sum() >= 30),
                "removed_points": int((visible & removed).sum()),
                "recall": (float((visible & removed).sum() / visible.sum()) if visible.any() else None),
            }
        )
    counts = {
        "person_points": int(counted_people.sum()),
        "person_removed": int((counted_people & removed).sum()),
        "removed": int((evaluated & removed).sum()),
        "removed_person": int((evaluated & removed & person_point).sum()),
        "static_points": int((evaluated & (ids == STATIC_ID)).sum()),
    }
    return rows, counts


def argoverse_check(
    detector: dict, removal: dict, *, max_range: float = 40.0, data: Path | None = None, keep_dir: Path | None = None
) -> dict:
    """Run the pipeline on the Argoverse frames and score person removal per point and per person."""
    from dynfilter.pipeline import run_pipeline

    _ensure_model_dir()
    with tempfile.TemporaryDirectory() as scratch:
        output_dir = keep_dir or Path(scratch) / "run"
        summary = run_pipeline(argoverse_config(detector, removal, output_dir, data), output_dir=output_dir)
        with np.load(output_dir / "removed.npz") as saved:
            removed_by_frame = {int(key): saved[key] for key in saved.files}
    # The same detector again, for the per-person "detected?" column (deterministic).
    options = {k: v for k, v in detector.items() if k != "name"}
    detect = build("detector", detector["name"], **options)
    sensor = build("sensor", "kitti", path=Path(data or shared_dir() / "data" / "argoverse_kitti_peds"))
    rows, totals = [], {}
    for frame in sensor.frames():
        removed = np.zeros(len(frame.points), dtype=bool)
        removed[removed_by_frame.get(frame.index, np.empty(0, np.int64))] = True
        frame_rows, counts = person_rows(frame, removed, detect.detect(frame), max_range)
        rows.extend(frame_rows)
        for key, value in counts.items():
            totals[key] = totals.get(key, 0) + value
    recall = totals["person_points"] and totals["person_removed"] / totals["person_points"]
    precision = totals["removed_person"] / totals["removed"] if totals["removed"] else 1.0
    evaluated = [r for r in rows if r["evaluated"]]
    # The same without the people whose label is suspect: their points count neither way.
    suspect = [r for r in evaluated if r["label_suspect"]]
    points = totals["person_points"] - sum(r["in_view_points"] for r in suspect)
    removed_suspect = sum(r["removed_points"] for r in suspect)
    recall_clean = (totals["person_removed"] - removed_suspect) / points if points else None
    removed = totals["removed"] - removed_suspect
    precision_clean = (totals["removed_person"] - removed_suspect) / removed if removed else 1.0
    return {
        "detector": detector,
        "removal": removal,
        "max_range_m": max_range,
        "recall": recall,
        "precision": precision,
        "recall_without_suspect_labels": recall_clean,
        "precision_without_suspect_labels": precision_clean,
        "suspect_labels": [(r["frame"], r["id"]) for r in suspect],
        **totals,
        "people_evaluated": len(evaluated),
        "people_detected": sum(r["detected"] for r in evaluated),
        "pipeline_metrics_in_view": (summary.get("metrics") or {}).get("removal", {}).get("in_view"),
        "per_person": rows,
    }


# -- the issue-16 benchmark: per distance band, people-free frames, 0016 boxes, detector time ---------
#: Distance bands (horizontal range from the LiDAR, m) of the per-band tables.
BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, float("inf")))
#: A person counts in the "half removed" acceptance figure when they have this many in-view points.
MIN_PERSON_POINTS = 5


def band_name(band) -> str:
    low, high = band
    return f"{low:g}-{high:g}m" if np.isfinite(high) else f"{low:g}m+"


def run_removed(config: dict, output_dir: Path) -> dict[int, np.ndarray]:
    """Run the pipeline (the engine itself) and return its removed indices per frame."""
    from dynfilter.pipeline import run_pipeline

    run_pipeline(config, output_dir=output_dir)
    with np.load(output_dir / "removed.npz") as saved:
        return {int(key): saved[key] for key in saved.files}


def street_config(sensor_path: Path, detector: dict, removal: dict, output_dir: Path, pipeline=None) -> dict:
    config = {
        "sensor": {"name": "kitti", "path": str(sensor_path)},
        "detector": detector,
        "removal": removal,
        "backend": {"name": "simple-icp"},
        "output": {"dir": str(output_dir), "evaluate": False},
        "rerun": {"enabled": False},
    }
    if pipeline:
        config["pipeline"] = dict(pipeline)
    return config


def argoverse_bands(
    detector: dict,
    removal: dict,
    data: Path | None = None,
    pipeline=None,
    *,
    label_origin: str = "bottom",
    frames: tuple[int, ...] | None = None,
) -> dict:
    """Per distance band: person-point recall/precision and the people with >= 50 % / >= 90 % removed.

    Only points projecting into the camera count. A person's points count in the
    band of the person's median range; a removed point counts (for precision) in
    the band of its own range. ``label_origin`` and ``frames``: see :func:`score_argoverse`.
    """
    data = data or shared_dir() / "data" / "argoverse_kitti_peds"
    removed_by_frame = argoverse_removed(detector, removal, data, pipeline)
    return score_argoverse(removed_by_frame, data, label_origin=label_origin, frames=frames)


def argoverse_removed(detector: dict, removal: dict, data: Path | None = None, pipeline=None) -> dict:
    """The pipeline's removed indices per Argoverse frame."""
    _ensure_model_dir()
    data = data or shared_dir() / "data" / "argoverse_kitti_peds"
    with tempfile.TemporaryDirectory() as scratch:
        return run_removed(
            street_config(data, detector, removal, Path(scratch) / "run", pipeline), Path(scratch) / "run"
        )


#: How the 3D boxes' ``location`` of the Argoverse labels is read (see :func:`argoverse_label_check`):
#: "bottom" the KITTI convention (what the kitti sensor does), "centre" the box's centre.
LABEL_ORIGINS = ("bottom", "centre")
#: The frame sets scored apart: 000000 is what the geometry was tuned on; 1-2 are held out (same scene).
FRAME_SETS = {"all": None, "tuning 000000": (0,), "held-out 000001-000002": (1, 2)}


def argoverse_person_ids(frame, data: Path, label_origin: str = "bottom") -> np.ndarray:
    """Per-point instance ids of the frame's pedestrians: the sensor's own (``bottom``), or read again by
    the kitti sensor with ``box_origin = "centre"`` (each 3D box's ``location`` is its centre)."""
    if label_origin == "bottom":
        return np.asarray(frame.ground_truth.point_instance_ids)
    if label_origin != "centre":
        raise ValueError(f"label_origin {label_origin!r}: expected one of {LABEL_ORIGINS}")
    sensor = build("sensor", "kitti", path=data, images=False, box_origin="centre")
    return np.asarray(sensor.read(frame.index).ground_truth.point_instance_ids)


def argoverse_label_check(data: Path | None = None) -> dict:
    """Where the labels' 2D boxes sit against their 3D boxes projected through the calibration.

    Per unclipped label (every class): the vertical shift of the 2D box from the projected 3D box
    (its bottom-centre reading), in metres at the box's depth, against half the box's height.
    The 2D boxes were written by the dataset's converter; a shift of exactly h/2 means it took
    ``location`` as the box's centre.
    """
    from dynfilter.geometry import invert, transform_points
    from dynfilter_sensors.kitti_formats import box_corners_rect, read_calibration, read_object_labels

    data = data or shared_dir() / "data" / "argoverse_kitti_peds"
    sensor = build("sensor", "kitti", path=data)
    shift, half_height = [], []
    for frame in sensor.frames():
        stem = f"{frame.index:06d}"
        calibration = read_calibration(data / "calib" / f"{stem}.txt")
        view = frame.cameras[0]
        width, height = view.intrinsics.width, view.intrinsics.height
        for label in read_object_labels(data / "label_2" / f"{stem}.txt"):
            if not (label.has_valid_box_2d and label.has_valid_box_3d):
                continue
            corners = transform_points(invert(calibration.T_cam0_velo), box_corners_rect(label))
            projected = project_points(corners, view.T_camera_lidar, view.intrinsics)
            u, v = projected.uv[:, 0], projected.uv[:, 1]
            if (
                (projected.depth <= 0.5).any()
                or u.min() < 1
                or v.min() < 1
                or u.max() > width - 1
                or v.max() > height - 1
            ):
                continue  # clipped by the image: its 2D box is too
            _, y1, _, y2 = label.box_2d
            rows = 0.5 * ((y1 - v.min()) + (y2 - v.max()))
            shift.append(rows * float(np.mean(projected.depth)) / view.intrinsics.fy)
            half_height.append(label.dimensions[0] / 2)
    shift, half_height = np.array(shift), np.array(half_height)
    return {
        "labels": len(shift),
        "shift_down_m_median": float(np.median(shift)),
        "half_height_m_median": float(np.median(half_height)),
        "shift_minus_half_height_m_median_abs": float(np.median(np.abs(shift - half_height))),
        "shift_minus_half_height_m_max_abs": float(np.max(np.abs(shift - half_height))),
    }


def argoverse_door_label_check(data: Path | None = None) -> dict:
    """How far each label within 20 m moves between consecutive frames: the cars (most parked, the car
    the door person sits in among them) against the door person (the one pedestrian label 0.94 m wide).

    The three frames are 0.1 s apart with the ego vehicle standing: a parked car's box moving is the
    labels' noise (one car within 20 m drives by). The door person's box moving more than that while
    their LiDAR points stay is a label that lost the person -- what frame 000000's precision with
    ground-truth boxes measures.
    """
    from dynfilter.geometry import transform_points
    from dynfilter_sensors.kitti_formats import (
        points_in_box_mask,
        read_calibration,
        read_object_labels,
        read_velodyne_bin,
    )

    data = data or shared_dir() / "data" / "argoverse_kitti_peds"
    stems = sorted(path.stem for path in (data / "label_2").glob("*.txt"))
    frames = [read_object_labels(data / "label_2" / f"{stem}.txt") for stem in stems]
    scans = [
        transform_points(
            read_calibration(data / "calib" / f"{stem}.txt").T_cam0_velo,
            read_velodyne_bin(data / "velodyne" / f"{stem}.bin")[0],
        )
        for stem in stems
    ]
    # The door person's box of each later frame (read centred, as the labels are): how many points of
    # the earlier scan and of its own scan lie in it -- equal when the person stayed where they were.
    points_in_later_box = []
    for k in range(1, len(frames)):
        door = [label.bottom_centred("centre") for label in frames[k] if _is_door_person(label)]
        if len(door) == 1:
            points_in_later_box.append(
                {
                    "frames": [k - 1, k],
                    "earlier_scan": int(points_in_box_mask(scans[k - 1], door[0]).sum()),
                    "its_own_scan": int(points_in_box_mask(scans[k], door[0]).sum()),
                }
            )

    def key(label):  # the same object from frame to frame: its class and size (these labels keep both)
        return (label.type, *np.round(label.dimensions, 2))

    moves: dict[str, list[float]] = {"car": [], "door person": []}
    for before, after in zip(frames[:-1], frames[1:]):
        for label in before:
            same = [other for other in after if key(other) == key(label)]
            if len(same) != 1 or not _near(label):
                continue  # ambiguous, or too far for the 0.1 s motion of a labelled box to matter
            move = float(np.linalg.norm(np.subtract(same[0].location, label.location)))
            if label.type.lower() == "car":
                moves["car"].append(move)
            elif _is_door_person(label):
                moves["door person"].append(move)
    cars = np.array(moves["car"])
    return {
        "car_labels": len(cars),
        "car_move_m_median": float(np.median(cars)) if len(cars) else None,
        "cars_moving_under_0_1_m": int((cars < 0.1).sum()),
        "door_person_move_m": [round(m, 3) for m in moves["door person"]],
        "door_person_points_in_the_later_box": points_in_later_box,
    }


#: Labels within this (m, on the ground plane of camera 0) are compared from frame to frame.
NEAR_LABEL_M = 20.0


def _near(label) -> bool:
    return bool(np.hypot(label.location[0], label.location[2]) < NEAR_LABEL_M)


def _is_door_person(label) -> bool:
    """The pedestrian label 0.94 m wide 7.6-8.1 m ahead (the others that wide are beyond 50 m)."""
    return label.type.lower() == "pedestrian" and label.dimensions[1] > 0.9 and _near(label)


def score_argoverse(
    removed_by_frame: dict, data: Path | None = None, *, label_origin: str = "bottom", frames=None
) -> dict:
    """The per-band scores of one run's removals: truth per ``label_origin`` (:func:`argoverse_person_ids`),
    over the frames in ``frames`` (None: all)."""
    data = data or shared_dir() / "data" / "argoverse_kitti_peds"
    sensor = build("sensor", "kitti", path=data)
    tally = {
        band_name(b): {
            "person_points": 0,
            "person_removed": 0,
            "removed": 0,
            "removed_person": 0,
            "people": 0,
            "people_5_points": 0,
            "half_removed": 0,
            "half_removed_5_points": 0,
            "ninety_removed": 0,
        }
        for b in BANDS
    }
    residual = []
    for frame in sensor.frames():
        if frames is not None and frame.index not in frames:
            continue
        removed = np.zeros(len(frame.points), dtype=bool)
        removed[removed_by_frame.get(frame.index, np.empty(0, np.int64))] = True
        ids = argoverse_person_ids(frame, data, label_origin)
        view = frame.cameras[0]
        in_view = project_points(frame.points, view.T_camera_lidar, view.intrinsics).in_image
        ranges = np.linalg.norm(frame.points[:, :2], axis=1)
        people = [i for i, c in frame.ground_truth.instance_classes.items() if c == PERSON]
        person_point = np.isin(ids, people)
        for band in BANDS:
            row = tally[band_name(band)]
            here = in_view & (ranges >= band[0]) & (ranges < band[1]) & removed
            row["removed"] += int(here.sum())
            row["removed_person"] += int((here & person_point).sum())
        for instance in people:
            mine = (ids == instance) & in_view
            if not mine.any():
                continue
            distance = float(np.median(ranges[ids == instance]))
            band = next(b for b in BANDS if b[0] <= distance < b[1])
            row = tally[band_name(band)]
            taken = int((mine & removed).sum())
            share = taken / int(mine.sum())
            row["people"] += 1
            row["person_points"] += int(mine.sum())
            row["person_removed"] += taken
            row["half_removed"] += share >= 0.5
            row["ninety_removed"] += share >= 0.9
            if mine.sum() >= MIN_PERSON_POINTS:
                row["people_5_points"] += 1
                row["half_removed_5_points"] += share >= 0.5
            residual.append(
                {
                    "frame": frame.index,
                    "id": int(instance),
                    "distance_m": round(distance, 1),
                    "in_view_points": int(mine.sum()),
                    "left": int(mine.sum()) - taken,
                }
            )
    for row in tally.values():
        row["recall"] = row["person_removed"] / row["person_points"] if row["person_points"] else None
        row["precision"] = row["removed_person"] / row["removed"] if row["removed"] else None
    within = [tally[band_name(b)] for b in BANDS if b[1] <= 40.0]
    summed = {
        k: sum(r[k] for r in within)
        for k in within[0]
        if not isinstance(within[0][k], float) and k not in ("recall", "precision")
    }
    summed["recall"] = summed["person_removed"] / max(summed["person_points"], 1)
    summed["precision"] = summed["removed_person"] / summed["removed"] if summed["removed"] else None
    summed["share_half_removed_5_points"] = summed["half_removed_5_points"] / max(summed["people_5_points"], 1)
    near = [r for r in residual if r["distance_m"] < 40.0 and r["in_view_points"] >= MIN_PERSON_POINTS]
    return {
        "bands": tally,
        "within_40m": summed,
        "median_share_left_within_40m": (
            float(np.median([r["left"] / r["in_view_points"] for r in near])) if near else None
        ),
    }


def kitti_raw_false_points(detector: dict, removal: dict, data: Path | None = None, pipeline=None) -> dict:
    """Points removed on the 20 people-free KITTI raw frames: every one is a false removal."""
    _ensure_model_dir()
    data = data or shared_dir() / "data" / "kitti_raw_traffic"
    with tempfile.TemporaryDirectory() as scratch:
        removed = run_removed(
            street_config(data, detector, removal, Path(scratch) / "run", pipeline), Path(scratch) / "run"
        )
    per_frame = [len(v) for _, v in sorted(removed.items())]
    return {
        "frames": len(per_frame),
        "false_points": int(sum(per_frame)),
        "frames_with_removal": int(sum(n > 0 for n in per_frame)),
        "most_in_one_frame": max(per_frame, default=0),
    }


def tracking_boxes_found(detector: dict, sequence: str = "0016") -> dict:
    """KITTI tracking pedestrian boxes matched at IoU 0.5 by the detector at its own settings."""
    _ensure_model_dir()
    options = {k: v for k, v in detector.items() if k != "name"}
    detect = build("detector", detector["name"], **options)
    per_image = []
    for _, image, truth, ignore in kitti_tracking_items(sequence):
        from dynfilter.image_detection import image_frame

        found = detect.detect(image_frame(image))
        boxes = np.array([d.box for d in found], dtype=np.float64).reshape(-1, 4)
        per_image.append((boxes, np.array([d.score for d in found]), truth, ignore))
    matched = match_boxes(per_image)
    hits = int(matched.true_positive.sum())
    return {
        "sequence": sequence,
        "ground_truth": matched.ground_truth,
        "found": hits,
        "false_boxes": int(len(matched.scores) - hits),
    }


def detector_time(detector: dict, data: Path | None = None, repeats: int = 1) -> dict:
    """Median detector ms per KITTI raw frame (1242x375, with its LiDAR scan) and the ratio to one
    full-image 416x416 inference of the same model, both measured here, interleaved."""
    import time

    _ensure_model_dir()
    data = data or shared_dir() / "data" / "kitti_raw_traffic"
    options = {k: v for k, v in detector.items() if k != "name"}
    detect = build("detector", detector["name"], **options)
    frames = list(build("sensor", "kitti", path=data).frames())
    # The reference runs on the detector's own onnxruntime session: a second session's idle threads spin
    # after each run and slow the other session's, unevenly (docs/detectors.md, round 10).
    one = np.stack([v.tensor for v in detect._views(0, frames[0].cameras[0].image, tiled=False)])
    detect._infer(one)
    detect.detect(frames[0])  # warm-up
    stage, single = [], []
    for _ in range(repeats):
        for frame in frames:
            started = time.perf_counter()
            detect._infer(one)
            single.append((time.perf_counter() - started) * 1e3)
            started = time.perf_counter()
            detect.detect(frame)
            stage.append((time.perf_counter() - started) * 1e3)
    return {
        "frames": len(stage),
        "detector_ms_median": float(np.median(stage)),
        "full_image_inference_ms_median": float(np.median(single)),
        "ratio": float(np.median(stage) / np.median(single)),
    }


def argoverse_table(removed_by_frame: dict, data: Path | None = None) -> dict:
    """``{label_origin: {frame set: scores}}`` of one run (see :data:`LABEL_ORIGINS`, :data:`FRAME_SETS`)."""
    return {
        origin: {
            name: score_argoverse(removed_by_frame, data, label_origin=origin, frames=frames)
            for name, frames in FRAME_SETS.items()
        }
        for origin in LABEL_ORIGINS
    }


def benchmark_setting(
    label: str, detector: dict, removal: dict, *, gt_removal: dict | None = None, pipeline=None
) -> dict:
    """Every figure of the issue-16 table for one (detector, removal) setting.

    ``argoverse`` and ``argoverse_ground_truth_boxes`` are scored as the kitti sensor reads the labels
    (all frames); ``argoverse_scores`` / ``argoverse_ground_truth_scores`` hold both label readings and
    the tuning / held-out frame sets."""
    result = {"setting": label, "detector": detector, "removal": removal}
    detected = argoverse_removed(detector, removal, pipeline=pipeline)
    boxes = argoverse_removed({"name": "ground-truth"}, gt_removal or removal, pipeline=pipeline)
    result["argoverse_scores"] = argoverse_table(detected)
    result["argoverse_ground_truth_scores"] = argoverse_table(boxes)
    result["argoverse"] = result["argoverse_scores"]["bottom"]["all"]
    result["argoverse_ground_truth_boxes"] = result["argoverse_ground_truth_scores"]["bottom"]["all"]
    result["kitti_raw"] = kitti_raw_false_points(detector, removal, pipeline=pipeline)
    result["kitti_tracking_0016"] = tracking_boxes_found(detector)
    result["kitti_tracking_0001"] = tracking_boxes_found(detector, "0001")
    result["timing"] = detector_time(detector, repeats=3)
    return result


WITHIN_COLUMNS = ["recall", "precision", "people_5_points", "half_removed_5_points"]


def print_setting(result: dict) -> None:
    print(f"\n== {result['setting']}")
    for key in ("argoverse", "argoverse_ground_truth_boxes"):
        print(f"  {key}:")
        rows = [{"band": name, **row} for name, row in result[key]["bands"].items()]
        rows.append({"band": "<=40m", **result[key]["within_40m"]})
        print(
            "    "
            + format_rows(
                rows,
                [
                    "band",
                    "people",
                    "person_points",
                    "recall",
                    "precision",
                    "half_removed",
                    "ninety_removed",
                    "people_5_points",
                    "half_removed_5_points",
                ],
            ).replace("\n", "\n    ")
        )
    for key in ("argoverse_scores", "argoverse_ground_truth_scores"):
        rows = [
            {"labels": origin, "frames": name, **scores["within_40m"]}
            for origin, sets in result[key].items()
            for name, scores in sets.items()
        ]
        print(f"  {key} (<= 40 m):")
        print("    " + format_rows(rows, ["labels", "frames", *WITHIN_COLUMNS]).replace("\n", "\n    "))
    print(f"  kitti raw: {result['kitti_raw']}")
    print(f"  kitti tracking 0016: {result['kitti_tracking_0016']}  0001: {result['kitti_tracking_0001']}")
    print(f"  timing: {result['timing']}")


# -- printing ------------------------------------------------------------------------------------
def format_rows(rows: list[dict], columns: list[str]) -> str:
    def cell(value):
        if isinstance(value, float):
            return f"{value:.3f}"
        return "-" if value is None else str(value)

    table = [[cell(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(c), *(len(t[i]) for t in table)) if table else len(c) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(t, widths)) for t in table]
    return "\n".join(lines)


BOX_COLUMNS = [
    "tiles",
    "ground_truth",
    "views_per_image",
    "threshold_for_precision",
    "recall_at_precision",
    "precision_at_that",
    "recall_at_0.3",
    "precision_at_0.3",
]
REMOVAL_COLUMNS = [
    "setting",
    "recall",
    "precision",
    "person_points",
    "person_removed",
    "removed",
    "people_evaluated",
    "people_detected",
    "recall_without_suspect_labels",
    "precision_without_suspect_labels",
]
PERSON_COLUMNS = [
    "frame",
    "id",
    "distance_m",
    "points_in_box",
    "in_view_points",
    "detected",
    "share_in_detection",
    "label_suspect",
    "removed_points",
    "recall",
]

#: Settings compared on the Argoverse frames: (label, detector table, removal table).
REMOVAL_SETTINGS = [
    ("yolox-nano + frustum", {"name": "yolo"}, {"name": "frustum"}),
    ("yolox-nano 2x1 + frustum", {"name": "yolo", "tiles": "2x1"}, {"name": "frustum"}),
    ("yolox-nano 2x2 + frustum", {"name": "yolo", "tiles": "2x2"}, {"name": "frustum"}),
    ("yolox-nano 3x2 + frustum", {"name": "yolo", "tiles": "3x2"}, {"name": "frustum"}),
    ("yolox-nano 2x2 + rgbd-cluster-nn", {"name": "yolo", "tiles": "2x2"}, {"name": "rgbd-cluster-nn"}),
    ("ground-truth boxes + frustum", {"name": "ground-truth"}, {"name": "frustum"}),
]


def run_all(tiles=("none", "2x1", "2x2", "3x2"), removal_settings=REMOVAL_SETTINGS) -> dict:
    coco = coco_items()
    kitti = kitti_tracking_items("0016")
    results = {
        "coco": [box_check(coco, t) for t in tiles],
        "kitti_tracking_0016": [box_check(kitti, t) for t in tiles],
        "argoverse": [],
    }
    for label, detector, removal in removal_settings:
        try:
            outcome = argoverse_check(detector, removal)
        except Exception as error:  # a strategy still being written: report, go on
            outcome = {"error": f"{type(error).__name__}: {error}"}
        results["argoverse"].append({"setting": label, **outcome})
    return results


def print_results(results: dict, per_person_for: str = "yolox-nano 2x2 + frustum") -> None:
    print(f"COCO person (20 images): recall at IoU 0.5, threshold chosen for precision >= {MIN_PRECISION}")
    print(format_rows(results["coco"], BOX_COLUMNS))
    print("\nKITTI tracking 0016 (3 frames, 8 pedestrians each; cyclists/DontCare not counted)")
    print(format_rows(results["kitti_tracking_0016"], BOX_COLUMNS))
    print("\nArgoverse (3 frames): per-point person removal, people within 40 m in the camera's view")
    ok = [r for r in results["argoverse"] if "error" not in r]
    print(format_rows(ok, REMOVAL_COLUMNS))
    for r in results["argoverse"]:
        if "error" in r:
            print(f"  {r['setting']}: {r['error']}")
    chosen = next((r for r in ok if r["setting"] == per_person_for), ok[0] if ok else None)
    if chosen is not None:
        print(f"\nPer person ({chosen['setting']}; evaluated people, nearest first)")
        rows = sorted((r for r in chosen["per_person"] if r["evaluated"]), key=lambda r: (r["frame"], r["distance_m"]))
        print(format_rows(rows, PERSON_COLUMNS))


#: The issue-16 settings: label -> (detector table, removal table, pipeline table or None).
ISSUE16_SETTINGS = {
    # Today's defaults (yolo, frustum, and since issue 16 the LiDAR verification).
    "defaults": ({"name": "yolo"}, {"name": "frustum"}, None),
    "defaults without verification": ({"name": "yolo"}, {"name": "frustum", "verify": {"enabled": False}}, None),
    "uniform tiles 2x1": ({"name": "yolo", "tiles": "2x1"}, {"name": "frustum"}, None),
    "band tiles": ({"name": "yolo", "tiles": "band"}, {"name": "frustum"}, None),
    "lidar-guided": ({"name": "lidar-guided"}, {"name": "frustum"}, None),
    # Ablations of the lidar-guided defaults: crop boxes kept from the full image's 0.3 (the default is
    # 0.15), and proposals for groups of people merged into one cluster (off by default).
    "lidar-guided, crop threshold 0.3": (
        {"name": "lidar-guided", "crop_score_threshold": 0.3},
        {"name": "frustum"},
        None,
    ),
    "lidar-guided with groups": ({"name": "lidar-guided", "max_group_footprint": 3.0}, {"name": "frustum"}, None),
    # `[detector] name = "lidar-guided"` with `[pipeline] profile = "street"` (config_tables.PROFILES): crops
    # where the scan proposes them, 2x1 tiles for images without a scan (KITTI tracking has none). The
    # detector's options are spelled out too: tracking_boxes_found builds the detector without a config.
    "street profile": (
        {"name": "lidar-guided", "tiles_without_scan": "2x1"},
        {"name": "frustum"},
        {"profile": "street"},
    ),
    # An earlier street candidate: LiDAR-guided crops, nothing within 0.2 m of the street's floor removed.
    "street": (
        {"name": "lidar-guided"},
        {"name": "frustum", "floor_clearance": 0.2, "verify": {"floor_clearance": 0.2}},
        None,
    ),
}


def lidar_guided_sweep(variants: list[dict]) -> list[dict]:
    """Cheaper rows for ``lidar-guided`` option variants: Argoverse (centre-read labels) per frame set,
    KITTI raw false points and the detector-time ratio; no ground-truth-box or KITTI tracking run."""
    rows = []
    for options in variants:
        detector = {"name": "lidar-guided", **options}
        removed = argoverse_removed(detector, {"name": "frustum"})
        row = {"options": options}
        for name, frames in FRAME_SETS.items():
            within = score_argoverse(removed, label_origin="centre", frames=frames)["within_40m"]
            row[name] = {k: within[k] for k in ("recall", "precision", "half_removed_5_points", "people_5_points")}
        row["kitti_raw_false_points"] = kitti_raw_false_points(detector, {"name": "frustum"})["false_points"]
        row["timing_ratio"] = detector_time(detector)["ratio"]
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench_results/real_data.json"))
    parser.add_argument("--legacy", action="store_true", help="also the older COCO/tiles/Argoverse tables")
    parser.add_argument(
        "--settings", default=";".join(ISSUE16_SETTINGS), help="semicolon-separated issue-16 settings to measure"
    )
    parser.add_argument("--label", default="", help="store the results under this label (e.g. before)")
    parser.add_argument(
        "--sweep",
        default="",
        help="semicolon-separated JSON option tables of lidar-guided to score cheaply (stored as "
        "'<label>:sweep'; the settings are then skipped unless --settings is given)",
    )
    args = parser.parse_args(argv)
    stored = json.loads(args.out.read_text()) if args.out.is_file() else {}
    if args.legacy:
        results = run_all()
        print_results(results)
        stored["legacy"] = results
    stored["argoverse_label_check"] = argoverse_label_check()
    print(f"Argoverse labels, 2D box against 3D box: {stored['argoverse_label_check']}")
    measured = stored.setdefault("issue16", {})
    if args.sweep:
        variants = [json.loads(text) for text in filter(None, args.sweep.split(";"))]
        measured[f"{args.label}:sweep" if args.label else "sweep"] = lidar_guided_sweep(variants)
        if "--settings" not in (argv if argv is not None else sys.argv[1:]):
            args.settings = ""
    for name in filter(None, args.settings.split(";")):
        detector, removal, pipeline = ISSUE16_SETTINGS[name]
        result = benchmark_setting(name, detector, removal, pipeline=pipeline)
        print_setting(result)
        measured[f"{args.label}:{name}" if args.label else name] = result
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_io import write_summary

    write_summary(args.out, stored)  # compact: one leaf row a line
    print(f"\nwritten: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
