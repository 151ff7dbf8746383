"""The VLP-16 relay on the loopback: a simulated LiDAR in, filtered packets out, added latency measured.

A sender thread plays a simulated VLP-16 (a room with a person standing in it, 600 rpm =
10 scans/s) to the relay's port in real time, with optional packet loss and a restart of
the sender (its packet clock starts again, as a power-cycled LiDAR's does); a catcher
thread listens where a Velodyne driver would and keeps every packet that comes out. The
relay is ``dynfilter relay``'s run (:func:`dynfilter.relay.relay_command`), the same code.

The benchmark (``DYNFILTER_MODEL_DIR=/work/shared/models python examples/bench_relay.py``) runs
the relay with YOLO on, then with no detector (what YOLO adds): the LiDAR is live, and each
scan gets a camera image so the ``yolo`` detector runs on every scan
(``vlp16-with-image``: the vlp16 sensor's frames plus a fixed photo of people from
``/work/shared/data/coco_person``; frustum removal then zeroes the points in the
detections' frusta). What is measured: per packet, arrival -> re-emission (``all``), and
per scan, the arrival of its last packet -> the emission of its last (``processing``: the
pipeline's added latency: decode, YOLO, removal, sending; the relay sends before the
registration). The image is not the room the LiDAR sees, so which points go is not the
point here; the tests check that.
Figures go to ``bench_results/relay.json`` with the machine's load (``uptime``).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_io import write_summary  # noqa: E402  (examples/ is not a package)
from long_run import wait_until_bound  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench_results" / "relay.json"
#: Where the simulated person stands in the room (x, y, radius, m): a pillar from floor to 1.7 m.
PERSON = (2.0, -1.5, 0.25)
POSITION_PACKET_SIZE = 512


def free_udp_port() -> int:
    return free_udp_ports(1)[0]


def free_udp_ports(count: int) -> list[int]:
    """``count`` distinct free loopback UDP ports (held open together while picked: one at a time,
    the OS may hand out the same port twice)."""
    probes = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    try:
        for probe in probes:
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


def person_room_packets(rotations: int, start_time_us: float = 1_000_000.0) -> list[tuple[float, bytes]]:
    """``(time s, payload)`` of ``rotations`` VLP-16 rotations of the room with the person in it."""
    from dynfilter_sensors import velodyne_packets as vp

    pillars = ((2.5, 1.5, 0.3), (-3.0, -2.0, 0.4))

    def ranges(origins, directions):
        room = vp.room_ranges(origins, directions, pillars=pillars + (PERSON,))
        # The person is 1.7 m tall (the sensor at 0.8 m): above that, the beam goes on to the room.
        beyond = vp.room_ranges(origins, directions, pillars=pillars)
        heights = origins[:, 2] + room * directions[:, 2]
        hits_person = np.hypot(*(origins[:, :2] + room[:, None] * directions[:, :2] - PERSON[:2]).T) < PERSON[2] + 1e-3
        return np.where(hits_person & (heights > 0.9), beyond, room)

    firings = int(round(360.0 / (600.0 * 360.0 / 60e6 * vp.FIRING_PERIOD_US))) * rotations
    return vp.encode_packets(vp.simulate_rotation(0.0, 600.0, firings, ranges_of=ranges), start_time_us)


def position_packet(number: int) -> bytes:
    """A 512-byte position packet (the VLP-16 sends one a second on port 8308): a counter as its payload."""
    return number.to_bytes(4, "little") + bytes(range(256)) + bytes(POSITION_PACKET_SIZE - 260)


class LoopbackSender(threading.Thread):
    """Plays ``bursts`` of ``(time s, payload)`` packets to 127.0.0.1:``port`` in real time.

    Packets are dropped at random (``loss``); between bursts the sender is silent for
    ``pause`` seconds and sends from a new socket (a restarted LiDAR). One position
    packet a second goes to ``position_port`` (when given).
    """

    def __init__(self, port, bursts, *, loss=0.0, pause=0.5, seed=0, position_port=None):
        super().__init__(name="relay-loopback-sender", daemon=True)
        self.port, self.bursts, self.loss, self.pause = port, bursts, loss, pause
        self.position_port = position_port
        self.rng = np.random.default_rng(seed)
        self.sent: list[bytes] = []
        self.position_sent: list[bytes] = []
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            if not wait_until_bound(self.port):
                raise RuntimeError(f"nobody listened on 127.0.0.1:{self.port}")
            for number, burst in enumerate(self.bursts):
                if number:
                    time.sleep(self.pause)
                self._send(burst)
        except BaseException as error:  # reported by the caller
            self.error = error

    def _send(self, burst) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            start, first = time.monotonic(), burst[0][0]
            next_position = 0.0
            for stamp, payload in burst:
                delay = (stamp - first) - (time.monotonic() - start)
                if delay > 0:
                    time.sleep(delay)
                if self.position_port and stamp - first >= next_position:
                    packet = position_packet(len(self.position_sent))
                    sender.sendto(packet, ("127.0.0.1", self.position_port))
                    self.position_sent.append(packet)
                    next_position += 1.0
                if self.rng.random() < self.loss:
                    continue
                sender.sendto(payload, ("127.0.0.1", self.port))
                self.sent.append(payload)


class PacketCatcher(threading.Thread):
    """What a Velodyne driver on 127.0.0.1:``port`` would get: every packet, with its arrival time."""

    def __init__(self, port: int):
        super().__init__(name="relay-catcher", daemon=True)
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.socket.bind(("127.0.0.1", port))
        self.socket.settimeout(0.1)
        self.packets: list[tuple[float, bytes]] = []
        self._stopping = threading.Event()

    def run(self) -> None:
        while not self._stopping.is_set():
            try:
                payload, _ = self.socket.recvfrom(2048)
            except TimeoutError:
                continue
            self.packets.append((time.time(), payload))

    def stop(self) -> list[tuple[float, bytes]]:
        time.sleep(0.2)  # the last packets are on their way
        self._stopping.set()
        self.join(timeout=2.0)
        self.socket.close()
        return self.packets


def relay_config(port: int, out_port: int, position_port: int, position_out_port: int, **tables) -> dict:
    """A pipeline config of the live vlp16 on the loopback with the relay's ports; ``tables`` add or replace tables."""
    config = {
        "sensor": {"name": "vlp16", "address": "127.0.0.1", "port": port, "start_timeout": 30.0, "idle_timeout": 1.0},
        "backend": {"name": "kiss-icp"},
        "relay": {
            "address": "127.0.0.1",
            "port": out_port,
            "position_port": position_port,
            "position_out_port": position_out_port,
        },
        "output": {"overview": False},
    }
    config.update(tables)
    return config


