"""Property-based tests (hypothesis) of the parsers and of the removal invariants.

Parsers: whatever text they are given, they return a result or raise
``InputError``/``ConfigError`` naming the file -- never another exception -- and
what the writers write (or a valid file holds) reads back the same.
Removal: removed indices lie within the scan, sorted, without duplicates, and
removing with two cameras equals the union of removing with each one alone.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dynfilter.config import build_provider, parse_override
from dynfilter.errors import ConfigError, InputError
from dynfilter.geometry import make_transform
from dynfilter.option_values import validate_options
from dynfilter.outputs import read_trajectory, write_trajectory
from dynfilter.providers import Option
from dynfilter.types import CameraIntrinsics, CameraView, Detection, Frame
from dynfilter_sensors import kitti_formats, tum_rgbd

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
any_float = st.floats(allow_nan=True, allow_infinity=True)
# Lines of "almost" well-formed files: numbers, words, separators and odd characters.
tokens = st.one_of(
    finite.map(repr),
    any_float.map(str),
    st.sampled_from(["P2:", "Tr:", "R0_rect:", ":", ",", "#", "nan", "inf", "-", "1e999", "0x10"]),
    st.text(st.characters(blacklist_categories=("Cs",)), max_size=6),
)
messy_text = st.lists(st.lists(tokens, max_size=14).map(" ".join), max_size=8).map("\n".join)


# One scratch folder for the module (removed at exit); each example overwrites its file.
_SCRATCH = tempfile.TemporaryDirectory(prefix="dynfilter-properties-")


def scratch_file(text: str, name: str) -> Path:
    path = Path(_SCRATCH.name) / name
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    return path


@st.composite
def rotations(draw) -> np.ndarray:
    quaternion = draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4))
    assume(np.linalg.norm(quaternion) > 1e-3)
    return Rotation.from_quat(quaternion).as_matrix()


@st.composite
def poses(draw) -> np.ndarray:
    translation = draw(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3))
    return make_transform(draw(rotations()), translation)


# -- KITTI calibration --------------------------------------------------------------------------


def _format(values, style: str) -> str:
    return " ".join(repr(float(v)) if style == "repr" else f"{v:.17e}" for v in np.ravel(values))


@given(
    P2=st.tuples(st.floats(10, 2000), st.floats(10, 2000), finite, finite, finite, finite, finite),
    R0=rotations(),
    Tr=poses(),
    layout=st.sampled_from(["odometry", "tracking", "devkit"]),
    style=st.sampled_from(["repr", "exp"]),
    extra=st.booleans(),
)
@SETTINGS
def test_calibration_round_trips(P2, R0, Tr, layout, style, extra):
    fx, fy, cx, cy, tx, ty, tz = P2
    matrix = np.array([[fx, 0.0, cx, tx], [0.0, fy, cy, ty], [0.0, 0.0, 1.0, tz]])
    if layout == "odometry":
        text = "".join(f"P{i}: {_format(matrix, style)}\n" for i in range(4)) + f"Tr: {_format(Tr[:3], style)}\n"
    elif layout == "tracking":
        text = (
            f"P2: {_format(matrix, style)}\nR0_rect: {_format(R0, style)}\nTr_velo_to_cam: {_format(Tr[:3], style)}\n"
        )
    else:  # the tracking devkit writes keys without the colon
        text = f"P2 {_format(matrix, style)}\nR_rect {_format(R0, style)}\nTr_velo_cam {_format(Tr[:3], style)}\n"
    if extra:
        text = "calib_time: 09-Jan-2012 13:57:47\n" + text + "\nS_02: 1.392e+03 5.12e+02\n"
    calibration = kitti_formats.read_calibration(scratch_file(text, "calib.txt"))
    assert np.array_equal(calibration.P2, matrix)
    assert np.array_equal(calibration.Tr_velo_to_cam, Tr)
    assert np.array_equal(calibration.R0_rect, np.eye(3) if layout == "odometry" else R0)
    assert (calibration.fx, calibration.cy) == (fx, cy)


@given(key=st.sampled_from(["P2", "Tr"]), count=st.integers(0, 20), missing=st.booleans())
@SETTINGS
def test_calibration_with_a_missing_matrix_or_the_wrong_count_names_it(key, count, missing):
    assume(missing or count != 12)
    values = {"P2": np.array([[500.0, 0, 320, 0], [0, 500, 240, 0], [0, 0, 1, 0]]), "Tr": np.eye(4)[:3]}
    lines = []
    for name, matrix in values.items():
        if name != key:
            lines.append(f"{name}: {_format(matrix, 'repr')}")
        elif not missing:
            lines.append(f"{name}: {' '.join(['1.0'] * count)}")
    path = scratch_file("\n".join(lines) + "\n", "calib.txt")
    with pytest.raises(InputError) as error:
        kitti_formats.read_calibration(path)
    message = str(error.value)
    assert str(path) in message and repr(key) in message
    assert ("missing" in message) if missing else (f"has {count} values, expected 12" in message)


@given(text=messy_text)
@SETTINGS
def test_calibration_parser_never_crashes(text):
    path = scratch_file(text, "calib.txt")
    try:
        calibration = kitti_formats.read_calibration(path)
    except InputError as error:
        assert str(path) in str(error)
        return
    assert np.isfinite(calibration.P2).all() and np.isfinite(calibration.T_camera_lidar).all()


# -- KITTI labels -------------------------------------------------------------------------------

label_types = st.sampled_from(["Pedestrian", "Person_sitting", "Cyclist", "Car", "DontCare", "pedestrian"])


@given(
    kind=label_types,
    numbers=st.lists(finite, min_size=13, max_size=13),
    occluded=st.integers(0, 3),
    score=st.none() | finite,
    track=st.none() | st.tuples(st.integers(0, 10**6), st.integers(-1, 10**4)),
)
@SETTINGS
def test_label_lines_round_trip(kind, numbers, occluded, score, track):
    truncated, alpha, *rest = numbers
    fields = [kind, repr(truncated), str(occluded), repr(alpha), *map(repr, rest)]
    if score is not None:
        fields.append(repr(score))
    if track is not None:
        fields = [str(track[0]), str(track[1]), *fields]
    label = kitti_formats.parse_label_line(fields, "label_02/0001.txt:3", tracking=track is not None)
    assert label.type == kind and label.truncated == truncated and label.occluded == occluded
    assert label.box_2d == tuple(rest[0:4]) and label.dimensions == tuple(rest[4:7])
    assert label.location == tuple(rest[7:10]) and label.rotation_y == rest[10] and label.score == score
    assert (label.frame, label.track_id) == (track if track is not None else (None, None))
    assert label.is_person() == (kind.lower() in {"pedestrian", "person_sitting", "cyclist"})


field_tokens = tokens.filter(lambda t: t.strip() and not any(c.isspace() for c in t))


@given(
    fields=st.lists(field_tokens, max_size=20) | st.lists(field_tokens, min_size=15, max_size=18),
    tracking=st.booleans(),
)
@SETTINGS
def test_label_parser_never_crashes(fields, tracking):
    try:
        kitti_formats.parse_label_line(fields, "label_2/000007.txt:2", tracking=tracking)
    except InputError as error:
        assert "label_2/000007.txt:2" in str(error)


@given(text=messy_text)
@FEW
def test_label_files_never_crash(text):
    for reader, name in (
        (kitti_formats.read_object_labels, "000000.txt"),
        (kitti_formats.read_tracking_labels, "0001.txt"),
    ):
        path = scratch_file(text, name)
        try:
            reader(path)
        except InputError as error:
            assert str(path) in str(error)


# -- TUM trajectories and list files ------------------------------------------------------------


@given(samples=st.lists(st.tuples(st.floats(0, 2e9, allow_nan=False), poses()), max_size=12))
@SETTINGS
def test_tum_trajectory_round_trips(samples):
    path = scratch_file("", "trajectory.tum")
    write_trajectory(path, [t for t, _ in samples], [p for _, p in samples])
    times, read = read_trajectory(path)
    assert len(read) == len(samples)
    for (t, pose), t_read, pose_read in zip(samples, times, read):
        assert abs(t_read - t) <= 1e-6  # written with 6 decimals
        assert np.allclose(pose_read, pose, atol=1e-6)
    # The sensor-side reader (tum-rgbd groundtruth.txt) reads the same file the same way.
    tum_times, tum_poses = tum_rgbd.read_trajectory(path)
    assert np.array_equal(np.sort(tum_times), np.sort(times)) and len(tum_poses) == len(read)


@given(text=messy_text)
@SETTINGS
def test_tum_trajectory_readers_never_crash(text):
    path = scratch_file(text, "groundtruth.txt")
    for reader in (read_trajectory, tum_rgbd.read_trajectory):
        try:
            times, read = reader(path)
        except InputError as error:
            assert str(path) in str(error)
            continue
        assert len(times) == len(read)
        assert all(np.allclose(p[:3, :3] @ p[:3, :3].T, np.eye(3), atol=1e-6) for p in read)


@given(
    entries=st.lists(
        st.tuples(
            st.floats(0, 1e9, allow_nan=False),
            st.lists(st.from_regex(r"[a-z0-9_./]{1,12}", fullmatch=True), max_size=3),
        ),
        max_size=15,
    ),
    comments=st.lists(
        st.text(
            st.characters(
                blacklist_categories=("Cs",), blacklist_characters="\r\n\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"
            ),
            max_size=20,
        ),
        max_size=3,
    ),
)
@SETTINGS
def test_tum_list_files_round_trip_sorted(entries, comments):
    lines = [f"# {c}" for c in comments] + [f"{t!r} {' '.join(v)}" for t, v in entries]
    read = tum_rgbd.read_file_list(scratch_file("\n".join(lines) + "\n", "rgb.txt"))
    assert [t for t, _ in read] == sorted(t for t, _ in entries)
    assert sorted((t, tuple(v)) for t, v in read) == sorted((t, tuple(v)) for t, v in entries)


@given(text=messy_text)
@SETTINGS
def test_tum_list_parser_never_crashes(text):
    path = scratch_file(text, "depth.txt")
    try:
        read = tum_rgbd.read_file_list(path)
    except InputError as error:
        assert str(path) in str(error)
        return
    assert [t for t, _ in read] == sorted(t for t, _ in read)


# -- config values ------------------------------------------------------------------------------


def toml_value(value) -> str:
    """``value`` in TOML syntax (tomllib only reads; the strategies below only make what this writes)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")  # TOML escapes DEL too
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(type(value))


