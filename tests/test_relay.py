"""The live relay (dynfilter.relay): a simulated VLP-16 in on the loopback, filtered packets out.

The relayed packets are decoded by velodyne-decoder (software we did not write) and must
give exactly each scan's points minus the ones removed.npz lists.
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

vd = pytest.importorskip("velodyne_decoder")

from dynfilter import hookimpl  # noqa: E402
from dynfilter.config import validate_config  # noqa: E402
from dynfilter.errors import ConfigErrors, InputError, UserError  # noqa: E402
from dynfilter.outputs import read_removed  # noqa: E402
from dynfilter.plugins import Registry, plugin_manager  # noqa: E402
from dynfilter.providers import Provider, option  # noqa: E402
from dynfilter.relay import RelayObserver, relay_command, relay_loop_problem  # noqa: E402
from dynfilter.types import FrameResult, RemovalResult  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _load_bench():
    if "dynfilter_bench_relay" not in sys.modules:
        spec = importlib.util.spec_from_file_location("dynfilter_bench_relay", REPO / "examples" / "bench_relay.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["dynfilter_bench_relay"] = module
        spec.loader.exec_module(module)
    return sys.modules["dynfilter_bench_relay"]


bench = _load_bench()


@dataclass(frozen=True)
class CylinderParams:
    x: float = option(0.0, "centre x, m")
    y: float = option(0.0, "centre y, m")
    radius: float = option(0.5, "radius, m", min=0.0)


class CylinderRemoval:
    """Removes the points within ``radius`` (horizontally) of ``(x, y)``: where the simulated person stands."""

    def __init__(self, params: CylinderParams):
        self.params = params

    def remove(self, frame, detections) -> RemovalResult:
        p = self.params
        return RemovalResult.from_mask(np.hypot(frame.points[:, 0] - p.x, frame.points[:, 1] - p.y) < p.radius)


class FrameRecorder:
    """Keeps each scan's points and packet count (an observer, as a driver downstream cannot see them)."""

    def __init__(self):
        self.scans: list[tuple[int, int, np.ndarray]] = []

    @hookimpl
    def dynfilter_frame_done(self, run, result: FrameResult) -> None:
        frame = result.frame
        self.scans.append((frame.index, len(frame.source.packets), np.array(frame.points)))


class _TestPlugin:
    @hookimpl
    def dynfilter_providers(self):
        return [Provider("removal", "cylinder-test", CylinderRemoval, "test only", CylinderParams)]


def decode_scan(packets: list[bytes]) -> np.ndarray:
    """The points velodyne-decoder makes of one scan's packets (configured as the vlp16 sensor)."""
    config = vd.Config(model=vd.Model.VLP16, timestamp_first_packet=True)
    config.cut_angle, config.min_range, config.max_range = 0.0, 0.3, 100.0
    decoder = vd.StreamDecoder(config)
    clouds = [r[1] for r in (decoder.decode(0.001 * k, p, False) for k, p in enumerate(packets)) if r is not None]
    last = decoder.finish(False)
    clouds += [] if last is None else [last[1]]
    return np.concatenate(clouds)[:, :3] if clouds else np.empty((0, 3), np.float32)


def test_relay_options_are_checked_with_the_table_and_key_named():
    with pytest.raises(ConfigErrors, match=r"relay.*port"):
        validate_config({"sensor": {"name": "vlp16"}, "relay": {"port": 70000}})
    with pytest.raises(ConfigErrors, match=r"relay.*adress"):
        validate_config({"sensor": {"name": "vlp16"}, "relay": {"adress": "127.0.0.1"}})


def test_a_relay_that_would_feed_the_sensor_its_own_output_is_refused():
    relay = {"address": "127.0.0.1", "port": 2368, "position_port": 8308, "position_out_port": 8309}
    key, message = relay_loop_problem(relay, {"address": "0.0.0.0", "port": 2368})
    assert key == "port" and "come back in" in message
    assert relay_loop_problem(relay, {"address": "192.168.1.70", "port": 2368}) is None  # a NIC's, not loopback
    assert relay_loop_problem({**relay, "address": "192.168.1.70"}, {"address": "0.0.0.0", "port": 2368}) is None
    assert relay_loop_problem({**relay, "port": 2369}, {"address": "0.0.0.0", "port": 2368}) is None
    assert relay_loop_problem({**relay, "port": 2369, "position_out_port": 8308}, {"port": 2368})[0] == (
        "position_out_port"
    )
    with pytest.raises(UserError, match=r"\[relay\] port: sends data packets .* come back in"):
        RelayObserver(Path("."), {**relay, "bind_address": ""}, {"address": "0.0.0.0", "port": 2368})


