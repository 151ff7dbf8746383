"""Sensor ``vlp16``: real VLP-16 packets, encoded from a simulated room, over UDP and from pcap."""

from __future__ import annotations

import socket
import struct
import threading

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dynfilter.errors import InputError
from dynfilter.plugins import load_registry
from dynfilter_sensors import velodyne_packets as vp

ROTATION_FIRINGS = 1800  # 10 Hz: 0.2 degrees per firing sequence


def make_sensor(**options):
    entry = load_registry().get("sensor", "vlp16")
    defaults = {o.name: o.default for o in entry.provider.options}
    return entry.provider.create({**defaults, **options})


@pytest.fixture(scope="module")
def simulated():
    """Three rotations in the simulated room: the source points and their packets."""
    firings = vp.simulate_rotation(0.0, 600.0, ROTATION_FIRINGS * 3)
    packets = vp.encode_packets(firings, start_time_us=5_000_000.0)
    source = vp.firing_points(firings.azimuth_deg, firings.ranges).reshape(-1, 3)
    return firings, packets, source[firings.ranges.ravel() > 0]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def check_against_source(frames, source):
    tree = cKDTree(source)
    for frame in frames:
        distances, _ = tree.query(frame.points)
        # 2 mm distance quantisation + 0.01 degree azimuth steps (~1 mm at 6 m).
        assert distances.max() < 0.004, distances.max()


def test_packets_have_the_documented_layout(simulated):
    _, packets, _ = simulated
    stamp, payload = packets[0]
    assert len(payload) == 1206
    assert all(payload[100 * b : 100 * b + 2] == b"\xff\xee" for b in range(12))
    assert payload[-2:] == b"\x37\x22"
    assert struct.unpack("<I", payload[1200:1204])[0] == 5_000_000
    assert packets[1][0] - stamp == pytest.approx(1327.104e-6)


def test_pcap_playback_reproduces_the_simulated_room(tmp_path, simulated):
    firings, packets, source = simulated
    pcap = vp.write_pcap(tmp_path / "room.pcap", packets)
    sensor = make_sensor(path=pcap)
    frames = list(sensor.frames())
    assert len(frames) >= 3
    # Every return of the three rotations comes out once (the room is within min/max range).
    assert sum(len(f.points) for f in frames) == len(source)
    check_against_source(frames, source)
    full = frames[1]
    assert 27000 < len(full.points) < 30000
    assert full.points.dtype == np.float32 and full.ring.dtype == np.uint16
    assert sorted(np.unique(full.ring)) == list(range(16))
    assert full.point_times.min() >= 0 and 0.09 < full.point_times.max() < 0.11
    assert not full.warnings
    assert frames[2].timestamp - frames[1].timestamp == pytest.approx(0.1, abs=0.003)
    # Intensity is the encoded reflectivity.
    assert set(np.unique(full.intensity)) <= set(np.unique(firings.reflectivity).astype(np.float32))


def test_live_udp_loopback(simulated):
    _, packets, source = simulated
    port = free_udp_port()
    sensor = make_sensor(address="127.0.0.1", port=port, start_timeout=5.0, idle_timeout=0.5)
    frames, errors = [], []

    def consume():
        try:
            frames.extend(sensor.frames())
        except Exception as error:  # surfaced below
            errors.append(error)

    reader = threading.Thread(target=consume, daemon=True)
    reader.start()
    assert sensor.listening.wait(timeout=5.0), "the live reader did not bind its port"
    vp.send_packets(packets, port, speed=4.0)
    reader.join(timeout=10.0)
    assert not reader.is_alive(), "the live reader did not stop after its idle timeout"
    assert not errors
    assert sensor.packets_received == len(packets)
    assert len(frames) >= 3 and sum(len(f.points) for f in frames) == len(source)
    check_against_source(frames, source)


def test_pcap_playback_takes_only_the_sensor_ip_packets(tmp_path, simulated):
    # Two VLP-16s on one network: ours (192.168.1.201) in the simulated room, another
    # (192.168.1.202) in a larger room, their packets interleaved in one capture.
    _, packets, source = simulated
    bigger = vp.simulate_rotation(
        0.0, 600.0, ROTATION_FIRINGS * 3, ranges_of=lambda o, d: vp.room_ranges(o, d, (9.0, 7.0))
    )
    other = vp.encode_packets(bigger, start_time_us=5_000_000.0)
    frames_on_wire = []
    for (stamp, payload), (other_stamp, other_payload) in zip(packets, other):
        frames_on_wire.append((stamp, vp.udp_frame(payload, source=("192.168.1.201", 2368))))
        frames_on_wire.append((other_stamp + 1e-5, vp.udp_frame(other_payload, source=("192.168.1.202", 2368))))
    pcap = vp.write_pcap(tmp_path / "two.pcap", frames_on_wire, wrap_udp=False)
    frames = list(make_sensor(path=pcap, sensor_ip="192.168.1.201").frames())
    assert sum(len(f.points) for f in frames) == len(source)  # every return of ours, none of theirs
    check_against_source(frames, source)
    ignored = [w for f in frames for w in f.warnings if "from another address than sensor_ip 192.168.1.201" in w]
    assert sum(int(w.split()[0]) for w in ignored) == len(other)
    theirs = list(make_sensor(path=pcap, sensor_ip="192.168.1.202").frames())
    their_source = vp.firing_points(bigger.azimuth_deg, bigger.ranges).reshape(-1, 3)[bigger.ranges.ravel() > 0]
    assert len(theirs) >= 3 and sum(len(f.points) for f in theirs) == len(their_source)
    check_against_source(theirs, their_source)
    with pytest.raises(InputError, match=r"no data packets from sensor_ip 192\.168\.1\.9.*192\.168\.1\.201: "):
        make_sensor(path=pcap, sensor_ip="192.168.1.9")


