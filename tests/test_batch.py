"""dynfilter batch on a real local Ray (2 CPUs, one for the module): six short simulated recordings,
one corrupt; outputs as ``dynfilter run``'s; a second invocation that does no work; a worker killed
with SIGKILL mid-run, retried and resumed; two batches on one folder; the planning rules."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from reliability_helpers import REPO, dynfilter, invoke

from dynfilter.batch import BatchSettings, run_batch
from dynfilter.batch.plan import expand_inputs, plan_batch, task_resources, unique_names
from dynfilter.errors import ConfigError, InputError, UserError
from dynfilter.outputs import read_removed
from dynfilter.run_folder import LOCK_FILE, RunFolder

ray = pytest.importorskip("ray")

FRAMES = 12


def _load_bench():
    spec = importlib.util.spec_from_file_location("dynfilter_bench_batch", REPO / "examples" / "bench_batch.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("dynfilter_bench_batch", module)
    spec.loader.exec_module(module)
    return module


bench = _load_bench()


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Path:
    """Five simulated-world recordings (seeds 0-4, 12 frames) and one corrupt, plus the pipeline."""
    root = tmp_path_factory.mktemp("batch")
    for seed in range(5):
        bench.write_simulated_recording(root / "recordings" / f"world-{seed}", FRAMES, seed)
    bench.write_corrupt_recording(root / "recordings" / "corrupt")
    bench.write_pipeline(root / "pipeline.toml", flush_every=2)
    return root


def _settings(root: Path, out: Path, **changes) -> BatchSettings:
    return BatchSettings(
        config=root / "pipeline.toml",
        inputs=(str(root / "recordings" / "*"),),
        output_dir=out,
        progress=False,
        **changes,
    )


def _outputs(folder: Path) -> tuple[dict, bytes, bytes]:
    return (
        read_removed(folder / "removed.npz"),
        (folder / "trajectory.tum").read_bytes(),
        (folder / "map.ply").read_bytes(),
    )


def _assert_same_outputs(folder: Path, reference: Path) -> None:
    removed, trajectory, point_map = _outputs(folder)
    removed_ref, trajectory_ref, point_map_ref = _outputs(reference)
    assert sorted(removed) == sorted(removed_ref) == list(range(len(removed_ref)))
    assert all(np.array_equal(removed[k], removed_ref[k]) for k in removed)
    assert trajectory == trajectory_ref, f"{folder.name}: trajectory.tum differs from dynfilter run's"
    assert point_map == point_map_ref, f"{folder.name}: map.ply differs from dynfilter run's"


def test_batch_of_six_with_a_corrupt_one_then_a_second_invocation_does_no_work(local_ray, recordings, tmp_path):
    out = tmp_path / "out"
    results = run_batch(_settings(recordings, out))

    rows = {row["name"]: row for row in results["recordings"]}
    assert sorted(rows) == ["corrupt", *(f"world-{s}" for s in range(5))]
    assert results["batch"]["complete"] == 5 and results["batch"]["failed"] == 1
    failed = rows["corrupt"]
    assert failed["status"] == "failed" and failed["error_kind"] == "input"
    assert "truncated scan" in failed["error"] and "corrupt" in failed["error"]
    on_disk = json.loads((out / "batch.json").read_text())
    assert on_disk["recordings"][0]["name"] == "corrupt" and on_disk["recordings"][0]["error"] == failed["error"]
    csv_lines = (out / "batch.csv").read_text().splitlines()
    assert len(csv_lines) == 7 and "metrics.trajectory.ate_rmse_m" in csv_lines[0].split(",")
    assert (out / "batch.png").stat().st_size > 10_000

    for seed in range(5):
        row = rows[f"world-{seed}"]
        assert row["status"] == "complete" and row["frames"] == FRAMES and not row["reused"]
        assert set(row["ms_per_frame"]) >= {"read", "register"} and row["ms_per_frame_total"] > 0
        # Ground-truth poses in poses.txt: the trajectory is scored, and KISS-ICP tracks this world.
        assert row["metrics"]["trajectory"]["ate_rmse_m"] < 0.2
        reference = tmp_path / "reference" / f"world-{seed}"
        recording = recordings / "recordings" / f"world-{seed}"
        ran = invoke(
            "run", recordings / "pipeline.toml", "--set", "sensor.name='kitti'", "--set",
            f"sensor.path='{recording}'", "--output", reference, "--no-progress",
        )  # fmt: skip
        assert ran.returncode == 0, ran.stderr
        _assert_same_outputs(out / f"world-{seed}", reference)

    stamps = {p: p.stat().st_mtime_ns for p in out.glob("world-*/*") if p.is_file()}
    again = run_batch(_settings(recordings, out))
    rows = {row["name"]: row for row in again["recordings"]}
    assert all(rows[f"world-{s}"]["reused"] and rows[f"world-{s}"]["status"] == "complete" for s in range(5))
    assert again["batch"]["reused"] == 5 and again["batch"]["frames"] == 5 * FRAMES
    assert rows["corrupt"]["status"] == "failed"  # tried again: a failure is never taken as done
    assert {p: p.stat().st_mtime_ns for p in out.glob("world-*/*") if p.is_file()} == stamps


def _batch_with_its_worker_killed(settings: BatchSettings, folder: Path, after_frames: int = 6) -> dict:
    """Run the batch in a thread; SIGKILL the worker running ``folder`` once it flushed ``after_frames``."""
    box: dict = {}
    runner = threading.Thread(target=lambda: box.setdefault("results", run_batch(settings)))
    runner.start()
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        try:
            if json.loads((folder / "summary.json").read_text()).get("frames", 0) >= after_frames:
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    else:
        pytest.fail(f"the run never flushed {after_frames} frames")
    holder = json.loads((folder / LOCK_FILE).read_text())  # the worker holds the run's lock
    assert holder["pid"] != os.getpid()
    os.kill(holder["pid"], signal.SIGKILL)
    runner.join(timeout=120)
    assert not runner.is_alive()
    return box["results"]


@pytest.fixture(scope="module")
def long_recording(tmp_path_factory) -> Path:
    return bench.write_simulated_recording(tmp_path_factory.mktemp("long") / "world-long", 60, 11)


def test_worker_killed_mid_run_is_retried_and_the_recording_resumes(local_ray, recordings, long_recording, tmp_path):
    out = tmp_path / "out"
    settings = BatchSettings(
        config=recordings / "pipeline.toml", inputs=(str(long_recording),), output_dir=out, progress=False, retries=2
    )
    results = _batch_with_its_worker_killed(settings, out / "world-long")
    (row,) = results["recordings"]
    assert row["status"] == "complete", row["error"]
    assert row["frames"] == 60 and row["resumed_frames"] >= 6  # resumed from the killed run's flush
    reference = tmp_path / "reference"
    ran = invoke(
        "run", recordings / "pipeline.toml", "--set", "sensor.name='kitti'", "--set",
        f"sensor.path='{long_recording}'", "--output", reference, "--no-progress",
    )  # fmt: skip
    assert ran.returncode == 0, ran.stderr
    _assert_same_outputs(out / "world-long", reference)


def test_a_worker_killed_more_often_than_retries_is_a_failed_recording(local_ray, recordings, long_recording, tmp_path):
    out = tmp_path / "out"
    settings = BatchSettings(
        config=recordings / "pipeline.toml", inputs=(str(long_recording),), output_dir=out, progress=False, retries=0
    )
    (row,) = _batch_with_its_worker_killed(settings, out / "world-long")["recordings"]
    assert row["status"] == "failed" and row["error_kind"] == "worker"
    assert row["error"].startswith("WorkerCrashedError after 1 attempt:"), row["error"]
    assert json.loads((out / "batch.json").read_text())["batch"]["failed"] == 1


def test_a_second_batch_on_the_same_folder_is_refused_naming_the_first(recordings, tmp_path):
    out = tmp_path / "out"
    first = RunFolder(out)  # what a running batch holds on OUT
    first.acquire(resume=True)
    try:
        result = dynfilter(
            "batch", recordings / "pipeline.toml", recordings / "recordings" / "world-0", "--output", out
        )
    finally:
        first.release()
    assert result.returncode == 2, result.stderr
    assert f"in use by another dynfilter run (pid {os.getpid()}" in result.stderr
    assert not (out / "world-0").exists()


def test_config_errors_stop_the_batch_before_any_work(recordings, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(recordings.joinpath("pipeline.toml").read_text() + "\n[pipeline]\noverlapp = true\n")
    with pytest.raises(ConfigError, match="overlapp"):
        plan_batch(bad, [str(recordings / "recordings" / "*")])
    readme = tmp_path / "README.txt"
    readme.write_text("not a recording")
    with pytest.raises(InputError, match=r"1 of 2 INPUTs are not recordings; nothing was run:\n.*README.txt"):
        plan_batch(recordings / "pipeline.toml", [recordings / "recordings" / "world-0", readme])
    with pytest.raises(InputError, match="matches no file"):
        expand_inputs([str(tmp_path / "nothing-*")])
    with pytest.raises(UserError, match="no such file"):
        expand_inputs([tmp_path / "missing.bag"])


def test_names_are_the_recordings_made_unique_the_same_way_every_time(tmp_path):
    for folder in ("day1/run", "day2/run", "x/day1/run"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "day1" / "hall.bag").write_bytes(b"")
    paths = expand_inputs([str(tmp_path / "**" / "run"), str(tmp_path / "day1" / "*.bag"), tmp_path / "day1" / "run"])
    assert [p.relative_to(tmp_path).as_posix() for p in paths] == [
        "day1/hall.bag",
        "day1/run",
        "day2/run",
        "x/day1/run",
    ]
    assert unique_names(paths) == ["hall", "day1-run", "day2-run", "day1-run-2"]


def test_resources_declared_from_the_config():
    lidar_only = {"detector": {"name": "none"}, "backend": {"name": "simple-icp"}}
    assert task_resources(lidar_only) == (1.0, 800)
    yolo = {"detector": {"name": "yolo", "intra_op_threads": 0}, "backend": {"name": "kiss-icp"}}
    assert task_resources(yolo) == (2.0, 1800)
    threaded = {
        "detector": {"name": "yolo", "intra_op_threads": 3},
        "backend": {"name": "small-gicp", "num_threads": 2},
    }
    assert task_resources(threaded) == (5.0, 1800)
    assert task_resources(threaded, cluster_cpus=2) == (2.0, 1800)  # never more than the cluster has


def test_automatic_thread_counts_are_pinned_to_what_the_task_declares(recordings, tmp_path):
    pipeline = tmp_path / "yolo.toml"
    pipeline.write_text('[detector]\nname = "yolo"\n\n[backend]\nname = "kiss-icp"\n\n[rerun]\nenabled = false\n')
    (recording,) = plan_batch(pipeline, [recordings / "recordings" / "world-0"])
    assert recording.table["detector"]["intra_op_threads"] == 1  # 0 (automatic) would take every core of the node
    assert (recording.num_cpus, recording.memory_mb) == (2.0, 1800)
    assert recording.table["sensor"] == {"name": "kitti", "path": str(recordings / "recordings" / "world-0")}


def test_ctrl_c_on_the_driver_records_the_stopped_runs_and_the_next_batch_resumes_them(recordings, tmp_path):
    # Before, an interrupted batch wrote no batch.json at all (the write came after the cancel, which the
    # KeyboardInterrupt skipped), and a second Ctrl-C during the cancel's wait cut that short too.
    from reliability_helpers import flushed_poses, signal_when_ready, start_dynfilter

    inputs = tmp_path / "recordings"
    for seed in (0, 1):
        bench.write_simulated_recording(inputs / f"world-{seed}", 150, seed)
    out = tmp_path / "out"
    arguments = [
        "batch",
        recordings / "pipeline.toml",
        inputs / "*",
        "--output",
        out,
        "--no-progress",
        "--workers",
        "2",
    ]
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    process = start_dynfilter(*arguments, env=env, stderr=subprocess.PIPE, text=True)
    ready = lambda: all(flushed_poses(out / f"world-{seed}") >= 4 for seed in (0, 1))  # noqa: E731
    stderr = signal_when_ready(process, ready, count=5, gap=0.01)  # the later ones land in the cancel's wait
    assert process.returncode == 130 and "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1] == (
        f"interrupted while running the recordings; batch.json in {out.absolute()} records how each one stopped, "
        "and running the batch again resumes them"
    )
    results = json.loads((out / "batch.json").read_text())
    rows = {row["name"]: row for row in results["recordings"]}
    assert sorted(rows) == ["world-0", "world-1"] and (out / "batch.png").is_file()
    for name, row in rows.items():
        summary = json.loads((out / name / "summary.json").read_text())
        assert summary["status"] == "interrupted" and row["error_kind"] == "interrupted"
        assert row["frames"] == summary["frames"] < 150
    again = dynfilter(*arguments, env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    rows = json.loads((out / "batch.json").read_text())["recordings"]
    assert [(row["status"], row["frames"]) for row in rows] == [("complete", 150)] * 2
    assert all(row["resumed_frames"] > 0 for row in rows)
