"""Helpers shared by the reliability tests (bad input, properties, long runs).

A small KITTI-style folder of a static room seen from a LiDAR driving through it
(so ICP has something to register), the ``dynfilter`` command line as a
subprocess, and a VLP-16 loopback sender with packet loss and pauses.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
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
    walls.append(np.c_[centres[:, 0] + 0.4 * np.cos(angle), centres[:, 1] + 0.4 * np.sin(angle),
                       rng.uniform(-1, 2, per)])
    points = np.concatenate(walls)
    points[:, 0] -= position_x
    return points.astype(np.float32)


def write_kitti_folder(root: Path, count: int = 6, *, images: bool = True, depth: bool = False,
                       step: float = 0.2, seed: int = 0) -> Path:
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
    base = {"sensor": {"name": "kitti", "path": str(folder)}, "detector": {"name": "none"},
            "removal": {"name": "none"}, "backend": {"name": "simple-icp"},
            "output": {"flush_every": 2}, "rerun": {"enabled": False}}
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
    return subprocess.run([sys.executable, "-m", "dynfilter.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=kwargs.pop("cwd", REPO), env=env, timeout=timeout, **kwargs)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_until_bound(port: int, timeout: float = 60.0) -> bool:
    """Wait until someone listens on UDP ``127.0.0.1:port`` (our own bind attempt then fails)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return True
        time.sleep(0.05)
    return False


class LossyLoopbackSender(threading.Thread):
    """Streams simulated VLP-16 rotations to 127.0.0.1 with random packet loss and a pause.

    ``seconds`` of LiDAR time at 600 rpm (10 scans/s), sent at ``speed`` x real time;
    ``loss`` of the packets are dropped at random; from ``pause_after`` seconds on the
    link is silent for ``pause`` seconds (the LiDAR keeps spinning: the packets of that
    window are never sent, so the packets' own timestamps jump), then the stream goes
    on. Waits until the port is bound before sending.
    """

    def __init__(self, port: int, seconds: float, loss: float = 0.07, pause_after: float | None = None,
                 pause: float = 3.0, seed: int = 0, speed: float = 1.0):
        super().__init__(name="vlp16-loopback-sender", daemon=True)
        self.port, self.seconds, self.loss = port, seconds, loss
        self.pause_after, self.pause, self.speed = pause_after, pause, speed
        self.rng = np.random.default_rng(seed)
        self.sent = self.dropped = self.paused_packets = 0
        self.error: BaseException | None = None

    def _packets(self):
        """``(time s, payload)`` of every packet of the stream, 10 rotations at a time."""
        from dynfilter_sensors import velodyne_packets as vp

        rotations = max(1, int(round(self.seconds * 10)))
        for start in range(0, rotations, 10):
            yield from vp.simulated_packets(min(10, rotations - start), 600.0,
                                            start_time_us=1_000_000.0 + start * 100_000.0)

    def run(self) -> None:
        from dynfilter_sensors import velodyne_packets as vp

        try:
            if not wait_until_bound(self.port):
                raise RuntimeError(f"nobody listened on 127.0.0.1:{self.port}")
            packets = list(self._packets())
            first = packets[0][0]
            if self.pause_after is None:
                bursts = [packets]
            else:
                start, end = first + self.pause_after, first + self.pause_after + self.pause
                bursts = [[p for p in packets if p[0] < start], [p for p in packets if p[0] >= end]]
                self.paused_packets = len(packets) - len(bursts[0]) - len(bursts[1])
            for number, burst in enumerate(bursts):
                if not burst:
                    continue
                if number == 1:
                    time.sleep(self.pause / self.speed if self.speed > 0 else self.pause)
                keep = self.rng.random(len(burst)) >= self.loss
                keep[0] = True
                self.dropped += int((~keep).sum())
                self.sent += vp.send_packets([p for p, k in zip(burst, keep) if k], self.port, speed=self.speed)
        except BaseException as error:  # reported by the test
            self.error = error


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
