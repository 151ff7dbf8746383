"""Issue 15, items 10-16: interruption (SIGKILL, SIGTERM, Ctrl-C) and ``--resume``.

Interrupted runs are made for real: a subprocess killed by a signal, or a KITTI run
stopped by a corrupt scan (``[pipeline] on_corrupt_frame = "error"``), whose scan is then
repaired and the run resumed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from reliability_helpers import (
    REPO,
    dynfilter,
    flushed_poses,
    invoke,
    kitti_config,
    lidar_only_corridor,
    signal_when_ready,
    start_dynfilter,
    write_kitti_folder,
)
from test_bad_input import assert_user_error, summary_of

from dynfilter.outputs import read_removed, read_trajectory


def interrupted_kitti_run(
    tmp_path: Path,
    kitti: Path,
    *args,
    cwd: Path | None = None,
    config_name: str = "pipeline.toml",
    bad: int = 3,
    **tables,
) -> Path:
    """A KITTI run stopped by a corrupt scan at frame ``bad`` (outputs for the frames before), scan repaired."""
    scan = kitti / "velodyne" / f"{bad:06d}.bin"
    good = scan.read_bytes()
    scan.write_bytes(good[:-6])
    config = kitti_config(
        kitti,
        (cwd or tmp_path) / config_name,
        pipeline={"on_corrupt_frame": "error"},
        output={"flush_every": 1},
        **tables,
    )
    run = tmp_path / "run"
    if cwd is None:
        result = invoke("run", config, "--output", run, "--no-progress", *args)
    else:  # every path relative: the config's to the recording, the command line's to cwd
        config.write_text(config.read_text().replace(f'"{kitti}"', f'"{os.path.relpath(kitti, cwd)}"'))
        result = dynfilter("run", config.name, "--output", os.path.relpath(run, cwd), "--no-progress", *args, cwd=cwd)
    assert result.returncode == 2 and "truncated" in result.stderr, result.stderr
    assert summary_of(run)["status"] == "interrupted" and len(read_trajectory(run / "trajectory.tum")[1]) == bad
    scan.write_bytes(good)
    return run


def _same_outputs(run: Path, reference: Path) -> None:
    a, b = read_removed(run / "removed.npz"), read_removed(reference / "removed.npz")
    assert sorted(a) == sorted(b)
    differing = [k for k in a if not np.array_equal(a[k], b[k])]
    assert not differing, f"{len(differing)} of {len(a)} frames differ in removed.npz: {differing[:10]}"
    _, poses = read_trajectory(run / "trajectory.tum")
    _, reference_poses = read_trajectory(reference / "trajectory.tum")
    assert np.array_equal(np.stack(poses), np.stack(reference_poses))


def _wait_for_flushed(run: Path, frames: int, process: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if flushed_poses(run) >= frames:
            return
        if process.poll() is not None:
            pytest.fail(f"the run ended (exit {process.returncode}) before flushing {frames} frames")
        time.sleep(0.02)
    pytest.fail(f"the run never flushed {frames} frames")


# -- 10. resume with tracking and moving clusters ------------------------------------------------

TRACKING_RUN = [
    "--set",
    "sensor.preset=walkers",
    "--set",
    "sensor.frames=120",
    "--set",
    "sensor.cameras=1",
    "--set",
    "sensor.image_width=320",
    "--set",
    "sensor.image_height=240",
    "--set",
    "removal.name=frustum",
    "--set",
    "removal.tracking.enabled=true",
    "--set",
    "removal.moving.enabled=true",
    "--set",
    "output.flush_every=5",
    "--set",
    "rerun.enabled=false",
]


@pytest.mark.slow
def test_resume_with_tracking_and_moving_clusters_is_bit_identical(tmp_path):
    run = tmp_path / "run"
    process = start_dynfilter("run", "examples/corridor.toml", "--output", run, "--no-progress", *TRACKING_RUN)
    try:
        _wait_for_flushed(run, 50, process)
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    flushed = len(read_trajectory(run / "trajectory.tum")[1])
    assert 50 <= flushed < 120
    resumed = dynfilter("run", "--resume", run, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    summary = summary_of(run)
    assert summary["complete"] and summary["frames"] == 120 and summary["resumed_frames"] == flushed
    reference = tmp_path / "reference"
    result = dynfilter("run", "examples/corridor.toml", "--output", reference, "--no-progress", *TRACKING_RUN)
    assert result.returncode == 0, result.stderr
    assert sum(len(v) for v in read_removed(reference / "removed.npz").values()) > 0
    _same_outputs(run, reference)


# -- 11. SIGTERM ----------------------------------------------------------------------------------

CORRIDOR_RUN = lidar_only_corridor(400, flush_every=2)


def _start_corridor(run: Path, settings: list[str]) -> subprocess.Popen:
    return start_dynfilter(
        "run", "examples/corridor.toml", "--output", run, "--no-progress", *settings,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_sigterm_flushes_the_outputs_and_exits_143(tmp_path):
    run = tmp_path / "run"
    process = _start_corridor(run, CORRIDOR_RUN)
    stderr = signal_when_ready(process, lambda: flushed_poses(run) >= 2, signal.SIGTERM)
    assert process.returncode == 143, stderr
    assert "Traceback" not in stderr and "terminated (SIGTERM)" in stderr
    summary = summary_of(run)
    assert summary["status"] == "interrupted" and "SIGTERM" in summary["interrupted"]
    assert 2 <= summary["frames"] < 400
    assert len(read_trajectory(run / "trajectory.tum")[1]) == summary["frames"]
    assert sorted(read_removed(run / "removed.npz")) == list(range(summary["frames"]))


@pytest.mark.parametrize(("signum", "code", "said"), [(signal.SIGINT, 130, "Ctrl-C"), (signal.SIGTERM, 143, "SIGTERM")])
def test_a_flood_of_signals_still_gives_whole_outputs_and_the_exit_code(tmp_path, signum, code, said):
    # A user hammering Ctrl-C (or a supervisor repeating SIGTERM): the first stops the run, the rest
    # land in the flush, the generator's clean-up and the exit; before, they gave tracebacks, a
    # process killed by the signal (exit -2 / -15) and a summary left "running".
    run = tmp_path / "run"
    process = _start_corridor(run, lidar_only_corridor(400, flush_every=1))
    stderr = signal_when_ready(process, lambda: flushed_poses(run) >= 2, signum, count=20)
    assert process.returncode == code, stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr
    assert "already stopping" in stderr
    summary = summary_of(run)
    assert summary["status"] == "interrupted" and said in summary["interrupted"]
    assert len(read_trajectory(run / "trajectory.tum")[1]) == summary["frames"]
    assert sorted(read_removed(run / "removed.npz")) == list(range(summary["frames"]))


def test_a_run_started_with_ctrl_c_ignored_keeps_ignoring_it(tmp_path):
    # A script's background job (or nohup) starts with SIGINT ignored: the run keeps it so, as Python
    # itself does, and goes to its end; it once installed its own handler over the ignore.
    run = tmp_path / "run"
    process = start_dynfilter(
        "run", "examples/corridor.toml", "--output", run, "--no-progress", *lidar_only_corridor(40, flush_every=2),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )  # fmt: skip
    stderr = signal_when_ready(process, lambda: flushed_poses(run) >= 2, count=3, gap=0.05)
    assert process.returncode == 0, stderr
    summary = summary_of(run)
    assert summary["status"] == "complete" and summary["frames"] == 40


# -- 12. Ctrl-C with overlap and a slow detector --------------------------------------------------

SLOW_DETECTOR = textwrap.dedent('''
    """A detector that takes an hour from its third frame on (a stuck model, a slow device)."""
    import sys
    import time

    from dynfilter import Provider, hookimpl


    class Slow:
        def __init__(self):
            self.frames = 0

        def detect(self, frame):
            self.frames += 1
            if self.frames > 3:
                time.sleep(3600)
            return []


    @hookimpl
    def dynfilter_providers():
        return [Provider("detector", "slow", Slow, "an hour per frame from the fourth on")]
''')

RUN_WITH_SLOW_DETECTOR = textwrap.dedent("""
    import sys
    import dynfilter.plugins as plugins
    plugins.CORE_PLUGIN_MODULES = (*plugins.CORE_PLUGIN_MODULES, "slow_detector")
    from dynfilter.cli import main
    sys.argv = ["dynfilter", *sys.argv[1:]]
    main()
