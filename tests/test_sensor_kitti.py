"""Sensor ``kitti``: real shared KITTI/Argoverse data and synthetic folders for the rest."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from dynfilter.errors import CorruptFrame, InputError
from dynfilter.frame_source import FrameSource
from dynfilter.geometry import invert, make_transform, transform_points, yaw_transform
from dynfilter.plugins import load_registry
from dynfilter.projection import project_points
from dynfilter_sensors import kitti_formats


@pytest.fixture(scope="module")
def shared_data(shared_dir) -> Path:
    """The shared real datasets (the lead's ``shared_dir`` fixture: $DYNFILTER_SHARED or ../shared)."""
    return shared_dir / "data"


def make_sensor(**options):
    entry = load_registry().get("sensor", "kitti")
    defaults = {o.name: o.default for o in entry.provider.options}
    return entry.provider.create({**defaults, **options})


# -- real data -----------------------------------------------------------------------------------


def test_argoverse_pedestrian_ground_truth_counts(shared_data):
    sensor = make_sensor(path=shared_data / "argoverse_kitti_peds")
    assert len(sensor) == 3
    frame = next(iter(sensor.frames()))
    truth = frame.ground_truth
    assert frame.points.dtype == np.float32 and frame.points.shape == (86185, 3)
    assert len(truth.instance_classes) == 47 and set(truth.instance_classes.values()) == {"person"}
    ids = truth.point_instance_ids
    assert ids.shape == (len(frame.points),)
    assert len(set(np.unique(ids)) - {0}) == 44
    assert int((ids > 0).sum()) == 715
    view = frame.camera("front")
    assert (view.intrinsics.width, view.intrinsics.height) == (616, 514)
    in_image = project_points(frame.points, view.T_camera_lidar, view.intrinsics).in_image
    assert int(((ids > 0) & in_image).sum()) == 244
    # The degenerate Argoverse 2D boxes ("615 y1 615 y2") are not turned into detections.
    assert 0 < len(truth.detections) < 47
    for detection in truth.detections:
        x1, y1, x2, y2 = detection.box
        assert x2 - x1 >= 1 and y2 - y1 >= 1 and detection.class_name == "person"
        assert truth.instance_classes[detection.instance_id] == "person"


def test_argoverse_person_points_project_into_their_2d_boxes(shared_data):
    frame = next(iter(make_sensor(path=shared_data / "argoverse_kitti_peds").frames()))
    view, truth = frame.camera("front"), frame.ground_truth
    projection = project_points(frame.points, view.T_camera_lidar, view.intrinsics)
    inside_own_box = total = 0
    for detection in truth.detections:
        mask = (truth.point_instance_ids == detection.instance_id) & projection.in_image
        u, v = projection.uv[mask].T
        x1, y1, x2, y2 = detection.box
        inside_own_box += int(((u >= x1 - 3) & (u <= x2 + 3) & (v >= y1 - 3) & (v <= y2 + 3)).sum())
        total += int(mask.sum())
    assert total > 50 and inside_own_box / total > 0.9


@pytest.mark.parametrize("folder", ["argoverse_kitti_peds", "kitti_raw_traffic"])
def test_projection_matches_kitti_p2_chain_exactly(shared_data, folder):
    """dynfilter's pinhole projection of T_camera_lidar equals KITTI's P2 · R0_rect · Tr_velo_to_cam."""
    sensor = make_sensor(path=shared_data / folder)
    frame = next(iter(sensor.frames()))
    calibration = sensor.calibrations[0]
    view = frame.cameras[0]
    projection = project_points(frame.points, view.T_camera_lidar, view.intrinsics)
    homogeneous = np.c_[frame.points.astype(np.float64), np.ones(len(frame.points))]
    image_points = homogeneous @ (calibration.P2 @ calibration.T_cam0_velo).T
    in_front = image_points[:, 2] > 1.0
    uv_kitti = image_points[in_front, :2] / image_points[in_front, 2:] + 0.5  # centre -> edge convention
    in_image = projection.in_image[in_front]
    assert in_image.sum() > 1000
    # float32 points: agreement to a thousandth of a pixel inside the image.
    assert np.abs(uv_kitti[in_image] - projection.uv[in_front][in_image]).max() < 2e-3


def test_kitti_raw_layout(shared_data):
    sensor = make_sensor(path=shared_data / "kitti_raw_traffic")
    assert len(sensor) == 20
    # P2 has a translation column: t = K^-1 P2[:, 3], about 6 cm along rectified x.
    tz = 2.745884e-03
    assert sensor.calibrations[0].T_cam2_cam0[:3, 3] == pytest.approx(
        [(44.85728 - 609.5593 * tz) / 721.5377, (0.2163791 - 172.854 * tz) / 721.5377, tz], abs=1e-12
    )
    frames = list(sensor.frames())
    assert [f.index for f in frames] == list(range(20))
    assert all(f.ground_truth is None for f in frames)
    assert frames[0].cameras[0].image.shape == (375, 1242, 3)
    assert np.allclose(np.diff([f.timestamp for f in frames]), 0.1)
    assert all(len(f.points) > 70000 and f.intensity.shape == (len(f.points),) for f in frames)


def test_open_path_recognises_kitti_folders(shared_data):
    provider = load_registry().get("sensor", "kitti").provider
    assert provider.open_path(shared_data / "argoverse_kitti_peds") == {
        "path": str(shared_data / "argoverse_kitti_peds")
    }
    assert provider.open_path(shared_data / "kitti_raw_traffic") is not None
    assert provider.open_path(shared_data / "kitti_tracking_mini") is None
    assert provider.open_path(shared_data / "coco_person") is None


def test_folder_without_lidar_is_a_clear_error(shared_data):
    with pytest.raises(InputError, match="velodyne"):
        make_sensor(path=shared_data / "kitti_tracking_mini")
    with pytest.raises(InputError, match=r"no LiDAR scans for sequence '0016'.*velodyne/0016/"):
        make_sensor(path=shared_data / "kitti_tracking_mini", sequence="0016")


def test_tracking_labels_of_the_shared_sequence(shared_data):
    labels = kitti_formats.read_tracking_labels(shared_data / "kitti_tracking_mini" / "label_02" / "0016.txt")
    pedestrians = [label for label in labels[2] if label.is_person(("pedestrian",))]
    assert len(pedestrians) == 8 and all(label.has_valid_box_2d for label in pedestrians)
    assert len([label for label in labels[2] if label.is_person()]) == 9  # and one cyclist
    calibration = kitti_formats.read_calibration(shared_data / "kitti_tracking_mini" / "calib" / "0016.txt")
    assert calibration.fx == pytest.approx(707.0493)  # 0016 has its own calibration


# -- synthetic folders ---------------------------------------------------------------------------

TR = make_transform(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), [0.1, -0.2, -0.3])
P2 = np.array([[500.0, 0.0, 320.0, 30.0], [0.0, 500.0, 240.0, 0.5], [0.0, 0.0, 1.0, 0.002]])


