"""A VLP-16 data-packet ENCODER, a simulated room to scan, pcap writing and a loopback sender.

There is no LiDAR in CI: tests (and the loopback "live LiDAR" demo) turn simulated
scans into the real 1206-byte VLP-16 data packets that ``velodyne-decoder`` reads.

Packet layout (VLP-16 user manual, single return mode)::

    12 data blocks x 100 bytes:
        uint16 flag 0xFFEE (bytes FF EE), uint16 azimuth (0.01 deg, LE),
        32 channel returns: uint16 distance (2 mm units, LE) + uint8 reflectivity
        (two firing sequences of the 16 lasers; the second one's azimuth is
        interpolated by the decoder)
    uint32 timestamp (microseconds past the hour), uint8 return mode (0x37 =
    strongest), uint8 product id (0x22 = VLP-16)

Laser ``k`` of firing sequence ``s`` fires at ``s * 55.296 + k * 2.304`` microseconds;
the decoder interpolates the azimuth of every laser from the block azimuths, so the
encoder simulates each return at exactly that azimuth. Azimuth is measured
clockwise (seen from above) from the LiDAR's x axis: ``x = r cos(w) cos(a)``,
``y = -r cos(w) sin(a)``, ``z = r sin(w) + dz_k``, where ``dz_k`` is laser k's
vertical offset (its beam starts that far above the sensor origin).

Run ``python -m dynfilter_sensors.velodyne_packets --port 2368 --seconds 5`` to send a
simulated room to 127.0.0.1, e.g. for ``dynfilter run`` with the ``vlp16`` sensor.
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "VLP16_ELEVATIONS_DEG",
    "VLP16_VERTICAL_OFFSETS_M",
    "PACKET_SIZE",
    "FIRING_PERIOD_US",
    "LASER_PERIOD_US",
    "SimulatedFirings",
    "simulate_rotation",
    "room_ranges",
    "firing_points",
    "encode_packets",
    "write_pcap",
    "send_packets",
]

#: Elevation of each of the 16 lasers in firing order (degrees).
VLP16_ELEVATIONS_DEG = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], dtype=np.float64)
#: Height of each laser's beam origin above the sensor origin (metres): the VLP-16's
#: "vertical correction" (user manual, Table 9-1), which velodyne-decoder applies to z.
VLP16_VERTICAL_OFFSETS_M = (
    np.array([11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2]) * 1e-3
)
PACKET_SIZE = 1206
BLOCKS_PER_PACKET = 12
FIRINGS_PER_BLOCK = 2
FIRINGS_PER_PACKET = BLOCKS_PER_PACKET * FIRINGS_PER_BLOCK
LASERS = 16
FIRING_PERIOD_US = 55.296  # one firing sequence of the 16 lasers (incl. recharge)
LASER_PERIOD_US = 2.304
DISTANCE_UNIT_M = 0.002
RETURN_MODE_STRONGEST = 0x37
PRODUCT_VLP16 = 0x22
_BLOCK_FLAG = b"\xff\xee"


@dataclass
class SimulatedFirings:
    """Firing sequences of a simulated rotation.

    ``azimuth_deg`` F x 16: azimuth of each laser's return (0-360); ``ranges`` F x 16
    metres (0 = no return); ``reflectivity`` F x 16 uint8; ``times_us`` F x 16
    microseconds since the start of the first firing.
    """

    azimuth_deg: np.ndarray
    ranges: np.ndarray
    reflectivity: np.ndarray
    times_us: np.ndarray
    start_azimuth_deg: float

    def __len__(self) -> int:
        return len(self.ranges)


def room_ranges(
    origins: np.ndarray,
    directions: np.ndarray,
    half_size=(6.0, 4.0),
    floor: float = -0.8,
    ceiling: float = 1.7,
    pillars: tuple[tuple[float, float, float], ...] = ((2.5, 1.5, 0.3), (-3.0, -2.0, 0.4)),
) -> np.ndarray:
    """Range (m) from ``origins`` along unit ``directions`` (N x 3 each) to a box room with round pillars.

    The room spans ``+-half_size`` in x and y around the sensor, ``floor`` to ``ceiling``
    in z; each pillar is ``(x, y, radius)``, floor to ceiling.
    """
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    bounds_high = np.array([half_size[0], half_size[1], ceiling])
    bounds_low = np.array([-half_size[0], -half_size[1], floor])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_high = np.where(directions > 0, (bounds_high - origins) / directions, np.inf)
        t_low = np.where(directions < 0, (bounds_low - origins) / directions, np.inf)
    ranges = np.minimum(t_high, t_low).min(axis=1)
    for px, py, radius in pillars:
        # |o + t d - c|^2 = r^2 in the horizontal plane.
        dx, dy = directions[:, 0], directions[:, 1]
        ox, oy = origins[:, 0] - px, origins[:, 1] - py
        a = dx * dx + dy * dy
        b = 2.0 * (dx * ox + dy * oy)
        c = ox * ox + oy * oy - radius * radius
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        hit = (disc > 0) & (t > 0)
        ranges = np.where(hit & (t < ranges), t, ranges)
    return ranges


def simulate_rotation(
    start_azimuth_deg: float = 0.0,
    rpm: float = 600.0,
    firings: int | None = None,
    ranges_of=room_ranges,
    max_range: float = 100.0,
) -> SimulatedFirings:
    """One rotation (or ``firings`` firing sequences) of a VLP-16 in a simulated scene.

    ``ranges_of(origins, directions)`` maps beam origins and unit directions (N x 3 each,
    LiDAR frame) to ranges in metres.
    """
    degrees_per_us = rpm * 360.0 / 60e6
    if firings is None:
        firings = int(round(360.0 / (degrees_per_us * FIRING_PERIOD_US)))
    # Whole packets only: the decoder needs full packets.
    firings = int(np.ceil(firings / FIRINGS_PER_PACKET) * FIRINGS_PER_PACKET)
    times_us = np.arange(firings)[:, None] * FIRING_PERIOD_US + np.arange(LASERS)[None, :] * LASER_PERIOD_US
    azimuth = (start_azimuth_deg + degrees_per_us * times_us) % 360.0
    origins = firing_points(azimuth, np.zeros_like(azimuth))
    directions = firing_points(azimuth, np.ones_like(azimuth)) - origins
    ranges = ranges_of(origins.reshape(-1, 3), directions.reshape(-1, 3)).reshape(firings, LASERS)
    ranges = np.where(np.isfinite(ranges) & (ranges < max_range), ranges, 0.0)
    reflectivity = (40 + (np.arange(LASERS)[None, :] * 7 + np.arange(firings)[:, None]) % 200).astype(np.uint8)
    return SimulatedFirings(azimuth, ranges, reflectivity, times_us, float(start_azimuth_deg))


def firing_points(azimuth_deg: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Returns of F x 16 firings as F x 16 x 3 points in the LiDAR frame (x fwd, y left, z up)."""
    azimuth = np.radians(azimuth_deg)
    elevation = np.radians(VLP16_ELEVATIONS_DEG)[None, :]
    horizontal = ranges * np.cos(elevation)
    return np.stack(
        [
            horizontal * np.cos(azimuth),
            -horizontal * np.sin(azimuth),
            ranges * np.sin(elevation) + VLP16_VERTICAL_OFFSETS_M[None, :],
        ],
        axis=-1,
    )


