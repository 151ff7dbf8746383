"""Real-data checks: YOLOX-Nano on COCO and KITTI images, person removal on Argoverse street scans.

The scoring lives in examples/eval_real_data.py (also the benchmark's), loaded from there.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load_eval():
    spec = importlib.util.spec_from_file_location("eval_real_data", EXAMPLES / "eval_real_data.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


evaluation = _load_eval()


@pytest.fixture(scope="module")
def coco(shared_dir):
    return evaluation.coco_items(shared_dir / "data" / "coco_person")


@pytest.fixture(scope="module")
def kitti(shared_dir):
    return evaluation.kitti_tracking_items("0016", shared_dir / "data" / "kitti_tracking_mini")


def test_coco_person_recall_at_precision_0_8_with_and_without_tiles(coco):
    plain = evaluation.box_check(coco, "none")
    tiled = evaluation.box_check(coco, "2x1")
    assert plain["ground_truth"] == 54
    # Measured: 0.74 (threshold 0.17) without tiles, 0.81 (threshold 0.20) with 2x1 tiles.
    assert plain["recall_at_precision"] >= 0.70 and plain["precision_at_that"] >= 0.8
    assert tiled["recall_at_precision"] >= 0.78 and tiled["precision_at_that"] >= 0.8
    assert tiled["recall_at_precision"] > plain["recall_at_precision"]


def test_kitti_tracking_pedestrians_need_tiles(kitti):
    plain = evaluation.box_check(kitti, "none")
    tiled = evaluation.box_check(kitti, "2x1")
    assert plain["ground_truth"] == 24
    # Measured: 0.54 without tiles; 0.875 with 2x1 tiles (people 55-130 px tall in 1242x375).
    assert plain["recall_at_precision"] >= 0.5
    assert tiled["recall_at_precision"] >= 0.8 and tiled["precision_at_that"] >= 0.8


@pytest.fixture(scope="module")
def argoverse(shared_dir):
    return evaluation.argoverse_check(
        {"name": "yolo", "tiles": "2x2"}, {"name": "frustum"}, data=shared_dir / "data" / "argoverse_kitti_peds"
    )


def test_argoverse_person_removal_meets_the_target(argoverse):
    # People within 40 m in the camera's view, per LiDAR point against the 3D boxes' points (read as the
    # kitti sensor reads them: bottom-centred). Measured: recall 0.70, precision 0.735 (no tiles: 0.37 /
    # 0.69); 0.754 before the floor under people behind parked cars was found below their legs: their
    # lowest leg points lie under the boxes, which float half a box height up (see the label tests below).
    assert argoverse["people_evaluated"] >= 25
    assert argoverse["recall"] >= 0.5
    assert argoverse["precision"] >= 0.7


def test_argoverse_label_of_the_person_behind_a_car_door_holds_the_door(argoverse):
    """Frame 2, person 42 steps out of an open car door: most points in its 3D box are the door's.

    YOLO's box sits on the person, yet only about a third of the label's in-view points
    fall in it -- the rest lie on the door beside -- while every other well-sampled
    detected person has most of its points inside its detection.
    """
    rows = {(r["frame"], r["id"]): r for r in argoverse["per_person"] if r["evaluated"]}
    door = rows[(2, 42)]
    assert door["detected"] and door["in_view_points"] >= 100 and door["share_in_detection"] < 0.5
    assert door["label_suspect"]
    others = [r for key, r in rows.items() if r["detected"] and r["in_view_points"] >= 20 and r["id"] not in (39, 42)]
    assert len(others) >= 4
    assert all(r["share_in_detection"] >= 0.7 for r in others)


# -- issue 16: verification, LiDAR-guided crops, band tiles (figures from examples/eval_real_data.py) --------
def test_kitti_raw_people_free_frames_lose_at_most_50_points_with_verification(shared_dir):
    data = shared_dir / "data" / "kitti_raw_traffic"
    verified = evaluation.kitti_raw_false_points({"name": "yolo"}, {"name": "frustum"}, data=data)
    unverified = evaluation.kitti_raw_false_points(
        {"name": "yolo"}, {"name": "frustum", "verify": {"enabled": False}}, data=data
    )
    assert verified["frames"] == unverified["frames"] == 20
    # Measured: 884 points of a red truck's side over 8 frames without verification, 0 with it.
    assert unverified["false_points"] >= 500
    assert verified["false_points"] <= 50


def test_argoverse_lidar_guided_crops_find_the_people_20_to_40_m_away(shared_dir):
    data = shared_dir / "data" / "argoverse_kitti_peds"
    removed = evaluation.argoverse_removed({"name": "lidar-guided"}, {"name": "frustum"}, data)
    guided = evaluation.score_argoverse(removed, data)
    centred = evaluation.score_argoverse(removed, data, label_origin="centre")
    band, within = guided["bands"]["20-40m"], guided["within_40m"]
    # Measured, labels bottom-read: 20-40 m recall 0.77 at precision 0.77 (0.85 before the floor fix; full
    # image only: 0.39 / 0.82); <= 40 m 0.56 / 0.74, 11 of the 19 people with >= 5 points half removed (full
    # image only: 5). Centre-read, crop boxes kept from score 0.15: 20-40 m 0.81 / 0.97, <= 40 m 0.55 / 0.96,
    # 12 of 19 half removed (11 with crop boxes from 0.3, the full image's threshold); 15 of 19 (<= 40 m 0.605 /
    # 0.955) since a crop is shared only by the proposals whose whole person it holds (13 before: the issue's
    # 70 % is 14).
    assert band["recall"] >= 0.6 and band["precision"] >= 0.75
    assert within["recall"] >= 0.5 and within["precision"] >= 0.7
    assert centred["bands"]["20-40m"]["precision"] >= 0.9 and centred["within_40m"]["precision"] >= 0.9
    assert centred["bands"]["20-40m"]["recall"] >= 0.75
    assert within["half_removed_5_points"] >= 9
    assert centred["within_40m"]["half_removed_5_points"] >= 0.7 * centred["within_40m"]["people_5_points"]


def test_the_street_profile_gives_lidar_guided_tiles_where_there_is_no_scan(shared_dir):
    """``[detector] name = "lidar-guided"`` with ``[pipeline] profile = "street"``: crops where a scan proposes
    them, 2x1 tiles for camera-only images (KITTI tracking 0016 has no LiDAR)."""
    from dynfilter.config import validate_config

    config = {
        "sensor": {"name": "kitti", "path": str(shared_dir / "data" / "kitti_raw_traffic")},
        "detector": {"name": "lidar-guided"},
        "pipeline": {"profile": "street"},
    }
    detector = validate_config(config).resolved()["detector"]
    assert detector["tiles_without_scan"] == "2x1"
    found = evaluation.tracking_boxes_found({"name": "lidar-guided", "tiles_without_scan": "2x1"})
    # Measured: 21 of 24 at IoU 0.5, 2 false boxes (as yolo on 2x1 tiles; lidar-guided untiled: 12).
    assert found["found"] >= 21 and found["false_boxes"] <= 4


def test_kitti_tracking_0016_band_tiles_find_20_of_24_pedestrians():
    found = evaluation.tracking_boxes_found({"name": "yolo", "tiles": "band"})
    plain = evaluation.tracking_boxes_found({"name": "yolo"})
    # Measured: 20 of 24 at IoU 0.5 with 7 band tiles at 192 px (1.5 inferences' pixels); 12 without tiles.
    assert found["ground_truth"] == 24
    assert found["found"] >= 20 and found["false_boxes"] <= 5
    assert plain["found"] <= 13


# -- issue 16: how the Argoverse labels are read, and ground-truth boxes against either reading ----------------
def test_argoverse_label_2d_boxes_sit_half_a_box_height_below_the_bottom_centred_3d_boxes(shared_dir):
    """The converter that wrote these labels projected each 3D box taking ``location`` as its centre:
    every 2D box is the bottom-centred 3D box's projection moved down by exactly half the box's height
    (not a calibration offset, which would not scale with each box's own height)."""
    check = evaluation.argoverse_label_check(shared_dir / "data" / "argoverse_kitti_peds")
    # Measured: 155 labels, median shift 0.895 m, median |shift - h/2| 0.025 m.
    assert check["labels"] >= 150
    assert check["shift_minus_half_height_m_median_abs"] < 0.05
    assert 0.8 < check["shift_down_m_median"] < 1.0


def test_argoverse_ground_truth_boxes_with_the_labels_read_either_way(shared_dir):
    data = shared_dir / "data" / "argoverse_kitti_peds"
    removed = evaluation.argoverse_removed({"name": "ground-truth"}, {"name": "frustum"}, data)
    bottom = evaluation.score_argoverse(removed, data, label_origin="bottom")["within_40m"]
    centre = evaluation.score_argoverse(removed, data, label_origin="centre")["within_40m"]
    held_out = evaluation.score_argoverse(removed, data, label_origin="centre", frames=(1, 2))["within_40m"]
    # Measured (people within 40 m in view): bottom-read 0.894 / 0.593; centre-read 0.922 / 0.820, on the
    # held-out frames 1-2 0.931 / 0.871 (0.905 / 0.818 and 0.922 / 0.871 before crowds were separated).
    # The bottom-read boxes float h/2 up: feet and legs count as false.
    assert centre["person_points"] > bottom["person_points"]
    assert centre["recall"] >= 0.91 and centre["precision"] >= 0.79
    assert held_out["recall"] >= 0.92 and held_out["precision"] >= 0.84
    assert bottom["precision"] < centre["precision"]


def test_argoverse_door_person_label_moves_half_a_metre_while_its_points_stay(shared_dir):
    """Frame 000000's precision with ground-truth boxes is lost on one label: the door person's box lies
    0.5 m nearer than in frames 1-2 (0.1 s later, the ego vehicle and the parked cars standing), while
    the scan holds as many points in frame 1's box in frame 0 as in frame 1: the label moved, not the
    person, and the points it left behind count as false removals."""
    check = evaluation.argoverse_door_label_check(shared_dir / "data" / "argoverse_kitti_peds")
    # Measured: 16 car labels, median move 0.016 m (13 under 0.1 m: one car drives by); the door person
    # 0.508 then 0.110 m; frame 0's scan has 161 points in frame 1's box, frame 1's scan 161.
    assert check["car_labels"] >= 10 and check["car_move_m_median"] < 0.05
    assert check["door_person_move_m"][0] > 0.4
    first = check["door_person_points_in_the_later_box"][0]
    assert first["frames"] == [0, 1] and first["its_own_scan"] >= 100
    assert abs(first["earlier_scan"] - first["its_own_scan"]) <= 0.05 * first["its_own_scan"]