def _row(matrix) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(matrix).ravel())


def write_kitti_folder(
    root: Path,
    count: int = 4,
    *,
    style: str = "odometry",
    images: bool = True,
    depth: bool = False,
    labels: bool = False,
) -> list[np.ndarray]:
    """A small KITTI folder; returns the scans written."""
    rng = np.random.default_rng(3)
    (root / "velodyne").mkdir(parents=True)
    scans = []
    for index in range(count):
        points = rng.uniform([2, -5, -1], [20, 5, 2], size=(500 + index, 3)).astype(np.float32)
        records = np.c_[points, rng.uniform(0, 1, len(points))].astype(np.float32)
        records.tofile(root / "velodyne" / f"{index:06d}.bin")
        scans.append(points)
        if images:
            (root / "image_2").mkdir(exist_ok=True)
            image = np.full((480, 640, 3), (10 * index, 50, 200), dtype=np.uint8)  # RGB
            cv2.imwrite(str(root / "image_2" / f"{index:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        if depth:
            (root / "depth_2").mkdir(exist_ok=True)
            depth_mm = np.full((480, 640), 1000 + index, dtype=np.uint16)
            cv2.imwrite(str(root / "depth_2" / f"{index:06d}.png"), depth_mm)
        if labels:
            (root / "label_2").mkdir(exist_ok=True)
            # A pedestrian 10 m in front of the LiDAR: velo (10, 0, 0) -> cam0 via TR.
            x, y, z = transform_points(TR, np.array([[10.0, 0.0, -1.0]]))[0]
            (root / "label_2" / f"{index:06d}.txt").write_text(
                f"pedestrian 0 0 0 300 200 340 300 1.8 0.6 0.6 {x} {y} {z} 0\n"
                f"Car 0 0 0 0 0 50 50 1.5 1.6 4.0 {x} {y} {z + 5} 0\n"
                f"Cyclist 0 0 0 0 200 0 300 1.7 0.6 1.8 {x + 3} {y} {z} 0\n"
            )
    if style == "odometry":
        (root / "calib.txt").write_text("".join(f"P{i}: {_row(P2)}\n" for i in range(4)) + f"Tr: {_row(TR[:3])}\n")
    else:
        (root / "calib.txt").write_text(f"P2: {_row(P2)}\nR0_rect: {_row(np.eye(3))}\nTr_velo_to_cam: {_row(TR[:3])}\n")
    return scans


def test_poses_odometry_times_and_depth(tmp_path):
    count = 4
    scans = write_kitti_folder(tmp_path, count, depth=True)
    # Ground-truth LiDAR motion: 1 m forward and 0.1 rad left per frame, starting off the origin.
    lidar_poses = [yaw_transform(1.0 * k, 0.2 * k, 0.1 * k) for k in range(count)]
    start = yaw_transform(5.0, -3.0, 0.7)
    camera_poses = [TR @ start @ pose @ invert(TR) for pose in lidar_poses]
    (tmp_path / "poses.txt").write_text("".join(_row(p[:3]) + "\n" for p in camera_poses))
    odometry_poses = [yaw_transform(1.05 * k, 0.2 * k, 0.1 * k) for k in range(count)]
    (tmp_path / "odometry.txt").write_text("".join(_row((TR @ p @ invert(TR))[:3]) + "\n" for p in odometry_poses))
    (tmp_path / "times.txt").write_text("".join(f"{0.5 + 0.1037 * k:.6f}\n" for k in range(count)))

    sensor = make_sensor(path=tmp_path)
    frames = list(sensor.frames())
    assert len(frames) == len(sensor) == count
    for k, frame in enumerate(frames):
        assert np.allclose(frame.ground_truth.pose, lidar_poses[k], atol=1e-9)
        assert np.allclose(frame.odometry, odometry_poses[k], atol=1e-9)
        assert frame.timestamp == pytest.approx(0.5 + 0.1037 * k)
        assert np.array_equal(frame.points, scans[k])
        view = frame.camera("front")
        assert view.image[0, 0].tolist() == [10 * k, 50, 200]  # RGB, not BGR
        assert view.depth.dtype == np.float32 and view.depth[5, 5] == pytest.approx((1000 + k) / 1000)
        assert (view.intrinsics.fx, view.intrinsics.cx, view.intrinsics.width) == (500.0, 320.0, 640)
    assert np.allclose(frames[0].ground_truth.pose, np.eye(4))


def test_synthetic_labels_points_in_box_and_detections(tmp_path):
    write_kitti_folder(tmp_path, 1, style="tracking", labels=True)
    points = np.array(
        [[10.0, 0.0, -0.5], [10.0, 0.2, 0.5], [10.0, 0.0, 1.5], [10.0, -3.5, -0.5], [10.0, 1.0, 0.0], [5.0, 0.0, 0.0]],
        dtype=np.float32,
    )
    np.c_[points, np.zeros(len(points))].astype(np.float32).tofile(tmp_path / "velodyne" / "000000.bin")
    frame = next(iter(make_sensor(path=tmp_path).frames()))
    truth = frame.ground_truth
    # pedestrian = id 1 (box 1.8 m tall from z=-1), cyclist = id 2 (3 m to the right); the car is not a person.
    assert truth.instance_classes == {1: "person", 2: "person"}
    assert truth.point_instance_ids.tolist() == [1, 1, 0, 2, 0, 0]
    # The cyclist's 2D box "0 200 0 300" is degenerate: only the pedestrian's becomes a detection.
    assert [(d.instance_id, d.box) for d in truth.detections] == [(1, (300.0, 200.0, 340.0, 300.0))]


def test_labels_whose_location_is_the_box_centre(tmp_path):
    """``box_origin = "centre"``: the same 1.8 m pedestrian box, its location read as the centre (from
    z = -1.9 to -0.1): the point 0.5 m up leaves it, the one at -0.5 m stays; the cyclist's box moves too."""
    write_kitti_folder(tmp_path, 1, style="tracking", labels=True)
    points = np.array([[10.0, 0.0, -0.5], [10.0, 0.2, 0.5], [10.0, 0.0, -1.5], [10.0, -3.5, -0.5]], dtype=np.float32)
    np.c_[points, np.zeros(len(points))].astype(np.float32).tofile(tmp_path / "velodyne" / "000000.bin")
    bottom = next(iter(make_sensor(path=tmp_path).frames())).ground_truth
    centre = next(iter(make_sensor(path=tmp_path, box_origin="centre").frames())).ground_truth
    assert bottom.point_instance_ids.tolist() == [1, 1, 0, 2]
    assert centre.point_instance_ids.tolist() == [1, 0, 1, 2]
    assert [d.box for d in centre.detections] == [d.box for d in bottom.detections]  # 2D boxes as written


def test_corrupt_frame_mid_sequence_is_skipped_and_logged(tmp_path, caplog):
    write_kitti_folder(tmp_path, 4)
    bad = tmp_path / "velodyne" / "000002.bin"
    bad.write_bytes(bad.read_bytes()[:-6])
    sensor = make_sensor(path=tmp_path)
    with pytest.raises(CorruptFrame, match="000002.bin.*truncated"):
        sensor.read(2)
    source = FrameSource(sensor)
    with caplog.at_level(logging.WARNING, logger="dynfilter.frames"):
        indices = [frame.index for frame in source.frames()]
    assert indices == [0, 1, 3]
    assert len(source.skipped) == 1 and source.skipped[0][0] == 2
    assert "000002.bin" in source.skipped[0][1] and "truncated" in source.skipped[0][1]
    assert "000002.bin" in caplog.text
    with pytest.raises(InputError, match="truncated"):
        list(FrameSource(sensor, on_corrupt_frame="error").frames())


def test_single_truncated_scan_is_an_error(tmp_path):
    write_kitti_folder(tmp_path, 1)
    bad = tmp_path / "velodyne" / "000000.bin"
    bad.write_bytes(bad.read_bytes()[:-3])
    with pytest.raises(InputError, match=r"000000\.bin.*truncated"):
        list(make_sensor(path=tmp_path).frames())


@pytest.mark.parametrize(
    "calib_text, message",
    [
        ("P2: {p2}\nR0_rect: {r0}\n", "missing 'Tr_velo_to_cam'"),
        (
            "P2: {p2}\nR0_rect: {r0}\nTr_velo_to_cam: 1 0 0 0 0 1 0 0 0 0 1\n",
            "'Tr_velo_to_cam' has 11 values, expected 12",
        ),
        ("P2: 1 2 3\nTr: {tr}\n", "'P2' has 3 values, expected 12"),
        ("R0_rect: {r0}\nTr: {tr}\n", "missing 'P2'"),
    ],
)
def test_bad_calibration_is_a_clear_error(tmp_path, calib_text, message):
    write_kitti_folder(tmp_path, 2)
    (tmp_path / "calib.txt").write_text(calib_text.format(p2=_row(P2), r0=_row(np.eye(3)), tr=_row(TR[:3])))
    with pytest.raises(InputError, match=message) as error:
        make_sensor(path=tmp_path)
    assert "calib.txt" in str(error.value)


def test_image_and_scan_counts_that_differ(tmp_path):
    write_kitti_folder(tmp_path, 3)
    (tmp_path / "image_2" / "000001.png").unlink()
    with pytest.raises(InputError, match=r"2 image files for 3 scans.*missing 000001"):
        make_sensor(path=tmp_path)


def test_pose_count_must_match(tmp_path):
    write_kitti_folder(tmp_path, 3)
    (tmp_path / "poses.txt").write_text(_row(np.eye(4)[:3]) + "\n")
    with pytest.raises(InputError, match=r"poses.txt: 1 poses for 3 scans"):
        make_sensor(path=tmp_path)


def test_per_frame_calibration_folder_must_cover_every_scan(tmp_path):
    write_kitti_folder(tmp_path, 2)
    (tmp_path / "calib.txt").unlink()
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "000000.txt").write_text(
        f"P2: {_row(P2)}\nR0_rect: {_row(np.eye(3))}\nTr_velo_to_cam: {_row(TR[:3])}\n"
    )
    with pytest.raises(InputError, match="no calibration for 1 scans.*000001.txt"):
        make_sensor(path=tmp_path)


def test_tracking_layout_keeps_track_ids(tmp_path):
    """velodyne/0003/, image_02/0003/, calib/0003.txt (devkit keys without colons), label_02/0003.txt."""
    sequence = tmp_path / "seq"
    write_kitti_folder(sequence, 2, labels=False)
    for part, target in (("velodyne", "velodyne"), ("image_2", "image_02")):
        (tmp_path / target).mkdir(exist_ok=True)
        (sequence / part).rename(tmp_path / target / "0003")
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "0003.txt").write_text(
        f"P2: {_row(P2)}\nR_rect {_row(np.eye(3))}\nTr_velo_cam {_row(TR[:3])}\n"
    )
    x, y, z = transform_points(TR, np.array([[10.0, 0.0, -1.0]]))[0]
    (tmp_path / "label_02").mkdir()
    (tmp_path / "label_02" / "0003.txt").write_text(
        "".join(
            f"{frame} 7 Pedestrian 0 0 0 300 200 340 300 1.8 0.6 0.6 {x} {y} {z} 0\n"
            f"{frame} -1 DontCare -1 -1 -10 0 0 10 10 -1000 -1000 -1000 -10 -1 -1 -1\n"
            for frame in (0, 1)
        )
    )
    points = np.array([[10.0, 0.0, -0.5], [3.0, 3.0, 0.0]], dtype=np.float32)
    for k in range(2):
        np.c_[points, np.zeros(2)].astype(np.float32).tofile(tmp_path / "velodyne" / "0003" / f"{k:06d}.bin")
    frames = list(make_sensor(path=tmp_path, sequence="0003").frames())
    assert len(frames) == 2
    for frame in frames:
        assert frame.ground_truth.instance_classes == {8: "person"}
        assert frame.ground_truth.point_instance_ids.tolist() == [8, 0]
        assert [d.instance_id for d in frame.ground_truth.detections] == [8]