def encode_packets(firings: SimulatedFirings, start_time_us: float = 0.0) -> list[tuple[float, bytes]]:
    """Encode firings (a whole number of packets) into VLP-16 data packets.

    Returns ``(time in seconds of the packet's first firing, 1206-byte payload)`` pairs;
    the packet's timestamp field is that time in microseconds past the hour.
    """
    count = len(firings)
    if count % FIRINGS_PER_PACKET:
        raise ValueError(f"{count} firing sequences is not a whole number of packets ({FIRINGS_PER_PACKET} each)")
    distances = np.round(firings.ranges / DISTANCE_UNIT_M)
    if distances.max(initial=0) > 0xFFFF:
        raise ValueError("a range exceeds what a VLP-16 packet can hold (131 m)")
    distances = distances.astype("<u2")
    packets = []
    for first in range(0, count, FIRINGS_PER_PACKET):
        payload = bytearray()
        for block in range(BLOCKS_PER_PACKET):
            firing = first + block * FIRINGS_PER_BLOCK
            azimuth = int(round(firings.azimuth_deg[firing, 0] * 100)) % 36000
            payload += _BLOCK_FLAG + struct.pack("<H", azimuth)
            returns = np.zeros(LASERS * FIRINGS_PER_BLOCK, dtype=[("distance", "<u2"), ("reflectivity", "u1")])
            returns["distance"] = distances[firing : firing + 2].ravel()
            returns["reflectivity"] = firings.reflectivity[firing : firing + 2].ravel()
            payload += returns.tobytes()
        packet_time_us = start_time_us + firings.times_us[first, 0]
        stamp = int(round(packet_time_us)) % 3_600_000_000
        payload += struct.pack("<IBB", stamp, RETURN_MODE_STRONGEST, PRODUCT_VLP16)
        assert len(payload) == PACKET_SIZE
        packets.append((packet_time_us * 1e-6, bytes(payload)))
    return packets


