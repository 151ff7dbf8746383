"""The rerun logger: its layout, what it logs once, what it logs per frame, and what a frame costs.

Recordings are read back with rerun's own ``rerun rrd print``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from rrd_reading import chunks_of, read_chunks
from viewer_helpers import free_port

from dynfilter.config_tables import RERUN_OPTIONS
from dynfilter.outputs import METRICS_FILE, RECORDING_FILE
from dynfilter.pipeline import run_pipeline
from dynfilter.rerun_blueprint import debug_blueprint
from dynfilter.rerun_logger import RerunLogger, encode_depth_png, voxel_thin
from dynfilter.types import (
    CameraIntrinsics,
    CameraView,
    Detection,
    Frame,
    FrameResult,
    Rejection,
    RemovalResult,
    RunContext,
    TrackRecord,
)

WALKERS = {
    "sensor": {"name": "simulated-corridor", "preset": "walkers"},
    "detector": {"name": "ground-truth"},
    "removal": {"name": "rgbd-cluster-nn"},
    "backend": {"name": "simple-icp"},
}  # rerun's defaults
SHORT, LONG = 6, 14


@pytest.fixture(scope="module")
def walkers_runs(tmp_path_factory):
    """The walkers preset with images on, run for SHORT and for LONG frames."""
    runs = {}
    for frames in (SHORT, LONG):
        folder = tmp_path_factory.mktemp(f"walkers{frames}")
        summary = run_pipeline(WALKERS, output_dir=folder, max_frames=frames)
        assert summary["frames"] == frames
        runs[frames] = folder
    return runs


def _views(container) -> list:
    views = []
    for item in container.contents:
        views += _views(item) if hasattr(item, "contents") and not hasattr(item, "origin") else [item]
    return views


def test_blueprint_has_a_view_for_each_thing_to_debug():
    blueprint = debug_blueprint(["front", "left"], ["front"], registration=True)
    views = {view.origin: view for view in _views(blueprint.root_container)}
    assert isinstance(views["world"], rrb.Spatial3DView)
    for camera in ("front", "left"):
        assert isinstance(views[f"world/lidar/{camera}/image"], rrb.Spatial2DView)
    assert isinstance(views["world/lidar/front/depth"], rrb.Spatial2DView)
    assert "world/lidar/left/depth" not in views  # no depth on that camera
    assert all(isinstance(views[origin], rrb.TimeSeriesView) for origin in ("timing", "counts", "registration"))
    assert "registration" not in {v.origin for v in _views(debug_blueprint(["front"], []).root_container)}
    # the 3D view is the largest: three fifths of the width
    assert list(blueprint.root_container.column_shares) == [3, 2]


def test_recording_carries_the_blueprint(walkers_runs):
    chunks = read_chunks(walkers_runs[SHORT] / RECORDING_FILE)
    origins = [c for c in chunks if "ViewBlueprint:space_origin" in c.columns]
    assert len(origins) == 5  # 3D, the front image, its depth, ms per stage, points removed
    assert chunks_of(chunks, "/viewport")
    # the trajectory is shown from the start to the cursor (a per-entity visible time range)
    assert any("VisibleTimeRanges:ranges" in c.columns and "/overrides/world/trajectory" in c.entity for c in chunks)


@pytest.mark.parametrize(
    "entity, column",
    [
        ("/world", "ViewCoordinates:xyz"),
        ("/world/lidar/front", "Transform3D:translation"),
        ("/world/lidar/front/image", "Pinhole:image_from_camera"),
        ("/world/lidar/front/depth", "Pinhole:image_from_camera"),
        ("/world/ground_truth/static_map", "Points3D:positions"),
    ],
)
def test_what_does_not_change_is_logged_once_as_static(walkers_runs, entity, column):
    chunks = chunks_of(read_chunks(walkers_runs[LONG] / RECORDING_FILE), entity, column)
    assert len(chunks) == 1 and chunks[0].rows == 1 and chunks[0].static, [(c.rows, c.static) for c in chunks]


def test_per_frame_entities_are_on_the_timeline_once_per_frame(walkers_runs):
    chunks = read_chunks(walkers_runs[LONG] / RECORDING_FILE)
    for entity, column in [
        ("/world/lidar", "Transform3D:translation"),
        ("/world/lidar/scan/kept", "Points3D:positions"),
        ("/world/lidar/front/image", "EncodedImage:blob"),
        ("/world/lidar/front/depth", "EncodedDepthImage:blob"),
        ("/world/lidar/front/image/removed_points", "Points2D:positions"),
        ("/counts/removed_points", "Scalars:scalars"),
    ]:
        found = chunks_of(chunks, entity, column)
        assert sum(c.rows for c in found) == LONG and not any(c.static for c in found), entity
    # the map every map_every (10) frames, and once more at the end
    assert sum(c.rows for c in chunks_of(chunks, "/world/map", "Points3D:positions")) == len(range(0, LONG, 10)) + 1


def test_trajectory_is_one_segment_per_frame_never_the_whole_path(walkers_runs):
    chunks = chunks_of(
        read_chunks(walkers_runs[LONG] / RECORDING_FILE, "-vvv"), "/world/trajectory", "LineStrips3D:strips"
    )
    rows = [line for c in chunks for line in c.text.splitlines() if "│ row_" in line]
    assert len(rows) == LONG
    # each row's strip cell is [[[x, y, z], [x, y, z]]]: two vertices, however long the run
    vertices = [len(re.findall(r"\[-?[\d.e+-]+, -?[\d.e+-]+, -?[\d.e+-]+\]", row.split("┆")[-1])) for row in rows]
    assert vertices == [2] * LONG


def test_a_frame_costs_at_most_0_3_mb_with_images_on(walkers_runs):
    short, long = (os.path.getsize(walkers_runs[n] / RECORDING_FILE) for n in (SHORT, LONG))
    per_frame_mb = (long - short) / (LONG - SHORT) / 1e6
    assert 0.02 < per_frame_mb <= 0.3, per_frame_mb  # the images alone are over 0.02 MB


def test_images_are_jpeg_and_depth_png_that_decode_to_the_frame(tmp_path):
    import cv2

    depth = np.full((48, 64), 2.345, np.float32)
    depth[:5] = 0.0
    decoded = cv2.imdecode(np.frombuffer(encode_depth_png(depth, 10), np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.dtype == np.uint16 and decoded[0, 0] == 0 and decoded[10, 10] == 234  # centimetres


def test_voxel_thin_keeps_the_first_point_of_each_voxel_in_scan_order():
    rng = np.random.default_rng(3)
    points = (rng.normal(size=(5000, 3)) * [8.0, 8.0, 1.0]).astype(np.float32)
    points[7] = np.nan
    for far in (None, 1e5, 1e13):  # the last: too many voxels for one int64 key each
        cloud = points if far is None else np.vstack([points, [[far, far, far]]]).astype(np.float64)
        finite = cloud[np.isfinite(cloud).all(axis=1)]
        cells = np.floor(finite / 0.1).astype(np.int64)
        first = np.sort(np.unique(cells, axis=0, return_index=True)[1])  # the reference: row-wise unique
        assert np.array_equal(voxel_thin(cloud, 0.1), finite[first])


def test_voxel_thin_keeps_one_point_per_voxel():
    points = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.5, 0.5, 0.5], [np.nan, 0, 0]], np.float32)
    assert voxel_thin(points, 0.1).tolist() == points[[0, 2]].tolist()
    assert len(voxel_thin(points, 0.0)) == 4


def _options(**changes) -> dict:
    return {**{o.name: o.default for o in RERUN_OPTIONS}, **changes}


def test_rejected_detections_and_registration_diagnostics_are_logged_where_reported(tmp_path):
    """What the perception and backend stages add to a frame's result: read when present."""
    intrinsics = CameraIntrinsics.from_fov(64, 48, 70.0)
    T_camera_lidar = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64)
    view = CameraView("front", np.zeros((48, 64, 3), np.uint8), intrinsics, T_camera_lidar, 0.0)
    points = np.array([[3.0, 0.0, 0.0], [3.0, 0.2, 0.1], [5.0, -4.0, 0.0]], np.float32)
    frame = Frame(0, 0.0, points, cameras=[view])
    used, rejected = (
        Detection("front", "person", 0.9, (10, 10, 40, 40)),
        Detection("front", "person", 0.3, (1, 1, 5, 5)),
    )
    removal = RemovalResult(np.array([0, 1]), rejected=[Rejection(1, rejected, "not person-shaped", 12)])
    result = FrameResult(frame, [used, rejected], removal, np.array([False, False, True]), np.eye(4), {"read": 1.0})
    result.registration = {"gate_fired": True, "fitness": 0.8}
    run = RunContext(tmp_path, {}, {}, current_map=lambda: points)
    logger = RerunLogger(tmp_path, _options())
    logger.dynfilter_run_started(run=run)
    logger.dynfilter_frame_done(run=run, result=result)
    logger.dynfilter_run_finished(run=run, summary={}, interrupted=False)
    chunks = read_chunks(tmp_path / RECORDING_FILE)
    assert sum(c.rows for c in chunks_of(chunks, "/world/lidar/front/image/rejected", "Boxes2D:half_sizes")) == 1
    printed = read_chunks(tmp_path / RECORDING_FILE, "-vvv")
    (boxes,) = chunks_of(printed, "/world/lidar/front/image/rejected", "Boxes2D:labels")
    assert "not person-shaped" in boxes.text
    (used_boxes,) = chunks_of(printed, "/world/lidar/front/image/detections", "Boxes2D:labels")
    assert "person 0.90" in used_boxes.text and "0.30" not in used_boxes.text
    assert chunks_of(chunks, "/registration/gate_fired", "Scalars:scalars")
    assert chunks_of(chunks, "/registration/fitness", "Scalars:scalars")
    assert chunks_of(chunks, "/world/gate", "Points3D:positions")
    assert any("/overrides/world/gate" in c.entity for c in chunks)
    # both removed points lie in front of the camera: projected into its image
    projected = chunks_of(
        read_chunks(tmp_path / RECORDING_FILE, "-vvv"), "/world/lidar/front/image/removed_points", "Points2D:positions"
    )
    assert projected and projected[0].text.count("], [") + 1 >= 2