# -- speed paths: all boxes at once, reading ahead ----------------------------------------------------


def _box_by_box(points_rect, boxes, background=0):
    """The reference: one pass over the scan per box, first box wins."""
    ids = np.full(len(points_rect), background, dtype=np.int32)
    for instance_id, label in boxes:
        ids[kitti_formats.points_in_box_mask(points_rect, label) & (ids == background)] = instance_id
    return ids


def test_all_boxes_at_once_label_like_box_by_box_on_argoverse(shared_data):
    """Every label of the Argoverse frames (people and cars, overlapping boxes) gives the same ids."""
    sensor = make_sensor(path=shared_data / "argoverse_kitti_peds")
    for index, stem in enumerate(sensor.stems):
        points, _ = kitti_formats.read_velodyne_bin(sensor.layout.scans / f"{stem}.bin")
        labels = kitti_formats.read_object_labels(sensor.layout.labels / f"{stem}.txt")
        boxes = [(k, label) for k, label in enumerate(labels, start=1) if label.has_valid_box_3d]
        points_rect = transform_points(sensor.calibrations[index].T_cam0_velo, points)
        fast = kitti_formats.label_points_in_boxes(points_rect, boxes, 0)
        assert np.array_equal(fast, _box_by_box(points_rect, boxes))
        assert len(np.unique(fast)) > 40  # most boxes hold points: the test compares something


