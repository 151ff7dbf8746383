"""Helpers shared by the reliability tests (bad input, properties, long runs).

A small KITTI-style folder of a static room seen from a LiDAR driving through it
(so ICP has something to register), the ``dynfilter`` command line in a
subprocess or in this process, and (from ``examples/long_run.py``) the VLP-16
loopback sender with packet loss and pauses.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from dynfilter.geometry import make_transform

REPO = Path(__file__).resolve().parents[1]

#: velo -> rectified cam0 of the synthetic folders (x-fwd/y-left/z-up -> x-right/y-down/z-fwd).
TR = make_transform(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), [0.0, -0.1, -0.2])
#: The rectified camera 2 of a 320 x 240 image.
P2 = np.array([[250.0, 0.0, 160.0, 0.0], [0.0, 250.0, 120.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
IMAGE_SIZE = (320, 240)  # width, height


def row(matrix) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(matrix).ravel())


def room_scan(position_x: float, rng: np.random.Generator, count: int = 3000) -> np.ndarray:
    """Points (LiDAR frame) of a 30 x 8 x 3 m box room with two pillars, LiDAR at ``(x, 0, 0)``."""
    walls = []
    per = count // 5
    x = rng.uniform(-10, 20, per)
    walls.append(np.c_[x, np.full(per, 4.0), rng.uniform(-1, 2, per)])
    walls.append(np.c_[x[::-1], np.full(per, -4.0), rng.uniform(-1, 2, per)])
    walls.append(np.c_[np.full(per, 20.0), rng.uniform(-4, 4, per), rng.uniform(-1, 2, per)])
    walls.append(np.c_[rng.uniform(-10, 20, per), rng.uniform(-4, 4, per), np.full(per, -1.0)])
    angle = rng.uniform(0, 2 * np.pi, per)
    centres = np.array([[5.0, 1.5], [12.0, -2.0]])[rng.integers(0, 2, per)]
    walls.append(
        np.c_[centres[:, 0] + 0.4 * np.cos(angle), centres[:, 1] + 0.4 * np.sin(angle), rng.uniform(-1, 2, per)]
    )
    points = np.concatenate(walls)
    points[:, 0] -= position_x
    return points.astype(np.float32)


def write_kitti_folder(
    root: Path, count: int = 6, *, images: bool = True, depth: bool = False, step: float = 0.2, seed: int = 0
) -> Path:
    """A KITTI odometry-style folder: ``velodyne/``, ``image_2/`` (+ ``depth_2/``), ``calib.txt``, ``times.txt``."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    (root / "velodyne").mkdir(parents=True)
    width, height = IMAGE_SIZE
    for index in range(count):
        points = room_scan(step * index, rng)
        np.c_[points, rng.uniform(0, 1, len(points))].astype(np.float32).tofile(root / "velodyne" / f"{index:06d}.bin")
        if images:
            (root / "image_2").mkdir(exist_ok=True)
            image = np.full((height, width, 3), (20 * index % 255, 90, 160), dtype=np.uint8)
            cv2.imwrite(str(root / "image_2" / f"{index:06d}.png"), image)
        if depth:
            (root / "depth_2").mkdir(exist_ok=True)
            cv2.imwrite(str(root / "depth_2" / f"{index:06d}.png"), np.full((height, width), 4000, dtype=np.uint16))
    (root / "calib.txt").write_text("".join(f"P{i}: {row(P2)}\n" for i in range(4)) + f"Tr: {row(TR[:3])}\n")
    (root / "times.txt").write_text("".join(f"{0.1 * k:.6f}\n" for k in range(count)))
    return root


