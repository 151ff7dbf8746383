"""The dynamic-batch model copy (model_store.dynamic_model) and the lidar-guided detector's crops."""

from __future__ import annotations

import numpy as np
import pytest

from dynfilter.geometry import make_transform
from dynfilter.types import CameraIntrinsics, CameraView
from dynfilter_detectors.lidar_guided import CropParams, crop_rects
from dynfilter_detectors.model_store import SOURCE_SHA256_KEY, dynamic_model, sha256_of

ort = pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def source(shared_dir):
    return shared_dir / "models" / "yolox_nano.onnx"


@pytest.fixture(scope="module")
def copy(source, tmp_path_factory):
    import os

    folder = tmp_path_factory.mktemp("derived")
    previous = os.environ.get("DYNFILTER_DERIVED_DIR")
    os.environ["DYNFILTER_DERIVED_DIR"] = str(folder)
    try:
        before = sha256_of(source)
        path = dynamic_model(source)
        assert sha256_of(source) == before  # the source file is never touched
        assert path.parent == folder and dynamic_model(source) == path  # cached
        return path
    finally:
        if previous is None:
            os.environ.pop("DYNFILTER_DERIVED_DIR", None)
        else:
            os.environ["DYNFILTER_DERIVED_DIR"] = previous


def _session(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_the_copy_records_the_source_digest_and_has_dynamic_dims(source, copy):
    session = _session(copy)
    assert session.get_modelmeta().custom_metadata_map[SOURCE_SHA256_KEY] == sha256_of(source)
    shape = session.get_inputs()[0].shape
    assert isinstance(shape[0], str) and isinstance(shape[2], str) and isinstance(shape[3], str)


def test_the_copy_computes_what_the_source_does_one_by_one_and_batched(source, copy):
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 255, (3, 3, 416, 416)).astype(np.float32)
    original, dynamic = _session(source), _session(copy)
    single = [original.run(None, {"images": images[i : i + 1]})[0][0] for i in range(3)]
    batched = dynamic.run(None, {"images": images})[0]
    assert batched.shape == (3, 3549, 85)
    for i in range(3):
        np.testing.assert_allclose(batched[i], single[i], rtol=1e-4, atol=1e-4)
    small = dynamic.run(None, {"images": images[:2, :, :224, :224]})[0]
    assert small.shape == (2, (28 * 28 + 14 * 14 + 7 * 7), 85)


def _view():
    # KITTI-like camera 1.65 m above the floor looking along the LiDAR's x axis.
    rotation = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T_camera_lidar = make_transform(rotation, (0.0, 0.0, 0.0))
    intrinsics = CameraIntrinsics(1242, 375, 721.5, 721.5, 609.6, 172.9)
    return CameraView("front", np.zeros((375, 1242, 3), np.uint8), intrinsics, T_camera_lidar, 0.0)


def test_crops_are_sized_so_the_person_fills_them_and_near_people_are_left_to_the_full_pass():
    view, params = _view(), CropParams()
    full_scale = 416 / 1242
    centres = np.array([[6.0, 0.0, -0.8], [30.0, 2.0, -0.8], [30.0, 2.1, -0.8], [45.0, -4.0, -0.8]])
    rects = crop_rects(view, centres, params, full_scale)
    # 6 m: a 204 px person, 68 px in the model input: no crop. 30 m: one crop for both proposals.
    assert len(rects) == 2
    person_30 = 721.5 * params.person_height / 30.0
    side = rects[0][2] - rects[0][0]
    assert side == pytest.approx(max(params.min_crop, person_30 / params.person_fill), abs=1)
    u = 609.6 - 721.5 * 2.0 / 30.0
    assert rects[0][0] <= u < rects[0][2]
    assert all(0 <= r[0] < r[2] <= 1242 and 0 <= r[1] < r[3] <= 375 for r in rects)
    assert rects[1][2] - rects[1][0] == params.min_crop  # 45 m: small person, the smallest crop
    capped = crop_rects(view, centres, CropParams(max_crops=1), full_scale)
    assert capped == rects[:1]


def test_a_crop_is_shared_only_by_proposals_whose_whole_person_it_holds():
    from dynfilter_detectors.lidar_guided import CROP_MARGIN, PERSON_WIDTH_SHARE

    view, params = _view(), CropParams()
    full_scale = 416 / 1242
    person_px = 721.5 * params.person_height / 30.0  # 40.9 px tall at 30 m, crops of 81.8 px
    # 0.6 m beside the first person: wholly inside its crop. 1.4 m beside it (33.7 px): the proposal's
    # centre is inside the first crop, its person is not (cut at the crop's edge): a crop of its own.
    near = crop_rects(view, np.array([[30.0, 2.0, -0.8], [30.0, 2.6, -0.8]]), params, full_scale)
    edge = crop_rects(view, np.array([[30.0, 2.0, -0.8], [30.0, 3.4, -0.8]]), params, full_scale)
    assert len(near) == 1 and len(edge) == 2
    u = 609.6 - 721.5 * 3.4 / 30.0
    x0, _, x1, _ = edge[0]
    assert x0 <= u < x1  # the old rule (the centre inside an earlier crop) would have shared it
    x0, y0, x1, y1 = edge[1]
    half = 0.5 * PERSON_WIDTH_SHARE * person_px
    assert x0 + CROP_MARGIN * (x1 - x0) <= u - half and u + half <= x1 - CROP_MARGIN * (x1 - x0)