# -- the benchmark: YOLO on every scan ------------------------------------------------------------


def _image_plugin(image_path: Path):
    """A plugin with sensor ``vlp16-with-image``: the vlp16 sensor's frames, each with ``image_path`` as its camera."""
    from PIL import Image

    from dynfilter import hookimpl
    from dynfilter.plugins import load_registry
    from dynfilter.providers import Provider
    from dynfilter.types import CameraIntrinsics, CameraView

    vlp16 = load_registry().get("sensor", "vlp16").provider
    image = np.asarray(Image.open(image_path).convert("RGB"))
    height, width = image.shape[:2]
    intrinsics = CameraIntrinsics.from_fov(width, height, 70.0)
    # Camera looking along the LiDAR's x axis (optical z forward, x right, y down).
    T_camera_lidar = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)

    class WithImage:
        def __init__(self, params):  # the vlp16 provider's own params
            self.lidar = vlp16.factory(params)
            self.platform = self.lidar.platform

        def frames(self):
            for frame in self.lidar.frames():
                frame.cameras = [CameraView("front", image, intrinsics, T_camera_lidar, frame.timestamp)]
                yield frame

        def close(self):
            self.lidar.close()

    class _Plugin:
        @hookimpl
        def dynfilter_providers(self):
            return [Provider("sensor", "vlp16-with-image", WithImage, "bench only: vlp16 + a photo", vlp16.params)]

    return _Plugin()


def run_once(seconds: float, image_path: Path, work: Path, detector: str) -> dict:
    """One relay run of ``seconds`` of LiDAR with ``detector`` (``yolo`` + frustum removal, or ``none``)."""
    from dynfilter.config import validate_config
    from dynfilter.plugins import Registry, plugin_manager
    from dynfilter.relay import relay_command

    manager = plugin_manager()
    manager.register(_image_plugin(image_path), name="bench-relay-image")
    registry = Registry(manager)
    port, out_port, position_port, position_out_port = free_udp_ports(4)
    config = relay_config(port, out_port, position_port, position_out_port)
    config["sensor"]["name"] = "vlp16-with-image"
    config["detector"] = {"name": detector}
    config["removal"] = {"name": "frustum" if detector != "none" else "none"}
    config["rerun"] = {"enabled": False}
    validated = validate_config(config, registry=registry)
    catcher = PacketCatcher(out_port)
    catcher.start()
    sender = LoopbackSender(port, [person_room_packets(int(round(seconds * 10)))], position_port=position_port)
    sender.start()
    summary = relay_command(validated, [], work / f"run-{detector}", None, True, False)
    sender.join(timeout=60)
    caught = catcher.stop()
    return {
        "detector": detector,
        "removal": config["removal"]["name"],
        "scans": summary["frames"],
        "packets_sent": len(sender.sent),
        "packets_caught": len(caught),
        "points_removed": summary["points_removed"],
        "timings_ms": summary["timings_ms"],
        "latency": summary["relay"]["latency"],
        "uptime_after": _uptime(),
    }


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def bench(seconds: float, image_path: Path, work: Path) -> dict:
    uptime_before = _uptime()
    runs = [run_once(seconds, image_path, work, detector) for detector in ("yolo", "none")]
    return {
        "what": "dynfilter relay on the loopback: simulated VLP-16 at 10 Hz (600 rpm) in, filtered packets out; "
        "every scan carries a photo (yolo: YOLOX-Nano on it, frustum removal; none: no detector), kiss-icp",
        "image": str(image_path),
        "seconds": seconds,
        "uptime_before": uptime_before,
        "cpus": os.cpu_count(),
        "runs": runs,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--image", type=Path, default=None, help="the photo (default: the first in coco_person)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench-relay"))
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    image = args.image
    if image is None:
        folder = Path("/work/shared/data/coco_person")
        image = sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[0]
    args.work.mkdir(parents=True, exist_ok=True)
    result = bench(args.seconds, image, args.work)
    write_summary(args.out, result)
    json.dump(result, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