toml_scalars = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    any_float,
    st.text(st.characters(blacklist_categories=("Cs",)), max_size=12),
)
toml_values = st.recursive(
    toml_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.from_regex(r"[a-z_]{1,6}", fullmatch=True), inner, max_size=3)
    ),
    max_leaves=8,
)


def same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


@given(
    value=toml_values,
    table=st.sampled_from(["backend", "sensor", "removal.tracking"]),
    key=st.from_regex(r"[a-z_]{1,10}", fullmatch=True),
)
@SETTINGS
def test_override_values_round_trip(value, table, key):
    keys, parsed = parse_override(f"{table}.{key}={toml_value(value)}")
    assert keys == [*table.split("."), key]
    assert same(value, parsed), (value, parsed)


@given(word=st.from_regex(r"[A-Za-z][A-Za-z0-9_\-]{0,15}", fullmatch=True))
@SETTINGS
def test_bare_words_are_strings(word):
    assume(word not in ("true", "false", "inf", "nan"))
    assert parse_override(f"detector.model={word}") == (["detector", "model"], word)


DECLARED = (
    Option("flag", bool, False, "a boolean"),
    Option("count", int, 3, "an integer", min=0, max=100),
    Option("size", float, 0.1, "a number", min=0.0),
    Option("mode", str, "a", "a choice", choices=("a", "b", "c")),
    Option("label", str, "", "any string"),
    Option("where", Path, None, "a path"),
    Option("must", Path, None, "an existing path", must_exist=True),
    Option("names", list[str], [], "strings"),
    Option("numbers", list[float], [], "numbers", min=-1.0, max=1.0),
    Option("table", dict, {}, "a table"),
)
TYPES = {
    "flag": bool,
    "count": int,
    "size": float,
    "mode": str,
    "label": str,
    "where": Path,
    "must": Path,
    "names": list,
    "numbers": list,
    "table": dict,
}