def _ipv4_checksum(header: bytes) -> int:
    total = sum(struct.unpack(f"!{len(header) // 2}H", header))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def udp_frame(payload: bytes, source=("192.168.1.201", 2368), destination=("255.255.255.255", 2368)) -> bytes:
    """An Ethernet II + IPv4 + UDP frame carrying ``payload`` (as the sensor broadcasts it)."""
    udp = struct.pack("!HHHH", source[1], destination[1], 8 + len(payload), 0) + payload
    ip_header = struct.pack(
        "!BBHHHBBH4s4s",
        0x45,
        0,
        20 + len(udp),
        0,
        0x4000,
        64,
        17,
        0,
        socket.inet_aton(source[0]),
        socket.inet_aton(destination[0]),
    )
    ip_header = ip_header[:10] + struct.pack("!H", _ipv4_checksum(ip_header)) + ip_header[12:]
    ethernet = b"\xff" * 6 + bytes.fromhex("60762088 1dc5") + b"\x08\x00"
    return ethernet + ip_header + udp


def write_pcap(path: Path, packets: list[tuple[float, bytes]], *, wrap_udp: bool = True) -> Path:
    """Write ``(time s, payload)`` packets to a classic libpcap file (Ethernet link type).

    With ``wrap_udp`` the payloads are put in Ethernet/IPv4/UDP frames (port 2368);
    otherwise they are written as they are (for non-Velodyne test captures).
    """
    path = Path(path)
    with path.open("wb") as out:
        out.write(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1))
        for stamp, payload in packets:
            frame = udp_frame(payload) if wrap_udp else payload
            seconds = int(stamp)
            micros = int(round((stamp - seconds) * 1e6))
            if micros >= 1_000_000:
                seconds, micros = seconds + 1, micros - 1_000_000
            out.write(struct.pack("<IIII", seconds, micros, len(frame), len(frame)))
            out.write(frame)
    return path


def send_packets(
    packets: list[tuple[float, bytes]],
    port: int,
    address: str = "127.0.0.1",
    speed: float = 1.0,
    source: str | None = None,
) -> int:
    """Send packets over UDP at their recorded pace (``speed`` x real time; 0 = as fast as possible).

    Only for the loopback: the address must be on this machine. ``source`` binds the
    sending socket to that (loopback) address, e.g. 127.0.0.2 for a second sender.
    Returns the number sent.
    """
    if not address.startswith("127.") and address not in ("localhost", "::1"):
        raise ValueError(f"send_packets is for the loopback only, not {address!r}")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        if source is not None:
            sender.bind((source, 0))
        start_wall = time.monotonic()
        first_stamp = packets[0][0] if packets else 0.0
        for stamp, payload in packets:
            if speed > 0:
                delay = (stamp - first_stamp) / speed - (time.monotonic() - start_wall)
                if delay > 0:
                    time.sleep(delay)
            sender.sendto(payload, (address, port))
    return len(packets)


def simulated_packets(
    rotations: int, rpm: float = 600.0, start_time_us: float = 1_000_000.0
) -> list[tuple[float, bytes]]:
    """Packets of ``rotations`` consecutive rotations in the simulated room."""
    degrees_per_us = rpm * 360.0 / 60e6
    firings_per_rotation = int(round(360.0 / (degrees_per_us * FIRING_PERIOD_US)))
    total = simulate_rotation(0.0, rpm, firings_per_rotation * rotations)
    return encode_packets(total, start_time_us)


def main(argv=None) -> None:
    import argparse

    parser = argparse.ArgumentParser(description="Send a simulated VLP-16 (a room) to the loopback over UDP.")
    parser.add_argument("--port", type=int, default=2368)
    parser.add_argument("--address", default="127.0.0.1")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--rpm", type=float, default=600.0)
    parser.add_argument("--pcap", type=Path, help="also write the packets to this pcap")
    args = parser.parse_args(argv)
    rotations = max(1, int(args.seconds * args.rpm / 60.0))
    packets = simulated_packets(rotations, args.rpm)
    if args.pcap:
        write_pcap(args.pcap, packets)
    sent = send_packets(packets, args.port, args.address)
    print(f"sent {sent} VLP-16 packets ({rotations} rotations) to {args.address}:{args.port}")


if __name__ == "__main__":
    main()