@pytest.mark.parametrize(
    "relay, match",
    [
        ({"enabled": True, "port": 2368}, r"^pipeline.toml: \[relay\] port: sends data packets .* come back in"),
        ({"enabled": True, "address": "10.1"}, r"^pipeline.toml: \[relay\] address: '10.1' is not an IPv4"),
        ({"enabled": True, "bind_address": "eth0"}, r"^pipeline.toml: \[relay\] bind_address: 'eth0' is not an"),
        # the data sent into the position listener, the position packets into the sensor's data port
        (
            {"enabled": True, "port": 8308},
            r"\[relay\] port: sends data packets to 127.0.0.1:8308, \[relay\] position_port",
        ),
        ({"enabled": True, "position_out_port": 2368}, r"\[relay\] position_out_port: sends position packets .*:2368"),
    ],
)
def test_relay_addresses_and_loops_are_refused_at_validation_naming_the_file(relay, match):
    with pytest.raises(ConfigErrors, match=match):
        validate_config({"sensor": {"name": "vlp16", "port": 2368}, "relay": relay}, source="pipeline.toml")


def test_the_loop_check_reads_a_rigs_lidar_and_skips_a_disabled_relay():
    rig = {"name": "rig", "lidar": {"name": "vlp16"}}  # its port left at the VLP-16's default, 2368
    with pytest.raises(ConfigErrors, match=r"\[relay\] port: sends data packets to 127.0.0.1:2368"):
        validate_config({"sensor": rig, "relay": {"enabled": True, "port": 2368}}, source="rig.toml")
    # Off, nothing reads the table: a host name there does not stop a run that never relays.
    validate_config({"sensor": {"name": "vlp16"}, "relay": {"address": "localhost", "port": 2368}})


def test_a_relay_error_from_set_names_the_set(tmp_path):
    from dynfilter.config import load_config

    config = tmp_path / "pipeline.toml"
    config.write_text('[sensor]\nname = "vlp16"\nport = 2368\n')
    with pytest.raises(ConfigErrors, match=r"^--set relay.port=2368: \[relay\] port: sends data packets"):
        load_config(config, ["relay.enabled=true", "relay.port=2368"])


def test_a_sensor_without_packets_is_a_clear_error(tmp_path):
    from dynfilter.types import Frame

    observer = RelayObserver(
        tmp_path,
        {
            "address": "127.0.0.1",
            "port": bench.free_udp_port(),
            "position_port": 0,
            "position_out_port": 1,
            "bind_address": "",
        },
        {"port": 2368},
    )
    observer.dynfilter_run_started(None)
    frame = Frame(index=0, timestamp=0.0, points=np.zeros((3, 3), np.float32))
    with pytest.raises(InputError, match="frame 0 carries no packets.*vlp16"):
        observer.dynfilter_frame_removed(None, frame, RemovalResult.nothing())
    observer.dynfilter_run_finished(None, {}, True)