@given(name=st.sampled_from([o.name for o in DECLARED]), value=toml_values)
@SETTINGS
def test_any_value_validates_or_is_a_config_error(name, value):
    base = Path(tempfile.gettempdir())
    try:
        result = validate_options(DECLARED, {name: value}, source="pipeline.toml", table="backend", base_dir=base)
    except ConfigError as error:
        assert str(error).startswith(f"pipeline.toml: [backend] {name}: ")
        return
    checked = result[name]
    assert isinstance(checked, TYPES[name])
    assert set(result) == {o.name for o in DECLARED}
    if name in ("size", "numbers"):
        assert all(math.isfinite(v) for v in (checked if isinstance(checked, list) else [checked]))


@given(key=st.text(min_size=1, max_size=12))
@SETTINGS
def test_unknown_keys_are_config_errors(key):
    assume(key not in {o.name for o in DECLARED})
    with pytest.raises(ConfigError, match=r"unknown key"):
        validate_options(DECLARED, {key: 1}, source="pipeline.toml", table="backend", base_dir=Path("."))


# -- removal invariants -------------------------------------------------------------------------


def frustum():
    return build_provider("removal", "frustum")


INTRINSICS = CameraIntrinsics(160, 120, 100.0, 100.0, 80.0, 60.0)
OPTICAL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # LiDAR axes -> optical axes