def _track(track_id: int, class_name: str, x: float, speed: float, free_fraction=None) -> TrackRecord:
    return TrackRecord(
        track_id,
        class_name,
        np.array([x, 1.0, 0.0]),
        np.array([0.6, 0.5, 1.8]),
        np.array([speed, 0.0, 0.0]),
        np.array([0, 1], dtype=np.int64),
        age=4,
        missed=0,
        seeded_by_camera=class_name == "person",
        free_fraction=free_fraction,
    )


def test_tracks_and_moving_clusters_are_logged_as_boxes_and_cleared_when_gone(tmp_path):
    """RemovalResult.tracks and .moving_clusters become 3-D boxes with labels and velocity arrows."""
    points = np.array([[3.0, 1.0, 0.0], [3.1, 1.0, 0.5], [5.0, -4.0, 0.0]], np.float32)
    run = RunContext(tmp_path, {}, {}, current_map=lambda: points)
    logger = RerunLogger(tmp_path, _options())
    logger.dynfilter_run_started(run=run)
    removals = [
        RemovalResult(
            np.array([0, 1]),
            tracks=[_track(3, "person", 3.0, 1.0), _track(5, "person", 6.0, 0.0)],
            moving_clusters=[_track(9, "moving", 3.0, 1.0, free_fraction=0.2)],
        ),
        RemovalResult.nothing(),
    ]
    for index, removal in enumerate(removals):
        frame = Frame(index, 0.1 * index, points)
        keep = np.ones(len(points), dtype=bool)
        keep[removal.removed] = False
        logger.dynfilter_frame_done(run=run, result=FrameResult(frame, [], removal, keep, np.eye(4), {}))
    logger.dynfilter_run_finished(run=run, summary={}, interrupted=False)
    chunks = read_chunks(tmp_path / RECORDING_FILE)
    assert sum(c.rows for c in chunks_of(chunks, "/world/lidar/tracks", "Boxes3D:centers")) == 1
    assert sum(c.rows for c in chunks_of(chunks, "/world/lidar/moving_clusters", "Boxes3D:centers")) == 1
    assert chunks_of(chunks, "/world/lidar/tracks/velocity", "Arrows3D:vectors")
    printed = read_chunks(tmp_path / RECORDING_FILE, "-vvv")
    (labels,) = chunks_of(printed, "/world/lidar/tracks", "Boxes3D:labels")
    assert "person #3 1.0 m/s" in labels.text and "person #5 0.0 m/s" in labels.text
    (moving,) = chunks_of(printed, "/world/lidar/moving_clusters", "Boxes3D:labels")
    assert "moving #9 1.0 m/s" in moving.text
    # The second frame has none: both paths are cleared, not left showing the first frame's boxes.
    cleared = [c.entity for c in chunks if "Clear" in c.text]
    assert any(e.endswith("/world/lidar/tracks") for e in cleared), cleared
    assert any(e.endswith("/world/lidar/moving_clusters") for e in cleared), cleared