def kitti_config(folder: Path, path: Path, **tables) -> Path:
    """A pipeline.toml for the ``kitti`` sensor on ``folder`` (plain TOML tables from ``tables``)."""
    base = {
        "sensor": {"name": "kitti", "path": str(folder)},
        "detector": {"name": "none"},
        "removal": {"name": "none"},
        "backend": {"name": "simple-icp"},
        "output": {"flush_every": 2},
        "rerun": {"enabled": False},
    }
    for table, values in tables.items():
        base[table] = {**base.get(table, {}), **values}
    lines = []
    for table, values in base.items():
        lines.append(f"[{table}]")
        lines += [f"{key} = {_toml(value)}" for key, value in values.items()]
        lines.append("")
    Path(path).write_text("\n".join(lines), encoding="utf-8")
    return Path(path)


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def dynfilter(*args, env=None, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    """``python -m dynfilter.cli ARGS`` in the repository; never raises on a non-zero exit."""
    return subprocess.run(
        [sys.executable, "-m", "dynfilter.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=kwargs.pop("cwd", REPO),
        env=env,
        timeout=timeout,
        **kwargs,
    )


def start_dynfilter(*args, **kwargs) -> subprocess.Popen:
    """``python -m dynfilter.cli ARGS`` started in the repository (to signal or race it); output discarded
    unless ``stdout``/``stderr`` are given."""
    kwargs.setdefault("stdout", subprocess.DEVNULL)
    kwargs.setdefault("stderr", subprocess.DEVNULL)
    return subprocess.Popen([sys.executable, "-m", "dynfilter.cli", *map(str, args)], cwd=REPO, **kwargs)


def flushed_poses(run: Path) -> int:
    """The poses in a run folder's ``trajectory.tum`` (0 before its first flush)."""
    trajectory = Path(run) / "trajectory.tum"
    return len(trajectory.read_text().splitlines()) if trajectory.is_file() else 0


def signal_when_ready(
    process: subprocess.Popen,
    ready,
    signum: int = signal.SIGINT,
    *,
    count: int = 1,
    gap: float = 0.003,
    timeout: float = 180,
) -> str:
    """Once ``ready()`` holds (the process still running), send it ``count`` signals ``gap`` s apart;
    its stderr once it has ended (it is killed if it outlives the test)."""
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert process.poll() is None, f"it ended (exit {process.returncode}) before it was ready to signal"
            assert time.monotonic() < deadline, "it did not get far enough in time"
            time.sleep(0.01)
        for _ in range(count):
            process.send_signal(signum)
            time.sleep(gap)
        _, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    return stderr


def load_long_run():
    """``examples/long_run.py`` as a module (the long runs' code, run CI-sized by the tests)."""
    import importlib.util

    if "dynfilter_long_run" in sys.modules:
        return sys.modules["dynfilter_long_run"]
    spec = importlib.util.spec_from_file_location("dynfilter_long_run", REPO / "examples" / "long_run.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["dynfilter_long_run"] = module
    spec.loader.exec_module(module)
    return module


_long_run = load_long_run()
free_udp_port = _long_run.free_udp_port
wait_until_bound = _long_run.wait_until_bound
LossyLoopbackSender = _long_run.LossyLoopbackSender


class Invocation:
    """What a command-line run gave: ``returncode``, ``stdout``, ``stderr``."""

    def __init__(self, returncode: int, stdout: str, stderr: str):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def invoke(*args) -> Invocation:
    """``dynfilter ARGS`` in this process (the real click group and its error handling).

    Much faster than a subprocess (no second start-up of open3d, onnxruntime and the plugins);
    tests that need the interpreter's own exit (tracebacks, signals) use :func:`dynfilter`.
    Log records go to pytest's caplog, not to ``stderr``.
    """
    from click.testing import CliRunner

    from dynfilter.cli import main

    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        import traceback

        stack = "".join(traceback.format_exception(result.exception))
        return Invocation(1, result.stdout, result.stderr + stack)
    return Invocation(result.exit_code, result.stdout, result.stderr)


def lidar_only_corridor(frames: int, *, flush_every: int | None = None) -> list[str]:
    """``--set`` arguments that make ``examples/corridor.toml`` a LiDAR-only run of ``frames``
    frames (no images, detector, removal or rerun): quick frames for the tests that race, kill or
    signal a run; ``flush_every`` makes it flush that often."""
    tables = {
        "sensor.preset": "continuous",
        "sensor.frames": frames,
        "sensor.render_images": "false",
        "removal.name": "none",
        "detector.name": "none",
        "rerun.enabled": "false",
    }
    if flush_every is not None:
        tables["output.flush_every"] = flush_every
    return [argument for key, value in tables.items() for argument in ("--set", f"{key}={value}")]