def test_all_boxes_at_once_on_rotated_overlapping_boxes():
    rng = np.random.default_rng(5)
    points = rng.uniform([-30, -3, 0], [30, 2, 60], (40_000, 3))
    points[:5] = np.nan  # non-finite points are in no box
    boxes = []
    for k in range(1, 31):
        x, z = rng.uniform(-25, 25), rng.uniform(2, 55)
        h, w, l = rng.uniform(1.0, 3.0), rng.uniform(0.5, 3.0), rng.uniform(0.5, 9.0)
        boxes.append(
            (
                k,
                kitti_formats.ObjectLabel(
                    "Car", 0, 0, 0, (0, 0, 1, 1), (h, w, l), (x, 1.5, z), rng.uniform(-np.pi, np.pi)
                ),
            )
        )
    boxes.append((31, boxes[0][1]))  # the same box twice: the first keeps its points
    fast = kitti_formats.label_points_in_boxes(points, boxes, -1)
    assert np.array_equal(fast, _box_by_box(points, boxes, -1))
    assert (fast == 31).sum() == 0 and (fast >= 0).sum() > 1000


@pytest.mark.parametrize("decode_images", ["on-demand", "eager"])
def test_a_missing_depth_png_is_a_warning_on_its_frame(tmp_path, decode_images):
    # depth_2/ has a PNG for every scan but one: that frame comes without depth and says so
    # (counted in summary.json's warnings), never silently.
    write_kitti_folder(tmp_path, 3, depth=True)
    (tmp_path / "depth_2" / "000001.png").unlink()
    frames = list(make_sensor(path=tmp_path, decode_images=decode_images).frames())
    assert [frame.index for frame in frames] == [0, 1, 2]
    assert frames[0].warnings == [] and frames[2].warnings == []
    (warning,) = frames[1].warnings
    assert "depth_2/000001.png" in warning and "no depth image" in warning
    assert frames[1].cameras[0].depth is None and frames[2].cameras[0].depth is not None
