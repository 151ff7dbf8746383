"""End-to-end through the ``dynfilter`` command line."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from dynfilter.outputs import read_removed, read_trajectory
from dynfilter.pipeline import STAGES

REPO = Path(__file__).resolve().parents[1]


def dynfilter(*args, check=True, **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, "-m", "dynfilter.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=kwargs.pop("cwd", REPO),
        **kwargs,
    )
    if check and result.returncode != 0:
        raise AssertionError(f"exit {result.returncode}\n{result.stdout}\n{result.stderr}")
    return result


def test_demo_writes_every_output(tmp_path):
    result = dynfilter(
        "run", "examples/corridor.toml", "--max-frames", "3", "--output", tmp_path / "run", "--no-progress"
    )
    run = tmp_path / "run"
    for name in ("map.ply", "trajectory.tum", "removed.npz", "summary.json", "recording.rrd", "metrics.json"):
        assert (run / name).is_file(), name
    assert "recall" in result.stdout and "map" in result.stdout
    assert len(o3d.io.read_point_cloud(str(run / "map.ply")).points) > 1000
    assert np.loadtxt(run / "trajectory.tum").shape == (3, 8)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["config"]["sensor"]["preset"] == "experiment-2"
    assert summary["plugins"]["backend"]["name"] == "simple-icp"
    assert {"median", "p95"} <= set(summary["timings_ms"]["remove"])
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(run / "recording.rrd")], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "print", str(run / "recording.rrd")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    rows = {stage: 0 for stage in STAGES}
    for count, stage in re.findall(r"with (\d+) rows .*? - /timing/(\w+) ", printed):
        rows[stage] += int(count)
    assert rows == {stage: 3 for stage in STAGES}  # every stage's time, for every frame


def test_eval_reproduces_the_live_metrics(tmp_path):
    run = tmp_path / "run"
    dynfilter(
        "run",
        "examples/corridor.toml",
        "--max-frames",
        "3",
        "--output",
        run,
        "--no-progress",
        "--set",
        "rerun.enabled=false",
    )
    live = json.loads((run / "metrics.json").read_text())
    (run / "metrics.json").unlink()
    result = dynfilter("eval", run)
    again = json.loads((run / "metrics.json").read_text())
    assert again["removal"] == live["removal"]
    assert again["trajectory"] == pytest.approx(live["trajectory"])
    assert again["map"]["map_error_mean_m"] == pytest.approx(live["map"]["map_error_mean_m"], rel=1e-5)
    assert "in_view" in result.stdout


@pytest.mark.parametrize(
    "setting, expected",
    [
        ("backend.voxel_sise=0.2", ["[backend] voxel_sise", "did you mean 'voxel_size'", "allowed keys"]),
        ("backend.voxel_size=big", ["[backend] voxel_size", "expected a number"]),
        ("backend.name=kiss", ["[backend] name", "unknown backend 'kiss'", "simple-icp"]),
        ("sensor.name=kitti", ["[sensor]", "path"]),
    ],
)
def test_bad_config_exits_2_without_traceback(setting, expected):
    result = dynfilter("run", "examples/corridor.toml", "--set", setting, check=False)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    # A bad value given by --set names that --set; a key missing from the file names the file (issue 15, 19).
    source = "examples/corridor.toml" if setting.startswith("sensor.") else f"--set {setting}"
    assert source in result.stderr
    for text in expected:
        assert text in result.stderr, (text, result.stderr)


def test_missing_config_file_exits_2(tmp_path):
    result = dynfilter("run", tmp_path / "missing.toml", check=False)
    assert result.returncode == 2 and "config file not found" in result.stderr and "Traceback" not in result.stderr


def test_help_everywhere():
    for command in ([], ["run"], ["plugins"], ["eval"], ["view"], ["detect"], ["bench"]):
        result = dynfilter(*command, "--help")
        assert "Usage:" in result.stdout


def test_plugins_lists_builtins_with_options():
    result = dynfilter("plugins")
    for name in ("simulated-corridor", "ground-truth", "yolo", "frustum", "simple-icp", "odometry", "kiss-icp"):
        assert name in result.stdout
    assert "voxel_size (number, default" in result.stdout


def test_bench_prints_the_stage_table():
    result = dynfilter("bench", "examples/corridor.toml", "--max-frames", "3")
    assert "register" in result.stdout and "frames/s" in result.stdout


def test_sigkill_keeps_flushed_outputs_and_resume_finishes(tmp_path):
    run = tmp_path / "run"
    config = [
        "--set",
        "sensor.preset=continuous",
        "--set",
        "sensor.frames=30",
        "--set",
        "output.flush_every=2",
        "--set",
        "rerun.enabled=false",
        "--set",
        "removal.name=frustum",
    ]
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dynfilter.cli",
            "run",
            "examples/corridor.toml",
            "--output",
            str(run),
            "--no-progress",
            *config,
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            trajectory = run / "trajectory.tum"
            if trajectory.is_file() and len(trajectory.read_text().splitlines()) >= 6:
                break
            time.sleep(0.05)
        else:
            pytest.fail("the run never flushed 6 frames")
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    _, poses = read_trajectory(run / "trajectory.tum")
    removed = read_removed(run / "removed.npz")
    assert 6 <= len(poses) < 30
    # the trajectory is written last at each flush: every frame it lists is in removed.npz
    assert sorted(removed)[: len(poses)] == list(range(len(poses)))
    assert len(o3d.io.read_point_cloud(str(run / "map.ply")).points) > 0

    dynfilter("run", "--resume", run, "--no-progress")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and summary["frames"] == 30 and summary["resumed_frames"] >= 6

    reference = tmp_path / "reference"
    dynfilter("run", "examples/corridor.toml", "--output", reference, "--no-progress", *config)
    _, resumed_poses = read_trajectory(run / "trajectory.tum")
    _, reference_poses = read_trajectory(reference / "trajectory.tum")
    assert np.allclose(np.stack(resumed_poses), np.stack(reference_poses), atol=1e-6)
    a, b = read_removed(run / "removed.npz"), read_removed(reference / "removed.npz")
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)


def test_input_guesses_the_sensor_and_runs_the_default_pipeline(tmp_path, shared_dir):
    result = dynfilter(
        "run",
        "--input",
        shared_dir / "data" / "argoverse_kitti_peds",
        "--max-frames",
        "2",
        "--output",
        tmp_path / "run",
        "--no-progress",
        "--set",
        "rerun.enabled=false",
    )
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["config"]["sensor"]["name"] == "kitti"
    assert summary["plugins"]["detector"]["name"] == "yolo"
    assert summary["plugins"]["backend"]["name"] == "kiss-icp"
    assert summary["frames"] == 2 and summary["points_removed"] > 50
    assert "in_view" in result.stdout


def test_input_on_scans_without_images_runs_offline_with_no_model(tmp_path):
    from dynfilter.config import build_provider

    scans = tmp_path / "scans"
    scans.mkdir()
    sensor = build_provider("sensor", "simulated-world", seed=1, frames=4, render_images=False)
    for frame in sensor.frames():
        cloud = o3d.t.geometry.PointCloud()
        cloud.point.positions = o3d.core.Tensor(frame.points)
        assert o3d.t.io.write_point_cloud(str(scans / f"{frame.index:06d}.ply"), cloud)
    empty_models = tmp_path / "no-models"
    empty_models.mkdir()
    env = {**os.environ, "DYNFILTER_OFFLINE": "1", "DYNFILTER_MODEL_DIR": str(empty_models)}
    dynfilter(
        "run",
        "--input",
        tmp_path,
        "--output",
        tmp_path / "run",
        "--no-progress",
        "--set",
        "rerun.enabled=false",
        env=env,
    )
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["config"]["sensor"]["name"] == "folder"
    assert summary["plugins"]["detector"]["name"] == "none" and summary["config"]["removal"]["name"] == "none"
    assert summary["complete"] and summary["frames"] == 4
    assert not any(empty_models.iterdir())  # nothing was downloaded


def test_input_with_cameras_gets_the_recommended_removal(tmp_path, shared_dir):
    from dynfilter.config import validate_config
    from dynfilter.config_tables import RECOMMENDED_REMOVAL_STAGES
    from dynfilter.sensor_guess import config_for_input

    config = config_for_input(shared_dir / "data" / "argoverse_kitti_peds")
    assert config["detector"]["name"] == "yolo"
    resolved = validate_config(config).resolved()
    assert resolved["removal"]["name"] == "rgbd-cluster-nn"
    for stage, values in RECOMMENDED_REMOVAL_STAGES.items():
        assert resolved["removal"][stage]["enabled"] is values["enabled"]
