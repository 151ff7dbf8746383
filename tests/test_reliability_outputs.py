"""Issue 15, items 1-5 and 7: what a run writes survives a full disk, a shared folder, a bad
backend, unreadable input and planted symbolic links.

Each case runs the real command line (in this process, or in a subprocess where a
resource limit or a second process is needed) on the small KITTI-style folder of
``reliability_helpers``.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import open3d as o3d
import pytest
from reliability_helpers import REPO, invoke, kitti_config, lidar_only_corridor, start_dynfilter, write_kitti_folder
from test_bad_input import assert_user_error, summary_of

from dynfilter.api import Provider, hookimpl, option
from dynfilter.config import validate_config
from dynfilter.errors import PluginError
from dynfilter.outputs import read_removed, read_trajectory
from dynfilter.pipeline import Pipeline
from dynfilter.plugins import Registry, plugin_manager


@pytest.fixture
def kitti(tmp_path) -> Path:
    return write_kitti_folder(tmp_path / "kitti", 6)


def ply_is_whole(path: Path) -> tuple[int, int]:
    """(vertices the header promises, vertices Open3D reads); a whole binary PLY has both equal."""
    head = path.read_bytes()[:4096]
    header = head[: head.index(b"end_header\n") + len(b"end_header\n")].decode()
    promised = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    assert path.stat().st_size == len(header) + promised * 24  # x y z doubles
    return promised, len(o3d.io.read_point_cloud(str(path)).points)


# -- 1. a full disk (file size limit) during a flush ----------------------------------------------


def run_with_file_size_limit(config: Path, run: Path, limit: int) -> subprocess.CompletedProcess:
    """``dynfilter run config --output run`` in a process that cannot write a file beyond ``limit`` bytes."""

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return subprocess.run(
        [sys.executable, "-m", "dynfilter.cli", "run", str(config), "--output", str(run), "--no-progress"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limited,
    )


def test_file_size_limit_ends_the_run_non_zero_and_keeps_the_last_whole_map(tmp_path, kitti):
    config = kitti_config(kitti, tmp_path / "pipeline.toml", output={"flush_every": 1})
    reference = invoke("run", config, "--output", tmp_path / "reference", "--no-progress")
    assert reference.returncode == 0, reference.stderr
    full_size = (tmp_path / "reference" / "map.ply").stat().st_size
    limit = full_size - 1000  # the last flushes' maps do not fit; the first ones do

    run = tmp_path / "run"
    result = run_with_file_size_limit(config, run, limit)
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert f"could not write {run / 'map.ply'}" in result.stderr and "file size limit" in result.stderr
    assert "Traceback" not in result.stderr
    summary = summary_of(run)
    assert summary["status"] == "interrupted" and not summary["complete"]
    promised, read = ply_is_whole(run / "map.ply")  # the last good flush's map, whole
    assert promised == read > 1000
    assert (run / "map.ply").stat().st_size <= limit
    frames = len(read_trajectory(run / "trajectory.tum")[1])
    assert 1 <= frames < 6 and sorted(read_removed(run / "removed.npz"))[:frames] == list(range(frames))
    assert not [p.name for p in run.iterdir() if p.name.startswith(".map.")], "a partial map left behind"


def test_a_full_disk_at_the_last_write_leaves_a_summary_that_is_not_complete(tmp_path, kitti):
    """No flush before the end: the final map does not fit. summary.json (smaller) must say the run
    was stopped, so that --resume continues it instead of answering that it is complete."""
    config = kitti_config(kitti, tmp_path / "pipeline.toml", output={"flush_every": 100})
    reference = invoke("run", config, "--output", tmp_path / "reference", "--no-progress")
    assert reference.returncode == 0, reference.stderr
    limit = (tmp_path / "reference" / "map.ply").stat().st_size // 2
    assert (tmp_path / "reference" / "summary.json").stat().st_size < limit

    run = tmp_path / "run"
    result = run_with_file_size_limit(config, run, limit)
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert f"could not write {run / 'map.ply'}" in result.stderr and "Traceback" not in result.stderr
    summary = summary_of(run)
    assert summary["status"] == "interrupted" and not summary["complete"]
    assert "while writing the outputs" in summary["interrupted"]
    resumed = invoke("run", "--resume", run, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert summary_of(run)["complete"] and ply_is_whole(run / "map.ply")[0] > 1000


# -- 2. another run's outputs in the folder -------------------------------------------------------


def test_a_run_into_another_runs_folder_is_refused_unless_overwrite(tmp_path, kitti):
    run = tmp_path / "run"
    first = invoke(
        "run",
        kitti_config(kitti, tmp_path / "first.toml", removal={"name": "frustum"}, detector={"name": "ground-truth"}),
        "--output",
        run,
        "--no-progress",
    )
    assert first.returncode == 0, first.stderr
    (run / "map.pcd").write_text("a stale map of an older run")
    (run / "notes.txt").write_text("the user's own file")
    config = kitti_config(kitti, tmp_path / "second.toml", output={"flush_every": 2})
    refused = invoke("run", config, "--output", run, "--max-frames", "3", "--no-progress")
    assert_user_error(
        refused, f"output folder {run} holds another run's outputs", "map.pcd", "removed.npz", "--overwrite", "--resume"
    )
    assert summary_of(run)["frames"] == 6  # untouched

    replaced = invoke("run", config, "--output", run, "--max-frames", "3", "--overwrite", "--no-progress")
    assert replaced.returncode == 0, replaced.stderr
    assert not (run / "map.pcd").exists()  # ours, stale: removed
    assert (run / "notes.txt").read_text() == "the user's own file"  # not ours: kept
    assert sorted(read_removed(run / "removed.npz")) == [0, 1, 2]
    assert summary_of(run)["frames"] == 3


# -- 3. two runs into one folder at once ----------------------------------------------------------


def test_a_second_run_into_a_folder_in_use_exits_2_naming_the_holder(tmp_path):
    run = tmp_path / "run"
    first = start_dynfilter(
        "run",
        "examples/corridor.toml",
        "--output",
        run,
        "--no-progress",
        *lidar_only_corridor(400),
    )
    try:
        deadline = time.monotonic() + 120
        while not (run / "summary.json").is_file() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert first.poll() is None, "the first run ended before the second started"
        second = subprocess.run(
            [
                sys.executable,
                "-m",
                "dynfilter.cli",
                "run",
                "examples/corridor.toml",
                "--output",
                str(run),
                "--no-progress",
                "--max-frames",
                "3",
                "--set",
                "rerun.enabled=false",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        first.kill()
        first.wait()
    assert_user_error(second, f"output folder {run} is in use by another dynfilter run", f"pid {first.pid} on ")
    holder = json.loads((run / ".dynfilter.lock").read_text())
    assert holder["pid"] == first.pid and holder["host"] and holder["started"]


# -- 4. a backend's NaN or non-rigid pose ---------------------------------------------------------


@dataclass(frozen=True)
class _BadPoseParams:
    bad_pose: Literal["nan", "shear", "nan-map"] = option("nan", "nan, shear or nan-map")
    bad_frame: int = option(3, "the frame whose pose is bad")


class _BadPoseBackend:
    """simple-icp, whose pose for frame ``bad_frame`` is replaced by ``bad_pose``."""

    def __init__(self, params: _BadPoseParams):
        from dynfilter.config import build_provider

        self.inner = build_provider("backend", "simple-icp")
        self.bad_pose, self.bad_frame, self.frames = params.bad_pose, params.bad_frame, 0

    def register(self, points, point_times=None, motion_prior=None):
        pose = np.array(self.inner.register(points, point_times=point_times, motion_prior=motion_prior))
        self.frames += 1
        if self.frames - 1 == self.bad_frame:
            if self.bad_pose == "nan":
                pose[0, 3] = np.nan
            elif self.bad_pose == "shear":  # a scale-2.5 shear: finite, but no rigid transform
                pose[:3, :3] = pose[:3, :3] @ np.array([[2.5, 0.4, 0.0], [0.0, 2.5, 0.0], [0.0, 0.0, 2.5]])
        return pose

    def map_points(self):
        points = np.array(self.inner.map_points())
        if self.bad_pose == "nan-map" and self.frames > self.bad_frame:
            points[::50] = np.nan
        return points


class _BadPosePlugin:
    @hookimpl
    def dynfilter_providers(self):
        return [Provider("backend", "bad-pose", _BadPoseBackend, "simple-icp with one bad pose", _BadPoseParams)]


@pytest.mark.parametrize("bad_pose, expected", [("nan", "non-finite values"), ("shear", "not rigid")])
def test_a_backends_bad_pose_is_a_plugin_error_and_never_written(tmp_path, kitti, bad_pose, expected):
    manager = plugin_manager()
    manager.register(_BadPosePlugin(), name="bad-pose-test-plugin")
    config = validate_config(
        {
            "sensor": {"name": "kitti", "path": str(kitti)},
            "backend": {"name": "bad-pose", "bad_pose": bad_pose},
            "output": {"flush_every": 2},
            "rerun": {"enabled": False},
        },
        registry=Registry(manager),
    )
    run = tmp_path / "run"
    with pytest.raises(PluginError) as error:
        Pipeline(config, run).run()
    message = str(error.value)
    assert "backend 'bad-pose' (from dynfilter" in message and expected in message and "frame 3" in message
    timestamps, poses = read_trajectory(run / "trajectory.tum")  # the flush after frames 0-1 only
    assert len(poses) == 2 and np.isfinite(np.stack(poses)).all()
    points = np.asarray(o3d.io.read_point_cloud(str(run / "map.ply")).points)
    assert len(points) > 1000 and np.isfinite(points).all()
    reference = tmp_path / "reference"
    invoke(
        "run", kitti_config(kitti, tmp_path / "ref.toml"), "--output", reference, "--max-frames", "2", "--no-progress"
    )
    assert np.array_equal(points, np.asarray(o3d.io.read_point_cloud(str(reference / "map.ply")).points))
    summary = summary_of(run)
    assert summary["status"] == "interrupted" and expected in summary["interrupted"]


def test_a_backends_non_finite_map_is_a_plugin_error_and_never_written(tmp_path, kitti):
    manager = plugin_manager()
    manager.register(_BadPosePlugin(), name="bad-pose-test-plugin")
    config = validate_config(
        {
            "sensor": {"name": "kitti", "path": str(kitti)},
            "backend": {"name": "bad-pose", "bad_pose": "nan-map", "bad_frame": 1},
            "output": {"flush_every": 2},
            "rerun": {"enabled": False},
        },
        registry=Registry(manager),
    )
    run = tmp_path / "run"
    with pytest.raises(
        PluginError,
        match=r"backend 'bad-pose' \(from dynfilter .*\) returned a map with \d+ "
        r"non-finite points",
    ):
        Pipeline(config, run).run()
    assert not (run / "map.ply").exists() and not (run / "trajectory.tum").exists()  # the first flush's map was bad
    assert summary_of(run)["status"] == "interrupted"


# -- 5. nothing readable; too much skipped --------------------------------------------------------


def test_a_run_where_no_frame_could_be_read_exits_2_naming_the_input(tmp_path, kitti):
    for scan in (kitti / "velodyne").iterdir():
        scan.write_bytes(b"")
    result = invoke(
        "run", kitti_config(kitti, tmp_path / "pipeline.toml"), "--output", tmp_path / "run", "--no-progress"
    )
    assert_user_error(
        result, f"no frame could be read from sensor 'kitti' at {kitti}", "6 frames skipped", "empty scan"
    )
    assert summary_of(tmp_path / "run")["status"] == "interrupted"


def test_skipping_more_than_max_skipped_share_exits_3(tmp_path, kitti):
    for index in (1, 2, 4, 5):
        (kitti / "velodyne" / f"{index:06d}.bin").write_bytes(b"")
    config = kitti_config(kitti, tmp_path / "pipeline.toml")
    result = invoke("run", config, "--output", tmp_path / "run", "--no-progress")
    assert result.returncode == 3, result.stderr
    assert "4 of 6 frames skipped, more than [pipeline] max_skipped_share = 0.5" in result.stderr
    summary = summary_of(tmp_path / "run")
    assert summary["complete"] and summary["too_many_skipped"] and summary["skipped_share"] == pytest.approx(4 / 6)
    tolerant = invoke(
        "run", config, "--output", tmp_path / "run2", "--no-progress", "--set", "pipeline.max_skipped_share=0.7"
    )
    assert tolerant.returncode == 0, tolerant.stderr


# -- 7. symbolic links planted in the output folder -----------------------------------------------


def test_a_write_test_symlink_is_never_followed(tmp_path, kitti):
    victim = tmp_path / "precious.txt"
    victim.write_text("do not truncate me")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".write-test").symlink_to(victim)
    result = invoke("run", kitti_config(kitti, tmp_path / "pipeline.toml"), "--output", run, "--no-progress")
    assert result.returncode == 0, result.stderr
    assert victim.read_text() == "do not truncate me"
    assert (run / ".write-test").is_symlink()  # not ours: left as it was


def test_an_output_name_that_is_a_symlink_is_refused_and_never_written_through(tmp_path, kitti):
    victim = tmp_path / "precious.json"
    victim.write_text('{"mine": true}')
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").symlink_to(victim)
    result = invoke("run", kitti_config(kitti, tmp_path / "pipeline.toml"), "--output", run, "--no-progress")
    assert_user_error(result, "summary.json is a symbolic link", "never writes through one")
    assert victim.read_text() == '{"mine": true}'


def test_resume_never_reads_removed_npz_through_a_symlink(tmp_path, kitti):
    from test_reliability_resume import interrupted_kitti_run

    run = interrupted_kitti_run(tmp_path, kitti)
    other = tmp_path / "elsewhere.npz"
    os.replace(run / "removed.npz", other)
    (run / "removed.npz").symlink_to(other)
    result = invoke("run", "--resume", run, "--no-progress")
    assert_user_error(result, str(run / "removed.npz"), "symbolic link")
    assert other.is_file() and not other.is_symlink()
