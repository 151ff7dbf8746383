"""Frame.source of the vlp16 sensor: each scan's own packets, and where each point's distance bytes are.

Checked against velodyne-decoder itself: zeroing the offsets of chosen points and decoding the
packets again must drop exactly those points and leave every other one as it was.
"""

from __future__ import annotations

import numpy as np
import pytest

vd = pytest.importorskip("velodyne_decoder")

from dynfilter.config import build_provider  # noqa: E402
from dynfilter_sensors import velodyne_packets as vp  # noqa: E402
from dynfilter_sensors.velodyne_offsets import SCAN_DURATION_LIMIT_S, point_offsets  # noqa: E402


def decode_all(packets, stamps=None, min_range=0.3, max_range=100.0):
    """Every scan velodyne-decoder makes of ``packets`` (N x 8 float32 each), configured as the vlp16 sensor."""
    config = vd.Config(model=vd.Model.VLP16, timestamp_first_packet=True)
    config.cut_angle = 0.0
    config.min_range, config.max_range = min_range, max_range
    decoder = vd.StreamDecoder(config)
    scans = []
    for number, payload in enumerate(packets):
        result = decoder.decode(float(number) * 0.001327 if stamps is None else stamps[number], payload, False)
        if result is not None:
            scans.append(result[1])
    result = decoder.finish(False)
    if result is not None:
        scans.append(result[1])
    return scans


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    path = tmp_path_factory.mktemp("relay") / "room.pcap"
    # 3.4 rotations: the last scan is a partial one, from decoder.finish().
    packets = vp.simulated_packets(3) + vp.simulated_packets(1, start_time_us=1_000_000.0 + 3 * 102_000.0)[:30]
    vp.write_pcap(path, packets)
    return path, [payload for _, payload in packets]


def test_every_packet_is_in_exactly_one_scan_in_order(capture):
    path, sent = capture
    frames = list(build_provider("sensor", "vlp16", path=path).frames())
    assert len(frames) == 4
    assert [p for frame in frames for p in frame.source.packets] == sent
    for frame in frames:
        source = frame.source
        assert len(source.point_offsets) == len(frame.points)
        assert len(source.packet_times) == len(source.packets)
        assert np.all(np.diff(source.packet_times) > 0)
        # Offsets fall on distance fields: 4 bytes into a block, on a 3-byte return boundary.
        within_packet = source.point_offsets % vp.PACKET_SIZE
        assert within_packet.max() < 1200 and np.all((within_packet % 100 - 4) % 3 == 0)


def test_zeroed_offsets_drop_exactly_those_points(capture):
    path, _ = capture
    frame = list(build_provider("sensor", "vlp16", path=path).frames())[1]
    points = frame.points
    rng = np.random.default_rng(4)
    # A person-like cylinder of points plus a random scatter over the whole scan.
    chosen = np.flatnonzero(np.hypot(points[:, 0] - 2.5, points[:, 1] - 1.5) < 0.6)
    chosen = np.union1d(chosen, rng.choice(len(points), 500, replace=False))
    data = bytearray(b"".join(frame.source.packets))
    for offset in frame.source.point_offsets[chosen]:
        assert data[offset : offset + 2] != b"\x00\x00"  # a real return was there
        data[offset : offset + 2] = b"\x00\x00"
    packets = [bytes(data[k : k + vp.PACKET_SIZE]) for k in range(0, len(data), vp.PACKET_SIZE)]
    (decoded,) = decode_all(packets)
    kept = np.setdiff1d(np.arange(len(points)), chosen)
    assert len(decoded) == len(kept) == len(points) - len(chosen)
    np.testing.assert_array_equal(decoded[:, :3], points[kept])


def test_offsets_follow_velodyne_decoders_columns_and_rings():
    # Column c of a scan is packet c // 24, block (c % 24) // 2, firing c % 2; ring r is laser
    # 2r (r < 8) or 2(r - 8) + 1 (the VLP-16 fires -15, +1, -13, +3, ... degrees).
    assert point_offsets(np.array([0]), np.array([0]))[0] == 4
    assert point_offsets(np.array([0]), np.array([8]))[0] == 4 + 3  # laser 1: +1 degree
    assert point_offsets(np.array([1]), np.array([0]))[0] == 4 + 3 * 16  # second firing of block 0
    assert point_offsets(np.array([2]), np.array([15]))[0] == 100 + 4 + 3 * 15
    assert point_offsets(np.array([24 * 3 + 23]), np.array([7]))[0] == 3 * 1206 + 1100 + 4 + 3 * (16 + 14)


def test_a_late_packet_starts_the_next_scan_as_in_velodyne_decoder(tmp_path):
    """A packet more than 0.3 s (host clock) after its scan's first one completes that scan without
    joining it: Frame.source must give it to the next scan, as velodyne-decoder's ScanBatcher does."""
    packets = vp.simulated_packets(2)
    stamps = [t + (SCAN_DURATION_LIMIT_S + 0.2 if number >= 30 else 0.0) for number, (t, _) in enumerate(packets)]
    path = vp.write_pcap(tmp_path / "gap.pcap", [(stamp, payload) for stamp, (_, payload) in zip(stamps, packets)])
    frames = list(build_provider("sensor", "vlp16", path=path).frames())
    assert [len(frame.source.packets) for frame in frames][0] == 30
    assert [p for frame in frames for p in frame.source.packets] == [payload for _, payload in packets]
    for frame, decoded in zip(frames, decode_all([p for _, p in packets], stamps), strict=True):
        assert len(decoded) == len(frame.points)
        assert int(decoded[:, vd.PointField.column].max()) < 24 * len(frame.source.packets)