def test_lost_packets_are_flagged_not_fatal(tmp_path, simulated):
    _, packets, source = simulated
    rng = np.random.default_rng(7)
    interior = np.arange(1, len(packets) - 1)
    dropped = set(rng.choice(interior, size=len(packets) // 10, replace=False).tolist())
    kept = [packet for i, packet in enumerate(packets) if i not in dropped]
    sensor = make_sensor(path=vp.write_pcap(tmp_path / "lossy.pcap", kept))
    frames = list(sensor.frames())
    assert len(frames) >= 3
    assert sensor.packets_lost == len(dropped)
    flagged = [f for f in frames if any("packet loss" in w for w in f.warnings)]
    assert len(flagged) >= 2
    check_against_source(frames, source)
    assert sum(len(f.points) for f in frames) < len(source)


def test_max_scans(tmp_path, simulated):
    _, packets, _ = simulated
    sensor = make_sensor(path=vp.write_pcap(tmp_path / "room.pcap", packets), max_scans=2)
    assert len(list(sensor.frames())) == 2


def test_pcap_without_vlp16_packets_is_a_clear_error(tmp_path):
    other = [(1.0 + i * 0.01, bytes(512)) for i in range(20)]  # e.g. position packets
    with pytest.raises(InputError, match="no VLP-16 data packets"):
        make_sensor(path=vp.write_pcap(tmp_path / "other.pcap", other))
    hdl32 = [(stamp, payload[:-1] + b"\x21") for stamp, payload in vp.encode_packets(vp.simulate_rotation(firings=48))]
    with pytest.raises(InputError, match=r"HDL-32E \(0x21\)"):
        make_sensor(path=vp.write_pcap(tmp_path / "hdl32.pcap", hdl32))
    not_pcap = tmp_path / "scan.pcap"
    not_pcap.write_bytes(b"hello, this is not a capture")
    with pytest.raises(InputError, match="not a pcap"):
        make_sensor(path=not_pcap)


def test_live_reader_gives_up_without_packets():
    sensor = make_sensor(address="127.0.0.1", port=free_udp_port(), start_timeout=0.3, idle_timeout=0.2)
    with pytest.raises(InputError, match="no packet"):
        list(sensor.frames())


def test_open_path(tmp_path, simulated):
    provider = load_registry().get("sensor", "vlp16").provider
    pcap = vp.write_pcap(tmp_path / "room.pcap", simulated[1][:10])
    assert provider.open_path(pcap) == {"path": str(pcap)}
    other = vp.write_pcap(tmp_path / "other.pcap", [(1.0, bytes(100))])
    assert provider.open_path(other) is None
    assert provider.open_path(tmp_path) is None


def test_pcapng_and_linux_cooked_captures(tmp_path, simulated):
    import dpkt

    _, packets, source = simulated
    path = tmp_path / "room.pcapng"
    with path.open("wb") as handle:
        writer = dpkt.pcapng.Writer(handle)
        for stamp, payload in packets:
            writer.writepkt(vp.udp_frame(payload), ts=stamp)
    frames = list(make_sensor(path=path).frames())
    assert sum(len(f.points) for f in frames) == len(source)
    # tcpdump -i any: Linux cooked capture (SLL) headers instead of Ethernet.
    path = tmp_path / "any.pcap"
    with path.open("wb") as handle:
        writer = dpkt.pcap.Writer(handle, linktype=dpkt.pcap.DLT_LINUX_SLL)
        for stamp, payload in packets:
            ip_and_udp = vp.udp_frame(payload)[14:]
            sll = dpkt.sll.SLL(
                type=0, hrd=1, hlen=6, hdr=b"\x60\x76\x20\x88\x1d\xc5\x00\x00", ethtype=0x0800, data=ip_and_udp
            )
            writer.writepkt(bytes(sll), ts=stamp)
    frames = list(make_sensor(path=path).frames())
    assert sum(len(f.points) for f in frames) == len(source)