def camera(name: str, yaw: float) -> CameraView:
    """A camera looking along LiDAR yaw ``yaw`` from the LiDAR origin."""
    c, s = np.cos(yaw), np.sin(yaw)
    R_lidar_camera_axes = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = make_transform(OPTICAL @ R_lidar_camera_axes.T, [0.0, 0.0, 0.0])
    return CameraView(name, np.zeros((120, 160, 3), np.uint8), INTRINSICS, T, 0.0)


@st.composite
def scenes(draw):
    """A scan (background + a few person-sized clusters around the LiDAR) and boxes in two cameras."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    points = [rng.uniform([-15, -15, -1], [15, 15, 2], size=(draw(st.integers(0, 600)), 3))]
    for _ in range(draw(st.integers(0, 4))):
        angle, distance = rng.uniform(-np.pi, np.pi), rng.uniform(2, 10)
        centre = np.array([distance * np.cos(angle), distance * np.sin(angle), 0.0])
        points.append(centre + rng.normal(0, [0.2, 0.2, 0.5], size=(draw(st.integers(1, 150)), 3)))
    points = np.concatenate(points).astype(np.float32)
    box = st.tuples(st.floats(-20, 170), st.floats(-20, 130), st.floats(1, 120), st.floats(1, 120)).map(
        lambda b: (b[0], b[1], b[0] + b[2], b[1] + b[3])
    )
    detections = {
        name: [Detection(name, "person", 0.9, b) for b in draw(st.lists(box, max_size=3))] for name in ("front", "left")
    }
    return points, detections


@given(scene=scenes())
@FEW
def test_removal_indices_are_in_the_scan_sorted_unique_and_a_union_over_cameras(scene):
    points, detections = scene
    strategy = frustum()
    cameras = {"front": camera("front", 0.0), "left": camera("left", np.pi / 2)}

    def removed(names):
        frame = Frame(0, 0.0, points, cameras=[cameras[n] for n in names])
        result = strategy.remove(frame, [d for n in names for d in detections[n]])
        indices = np.asarray(result.removed)
        assert indices.dtype.kind == "i"
        assert np.all((indices >= 0) & (indices < len(points)))
        assert np.all(np.diff(indices) > 0)  # sorted, no duplicates
        return indices

    both = removed(["front", "left"])
    union = np.union1d(removed(["front"]), removed(["left"]))
    assert np.array_equal(both, union)