def test_on_argoverse_the_crops_find_people_the_full_image_pass_misses(shared_dir):
    from dynfilter.config import build_provider as build

    sensor = build("sensor", "kitti", path=shared_dir / "data" / "argoverse_kitti_peds")
    frame = sensor.read(1)
    plain = build("detector", "yolo").detect(frame)
    guided_detector = build("detector", "lidar-guided")
    guided = guided_detector.detect(frame)
    assert guided_detector.last_timings_ms["crops"] >= 3
    # Measured: 2 people without crops, 5 with them (the group 30 m away on the right-hand sidewalk).
    assert len(plain) <= 2 and len(guided) >= 5


FLOOR_Z = -1.65


def _road() -> np.ndarray:
    """A flat road 1.65 m below the sensor, 4-40 m ahead."""
    x, y = np.meshgrid(np.arange(4.0, 40.0, 0.25), np.arange(-8.0, 8.0, 0.25))
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, FLOOR_Z)]).astype(np.float32)


def _people(offsets: list[float], distance: float = 30.0, seed: int = 0) -> np.ndarray:
    """Person-sized columns (0.4 m across, 1.75 m tall, the side facing the sensor) at ``distance``
    and the given lateral offsets."""
    rng = np.random.default_rng(seed)
    z = np.arange(FLOOR_Z + 0.05, FLOOR_Z + 1.75, 0.05)
    columns = []
    for offset in offsets:
        angles = rng.uniform(-np.pi / 2, np.pi / 2, len(z))
        columns.append(np.column_stack([distance - 0.2 * np.cos(angles), offset + 0.2 * np.sin(angles), z]))
    return np.concatenate(columns).astype(np.float32)


def _street_scan(offsets: list[float], distance: float = 30.0) -> np.ndarray:
    return np.concatenate([_road(), _people(offsets, distance)])


def _frame(points):
    from dynfilter.types import Frame

    return Frame(index=0, timestamp=0.0, points=points, cameras=[_view()])


def test_people_side_by_side_merge_into_one_cluster_and_still_get_proposals():
    from dynfilter_detectors.lidar_guided import person_proposals

    # Three people 0.55 m apart: their columns merge into one 1.5 m wide cluster, wider than a person.
    frame = _frame(_street_scan([2.0, 2.55, 3.1]))
    groups = CropParams(max_group_footprint=3.0)
    grouped = person_proposals(frame, frame.cameras[0], groups)
    alone = person_proposals(frame, frame.cameras[0], CropParams())  # groups are off by default
    assert len(alone) == 0
    assert len(grouped) == 1  # 1.5 m: one piece of at most group_spacing (2 m)
    assert grouped[0, 0] == pytest.approx(30.0, abs=0.5) and 2.0 <= grouped[0, 1] <= 3.1
    rects = crop_rects(frame.cameras[0], grouped, groups, 416 / 1242)
    # The crop holds all three (u of y = 2.0 .. 3.1 m at 30 m).
    u = [609.6 - 721.5 * y / 30.0 for y in (2.0, 3.1)]
    assert len(rects) == 1 and rects[0][0] <= min(u) and max(u) <= rects[0][2]
    # A wider row is cut into pieces, one proposal each; one person alone stays a person proposal, first.
    row = _frame(np.concatenate([_street_scan([-3.0, -2.45, -1.9, -1.35, -0.8]), _people([4.5], 35.0)]))
    proposals = person_proposals(row, row.cameras[0], groups)
    assert len(proposals) == 3  # 2.6 m wide: two pieces
    assert proposals[0, 1] == pytest.approx(4.5, abs=0.3)  # the person before the group's pieces
    pieces = np.sort(proposals[1:, 1])
    assert -3.2 < pieces[0] < -1.9 < pieces[1] < -0.6 and pieces[1] - pieces[0] > 1.0


def test_without_a_scan_the_full_image_pass_runs_the_scanless_tiles(shared_dir):
    from dynfilter.config import build_provider as build
    from dynfilter.image_detection import image_frame

    detector = build("detector", "lidar-guided", tiles_without_scan="2x1")
    image = np.zeros((375, 1242, 3), np.uint8)
    detector.detect(image_frame(image))
    assert detector.last_timings_ms["views"] == 3 and detector.last_timings_ms["crops"] == 0
    frame = _frame(_street_scan([2.0]))
    frame.cameras[0] = CameraView("front", image, frame.cameras[0].intrinsics, frame.cameras[0].T_camera_lidar, 0.0)
    detector.detect(frame)
    assert detector.last_timings_ms["views"] == 2 and detector.last_timings_ms["crops"] == 1  # untiled + 1 crop
    with pytest.raises(Exception, match="tiles_without_scan"):
        build("detector", "lidar-guided", tiles_without_scan="3 by 2")