""")


def test_ctrl_c_with_overlap_and_a_slow_detector_stops_at_once(tmp_path):
    (tmp_path / "slow_detector.py").write_text(SLOW_DETECTOR)
    (tmp_path / "run_slow.py").write_text(RUN_WITH_SLOW_DETECTOR)
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))}
    process = subprocess.Popen(
        [
            sys.executable,
            str(tmp_path / "run_slow.py"),
            "run",
            "examples/corridor.toml",
            "--output",
            str(run),
            "--no-progress",
            "--set",
            "sensor.preset=continuous",
            "--set",
            "sensor.frames=50",
            "--set",
            "detector.name=slow",
            "--set",
            "removal.name=none",
            "--set",
            "pipeline.overlap=true",
            "--set",
            "output.flush_every=1",
            "--set",
            "rerun.enabled=false",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_for_flushed(run, 2, process)
        time.sleep(0.5)  # the worker is now inside detect() of frame 3 (1 hour)
        process.send_signal(signal.SIGINT)
        # Not a timing assertion: the old run waited for the detector (an hour); this one must end.
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    summary = summary_of(run)
    assert summary["status"] == "interrupted" and summary["frames"] == 3
    assert len(read_trajectory(run / "trajectory.tum")[1]) == 3


# -- 13. Ctrl-C during start-up -------------------------------------------------------------------

CTRL_C_AT_IMPORT = textwrap.dedent('''
    """sitecustomize: a Ctrl-C (a real SIGINT to this process) as module {module!r} is first imported."""
    import os
    import signal
    import sys


    class _CtrlCAtImport:
        fired = False

        def find_spec(self, name, path=None, target=None):
            if name == {module!r} and not self.fired:
                self.fired = True
                os.kill(os.getpid(), signal.SIGINT)
            return None


    sys.meta_path.insert(0, _CtrlCAtImport())
''')


@pytest.mark.parametrize("module", ["numpy", "open3d"])
def test_ctrl_c_during_start_up_exits_130_without_a_traceback(tmp_path, module):
    (tmp_path / "sitecustomize.py").write_text(CTRL_C_AT_IMPORT.format(module=module))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))}
    result = dynfilter(
        "run",
        "examples/corridor.toml",
        "--output",
        tmp_path / "run",
        "--no-progress",
        "--set",
        "rerun.enabled=false",
        env=env,
        timeout=120,
    )
    assert result.returncode == 130, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr
    # No run had started its outputs: the last line does not claim any.
    last = result.stderr.strip().splitlines()[-1]
    assert last == "interrupted during start-up, before any frame: no run's outputs were started", last
    assert not (tmp_path / "run" / "summary.json").exists()


# -- 14. --resume and the other options -----------------------------------------------------------


def test_resume_honours_max_frames_as_a_total_and_refuses_other_options(tmp_path):
    kitti = write_kitti_folder(tmp_path / "kitti", 10)
    run = interrupted_kitti_run(tmp_path, kitti, "--max-frames", "6")
    for extra, named in (
        (["--set", "backend.voxel_size=0.5"], "--set"),
        (["--output", tmp_path / "x"], "--output"),
        ([tmp_path / "pipeline.toml"], "a config argument"),
    ):
        refused = invoke("run", "--resume", run, *extra, "--no-progress")
        assert_user_error(refused, f"--resume {run}", f"it takes no {named}")
    resumed = invoke("run", "--resume", run, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    summary = summary_of(run)
    assert summary["complete"] and summary["frames"] == 6 and summary["resumed_frames"] == 3
    assert sorted(read_removed(run / "removed.npz")) == list(range(6))


# -- 15. resume from another working directory ----------------------------------------------------


def test_resume_from_another_working_directory_with_relative_paths(tmp_path):
    here = tmp_path / "project"
    here.mkdir()
    kitti = write_kitti_folder(here / "kitti", 6)
    run = interrupted_kitti_run(tmp_path, kitti, cwd=here)
    assert 'path = "kitti"' in (here / "pipeline.toml").read_text()
    config = json.loads((run / "summary.json").read_text())["config"]
    assert Path(config["sensor"]["path"]).is_absolute()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    resumed = dynfilter("run", "--resume", run, "--no-progress", cwd=elsewhere)
    assert resumed.returncode == 0, resumed.stderr
    assert summary_of(run)["complete"] and summary_of(run)["frames"] == 6
    # A recording that is gone: the message names the run's summary.json, not "<dict>".
    second = interrupted_kitti_run(tmp_path / "b", write_kitti_folder(tmp_path / "b" / "kitti", 6))
    os.rename(tmp_path / "b" / "kitti", tmp_path / "b" / "moved")
    gone = invoke("run", "--resume", second, "--no-progress")
    assert_user_error(gone, str(second / "summary.json"), "[sensor] path", "path does not exist")
    assert "<dict>" not in gone.stderr


# -- 16. corrupt run files; a killed flush's temporary files --------------------------------------


@pytest.mark.parametrize(
    "name, expected",
    [("removed.npz", "not a readable removed.npz archive"), ("summary.json", "not a readable run summary")],
)
def test_resume_with_a_corrupt_run_file_exits_2_naming_it(tmp_path, name, expected):
    run = interrupted_kitti_run(tmp_path, write_kitti_folder(tmp_path / "kitti", 6))
    path = run / name
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    result = invoke("run", "--resume", run, "--no-progress")
    assert_user_error(result, str(path), expected)


def test_resume_removes_the_temporary_files_of_a_killed_flush(tmp_path):
    run = interrupted_kitti_run(tmp_path, write_kitti_folder(tmp_path / "kitti", 6))
    left = [run / ".map.k3j2_x9.ply", run / ".removed.a1b2c3d4.npz", run / ".trajectory.zz_9.tum"]
    for path in left:
        path.write_bytes(b"half a file")
    (run / ".hidden-user-file").write_text("not ours")
    resumed = invoke("run", "--resume", run, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert not [path.name for path in left if path.exists()]
    assert (run / ".hidden-user-file").read_text() == "not ours"