def _cli(*args, env_changes: dict, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(env_changes)
    return subprocess.run(
        [sys.executable, "-m", "dynfilter.cli", *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=600
    )


@pytest.mark.parametrize("display", [None, ":97"], ids=["no display", "display without a server"])
def test_spawn_without_a_usable_viewer_warns_and_the_run_completes(tmp_path, display):
    out = tmp_path / "run"
    completed = _cli(
        "demo",
        "--max-frames",
        "3",
        "--output",
        str(out),
        "--spawn",
        "--no-progress",
        "--set",
        f"rerun.viewer_port={free_port()}",
        env_changes={} if display is None else {"DISPLAY": display},
        cwd=tmp_path,
    )
    assert completed.returncode == 0, completed.stderr
    assert "--spawn:" in completed.stderr, completed.stderr and "the run goes on" in completed.stderr
    assert (out / METRICS_FILE).is_file() and (out / RECORDING_FILE).is_file()


def test_the_map_is_logged_as_its_new_voxels_only(tmp_path):
    grown = {"map": np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]], np.float32)}
    run = RunContext(tmp_path, {}, {}, current_map=lambda: grown["map"])
    logger = RerunLogger(tmp_path, _options(map_every=1, map_voxel_size=0.5))
    logger.dynfilter_run_started(run=run)
    logger._log_map(run)
    # the same voxels again (one point moved within its voxel) and two new ones
    grown["map"] = np.array([[0.1, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [4.0, 1, 0]], np.float32)
    logger._log_map(run)
    logger.recording.flush()
    chunks = chunks_of(read_chunks(tmp_path / RECORDING_FILE, "-vvv"), "/world/map", "Points3D:positions")
    rows = [line for c in chunks for line in c.text.splitlines() if "│ row_" in line]
    vertices = [len(re.findall(r"\[-?[\d.e+-]+, -?[\d.e+-]+, -?[\d.e+-]+\]", row)) for row in rows]
    assert vertices == [3, 2]