def test_relay_on_the_loopback_with_loss_and_a_restarting_sender(tmp_path):
    manager = plugin_manager()
    manager.register(_TestPlugin(), name="relay-tests")
    recorder = FrameRecorder()
    ports = bench.free_udp_ports(4)
    x, y, radius = bench.PERSON
    config = bench.relay_config(
        *ports, removal={"name": "cylinder-test", "x": x, "y": y, "radius": radius + 0.3}, rerun={"enabled": False}
    )
    validated = validate_config(config, registry=Registry(manager))
    manager.register(recorder, name="relay-test-recorder")
    catcher, position_catcher = bench.PacketCatcher(ports[1]), bench.PacketCatcher(ports[3])
    catcher.start()
    position_catcher.start()
    # 2 s, then the sender restarts (its packet clock from the start again) for 1.5 s; 3 % lost.
    bursts = [bench.person_room_packets(20), bench.person_room_packets(15)]
    sender = bench.LoopbackSender(ports[0], bursts, loss=0.03, pause=0.5, position_port=ports[2])
    sender.start()
    summary = relay_command(validated, [], tmp_path / "run", None, False, False)
    sender.join(timeout=30)
    caught = [payload for _, payload in catcher.stop()]
    positions = [payload for _, payload in position_catcher.stop()]
    assert sender.error is None

    report = summary["relay"]
    removed = read_removed(tmp_path / "run" / "removed.npz")
    scans = recorder.scans
    assert 30 <= len(scans) == summary["frames"] == report["scans"] == len(removed)
    # Every relayed packet is one the sender sent (loss, the restart's rejected packets: not relayed).
    assert len(caught) == sum(count for _, count, _ in scans) == report["data_packets_sent"]
    assert 0.93 * len(sender.sent) < len(caught) <= len(sender.sent)
    sent_headers = {payload[1200:] for payload in sender.sent}  # timestamps: unique within a burst
    assert all(payload[1200:] in sent_headers for payload in caught)
    assert {len(p) for p in caught} == {1206}
    # velodyne-decoder on the relayed packets: each scan's points minus exactly the removed ones.
    start = 0
    for index, count, points in scans:
        relayed = decode_scan(caught[start : start + count])
        start += count
        kept = np.setdiff1d(np.arange(len(points)), removed[index])
        assert len(relayed) == len(kept), index
        assert count < 70 or len(removed[index]) > 0  # a whole rotation sees the person (a restart's part may not)
        np.testing.assert_array_equal(relayed, points[kept])
        assert not (np.hypot(relayed[:, 0] - x, relayed[:, 1] - y) < radius).any()  # the person is gone
    assert report["returns_zeroed"] == sum(len(v) for v in removed.values())
    # Position packets: passed on untouched, every one.
    assert positions == sender.position_sent and len(positions) >= 2
    assert report["position_packets_forwarded"] == len(positions)
    # The sensor noticed the loss and the restart, as it does without the relay; the restart's jump
    # of the device clock is not counted as packets lost (it once counted 2.7 million).
    assert summary["warnings_total"] > 0
    losses = [int(w["warning"].split()[2]) for w in summary["warnings"] if w["warning"].startswith("packet loss")]
    assert losses and max(losses) < 100, losses
    latency = report["latency"]
    assert latency["processing"]["count"] == len(scans)
    # Waiting for the rotation dominates the packets' latency; what the pipeline adds is less.
    assert latency["all"]["median_ms"] > latency["processing"]["median_ms"] > 0
    # Unloaded, well under a rotation (bench_results/relay.json); the bound leaves room for a machine
    # shared by several jobs, and still catches a stall such as a mid-stream Open3D import (~2 s).
    assert latency["processing"]["median_ms"] < 400.0


def test_dynfilter_relay_command_passes_packets_through_unchanged_when_nothing_is_removed(tmp_path):
    import subprocess

    import tomli_w

    ports = bench.free_udp_ports(4)
    config = bench.relay_config(*ports, backend={"name": "odometry"})
    path = tmp_path / "pipeline.toml"
    path.write_text(tomli_w.dumps(config))
    catcher = bench.PacketCatcher(ports[1])
    catcher.start()
    sender = bench.LoopbackSender(ports[0], [bench.person_room_packets(12)])
    sender.start()
    command = [sys.executable, "-m", "dynfilter.cli", "relay", str(path), "--output", str(tmp_path / "run")]
    done = subprocess.run([*command, "--no-progress"], capture_output=True, text=True, cwd=REPO, timeout=120)
    sender.join(timeout=30)
    caught = [payload for _, payload in catcher.stop()]
    assert done.returncode == 0, done.stderr
    assert sender.error is None and caught == sender.sent  # byte for byte, in order
    # 12 rotations: 12 or 13 scans (the last, partial one; a sender stalled > 0.3 s by the load cuts one more).
    scans = int(done.stdout.split(" frames, ")[0])
    assert 12 <= scans <= 14
    assert f"relay: {scans} scans, {len(caught)} packets to 127.0.0.1:{ports[1]}, 0 returns zeroed" in done.stdout
    assert "added latency (scan complete -> sent): median" in done.stdout
    assert (tmp_path / "run" / "relay.json").is_file() and (tmp_path / "run" / "removed.npz").is_file()
    assert not (tmp_path / "run" / "recording.rrd").exists()  # rerun is off for the relay unless asked


def test_position_packets_from_another_sender_than_the_sensor_are_not_forwarded():
    import socket
    import time

    from dynfilter.relay import PositionForwarder

    listen, out = bench.free_udp_ports(2)
    catcher = bench.PacketCatcher(out)
    catcher.start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as send_socket:
        forwarder = PositionForwarder(("127.0.0.1", listen), ("127.0.0.1", out), "127.0.0.1", send_socket)
        try:
            for number, source in enumerate(["127.0.0.1", "127.0.0.2", "127.0.0.1"]):
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
                    sender.bind((source, 0))
                    sender.sendto(bench.position_packet(number), ("127.0.0.1", listen))
            deadline = time.monotonic() + 5.0
            while forwarder.forwarded + forwarder.from_others < 3 and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            forwarder.close()
        caught = [payload for _, payload in catcher.stop()]
    assert caught == [bench.position_packet(0), bench.position_packet(2)]
    assert (forwarder.forwarded, forwarder.from_others) == (2, 1)
