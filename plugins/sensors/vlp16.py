"""Sensor ``vlp16``: a Velodyne VLP-16, live over UDP or played back from a ``.pcap``.

Packets are decoded and assembled into full rotations by ``velodyne-decoder``
(``StreamDecoder``, model VLP-16, scans cut at ``cut_angle``). Points come in the
LiDAR frame (x forward, y left, z up) with intensity, ring (0 = lowest laser) and
per-point times relative to the frame's timestamp (the time of the scan's first packet).

Lost packets are found from the gaps in the packets' own microsecond timestamps
(a VLP-16 sends one data packet every 1327.104 us whatever its rpm); a scan with
missing packets is still yielded, with a ``packet loss`` note in ``frame.warnings``.

Live: the reader binds ``address:port`` (default 0.0.0.0:2368: every interface,
the port the sensor sends to, as the Velodyne ROS driver ``velodyne_driver`` binds
its ``InputSocket``), waits at most ``start_timeout`` seconds for the first packet and
stops on its own after ``idle_timeout`` seconds without one (or after ``max_scans``).
With ``sensor_ip`` set (like the ROS driver's ``device_ip``) only packets from that
address are taken, live and from a capture; unset (the ROS driver's default too) any
sender's are, so on a shared network set it. Every packet is also sanity-checked
(:mod:`dynfilter_sensors.velodyne_checks`: block flags, azimuth order, timestamps);
rejected packets (and packets from another sender) are counted in the scan's
``frame.warnings`` and so in ``summary.json``.
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from dynfilter.api import GROUND_ROBOT, Frame, InputError, Provider, UserError, handed_over, hookimpl, option

from .velodyne_checks import PacketCheck
from .velodyne_offsets import ScanPackets

__all__ = [
    "VLP16Sensor",
    "VLP16Params",
    "iter_pcap_payloads",
    "vlp16_packets_in_pcap",
    "open_vlp16_path",
    "PACKET_PERIOD_US",
]

log = logging.getLogger("dynfilter.sensors")

PACKET_SIZE = 1206
PACKET_PERIOD_US = 24 * 55.296  # 24 firing sequences per data packet
PRODUCT_IDS = {0x21: "HDL-32E", 0x22: "VLP-16", 0x24: "Puck Hi-Res", 0x28: "VLP-32C", 0x31: "Velarray", 0xA1: "VLS-128"}
_HOUR_US = 3_600_000_000
#: A gap in the device clock that the arrival clock does not show within this (seconds) is a
#: restarted sensor or a reset clock (backwards: nearly an hour modulo the clock's hour), not
#: lost packets; a gap both clocks show is packets that never arrived (loss, a pause of the link).
CLOCK_JUMP_TOLERANCE_S = 0.5
#: Live: how far (seconds of packets) the pipeline may fall behind before packets are dropped.
_QUEUE_SECONDS = 30.0
_END = object()  # the receiver's "no more packets"


def _velodyne_decoder():
    try:
        import velodyne_decoder
    except ImportError as error:  # an optional dependency ("hardware" extra)
        raise UserError("the vlp16 sensor needs velodyne-decoder: pip install 'dynfilter[hardware]'") from error
    return velodyne_decoder


def _pcap_reader(path: Path, handle):
    """A dpkt reader for a classic pcap or a pcapng capture."""
    import dpkt

    try:
        return dpkt.pcap.Reader(handle)
    except (ValueError, dpkt.dpkt.NeedData):
        handle.seek(0)
    try:
        return dpkt.pcapng.Reader(handle)
    except (ValueError, dpkt.dpkt.NeedData, dpkt.dpkt.UnpackError) as error:
        raise InputError(f"{path}: not a pcap capture (neither pcap nor pcapng: {error})") from error


def iter_pcap_payloads(path: Path, counts: dict | None = None) -> Iterator[tuple[float, bytes, str]]:
    """``(capture time s, UDP payload, sender IPv4 address)`` of every UDP packet in a pcap/pcapng, via dpkt.

    Link layers: Ethernet (what Wireshark on the LiDAR's interface writes), Linux cooked
    capture (``tcpdump -i any``) and raw IP. A record longer than the capture's snap
    length means the file is corrupt from there on (a pcap has no resync marker): an
    InputError naming the record and its byte offset. Records that do not decode are
    counted in ``counts["undecodable"]`` and a truncated last record in
    ``counts["truncated_end"]`` (both logged).
    """
    import dpkt

    path = Path(path)
    counts = {} if counts is None else counts
    counts.setdefault("undecodable", 0)
    counts.setdefault("truncated_end", 0)
    with path.open("rb") as handle:
        reader = _pcap_reader(path, handle)
        link = reader.datalink()
        decode = {
            dpkt.pcap.DLT_EN10MB: dpkt.ethernet.Ethernet,
            dpkt.pcap.DLT_LINUX_SLL: dpkt.sll.SLL,
            dpkt.pcap.DLT_RAW: dpkt.ip.IP,
            101: dpkt.ip.IP,
        }.get(link)
        if decode is None:
            raise InputError(
                f"{path}: unsupported pcap link type {link} (expected Ethernet, Linux cooked capture or raw IP)"
            )
        snap_length = max(int(getattr(reader, "snaplen", 0) or 0), 65535)
        try:
            for number, (stamp, buffer) in enumerate(reader, start=1):
                if len(buffer) > snap_length:
                    raise InputError(
                        f"{path}: packet record {number} (ending at byte {handle.tell()}) is corrupt: "
                        f"{len(buffer)} bytes, more than the capture's snap length {snap_length}; "
                        f"the capture cannot be read past packet {number - 1}"
                    )
                try:
                    layer = decode(buffer)
                except (dpkt.dpkt.UnpackError, dpkt.dpkt.NeedData):
                    counts["undecodable"] += 1
                    log.warning(
                        "vlp16: %s: packet record %d does not decode as %s; skipped", path, number, decode.__name__
                    )
                    continue
                # Innermost layer: [link ->] IP -> UDP -> Velodyne payload.
                sender = ""
                while not isinstance(layer, (bytes, bytearray)) and hasattr(layer, "data"):
                    if isinstance(layer, dpkt.ip.IP):
                        sender = socket.inet_ntoa(layer.src)
                    if isinstance(layer, dpkt.udp.UDP):
                        yield float(stamp), bytes(layer.data), sender
                        break
                    layer = layer.data
        except dpkt.dpkt.NeedData:
            counts["truncated_end"] += 1
            log.warning("vlp16: %s ends in a truncated packet; stopping there", path)


def _is_data_packet(payload: bytes) -> bool:
    return len(payload) == PACKET_SIZE and payload[0:2] == b"\xff\xee"


def vlp16_packets_in_pcap(path: Path, limit: int = 50, sensor_ip: str = "") -> int:
    """How many of the first data packets of a pcap are VLP-16 ones (from ``sensor_ip`` when set; up to
    ``limit``); raises InputError when the capture has Velodyne packets of another model or none at all."""
    path = Path(path)
    found, others, senders = 0, {}, {}
    for _, payload, sender in iter_pcap_payloads(path):
        if not _is_data_packet(payload):
            continue
        if sensor_ip and sender != sensor_ip:
            senders[sender] = senders.get(sender, 0) + 1
            continue
        product = payload[-1]
        if product == 0x22:
            found += 1
            if found >= limit:
                break
        else:
            others[product] = others.get(product, 0) + 1
    if found == 0:
        if senders and not others:
            listing = ", ".join(f"{sender or 'no IP layer'}: {count}" for sender, count in senders.items())
            raise InputError(
                f"{path}: no data packets from sensor_ip {sensor_ip} (packets by sender: {listing}); "
                f"expected the LiDAR's address"
            )
        if others:
            names = ", ".join(f"{PRODUCT_IDS.get(p, 'unknown')} (0x{p:02x}): {n}" for p, n in others.items())
            raise InputError(
                f"{path}: Velodyne data packets of another model ({names}); expected a VLP-16 (product id 0x22)"
            )
        raise InputError(
            f"{path}: no VLP-16 data packets (expected 1206-byte UDP payloads that start with "
            f"0xFFEE and end in product id 0x22)"
        )
    return found


@dataclass(frozen=True)
class VLP16Params:
    path: Path | None = option(None, "a .pcap to play back; leave unset for the live sensor", must_exist=True)
    address: str = option("0.0.0.0", "live: local address to listen on")
    port: int = option(2368, "live: UDP port of the data packets", min=1, max=65535)
    start_timeout: float = option(10.0, "live: seconds to wait for the first packet", min=0.0)
    idle_timeout: float = option(2.0, "live: stop after this many seconds without a packet", min=0.0)
    max_scans: int = option(0, "stop after this many scans (0 = no limit)", min=0)
    cut_angle: float = option(0.0, "azimuth (degrees) where one scan ends and the next begins", min=0.0, max=360.0)
    min_range: float = option(0.3, "drop returns closer than this, m", min=0.0)
    max_range: float = option(100.0, "drop returns farther than this, m", min=0.0)
    clock: Literal["host", "device"] = option(
        "host",
        "frame timestamps from the receive/capture clock or the LiDAR's own (microseconds past the hour)",
    )
    sensor_ip: str = option(
        "",
        "accept packets only from this IPv4 address (the LiDAR's; factory setting 192.168.1.201), live "
        "and in a capture; empty: from any sender, as the ROS driver's device_ip default",
    )


class VLP16Sensor:
    """VLP-16 scans from UDP (live) or from a pcap (``path``).

    A :class:`~dynfilter.providers.LiveSensor` in playback too: scans are cut from the
    packet stream by the decoder, so a capture's scan count (and where scan ``i`` starts)
    is only known once every packet before it has been decoded. Bad packets are not
    corrupt frames: they are counted in the next scan's warnings.
    """

    platform = GROUND_ROBOT  # a wheeled robot on one floor: backends default to planar

    def __init__(self, params: VLP16Params):
        path = params.path
        self.vd = _velodyne_decoder()
        self.path = Path(path) if path not in (None, "") else None
        self.sensor_ip = params.sensor_ip.strip()
        if self.sensor_ip:
            try:
                socket.inet_aton(self.sensor_ip)
            except OSError:
                raise UserError(f"vlp16: sensor_ip {self.sensor_ip!r} is not an IPv4 address") from None
        if self.path is not None:
            if not self.path.is_file():
                raise InputError(f"{self.path}: no such pcap file")
            vlp16_packets_in_pcap(self.path, sensor_ip=self.sensor_ip)
        self.address, self.port = params.address, int(params.port)
        self.start_timeout, self.idle_timeout = float(params.start_timeout), float(params.idle_timeout)
        self.max_scans = int(params.max_scans)
        self.cut_angle = float(params.cut_angle)
        self.min_range, self.max_range = float(params.min_range), float(params.max_range)
        self.clock = params.clock
        # Live, a silence longer than idle_timeout ends the run: a longer jump in the packets' own
        # clock is not the LiDAR's. A capture may pause for longer (PacketCheck's default).
        self.check = (
            PacketCheck()
            if self.path is not None
            else PacketCheck(max_time_jump_us=max(self.idle_timeout, 1.0) * 1e6 + 1e5)
        )
        self.packets_from_others = 0  # from another address than sensor_ip
        self.pcap_counts: dict = {}
        self.packets_received = 0
        self.packets_lost = 0
        self.clock_jumps = 0  # device-clock jumps (restarts), not counted as loss
        self.packets_overflowed = 0  # live: dropped because the pipeline fell too far behind
        self._socket: socket.socket | None = None
        #: Set once the live reader listens on its port (for senders that must not start earlier).
        self.listening = threading.Event()

    def _config(self):
        config = self.vd.Config(model=self.vd.Model.VLP16, timestamp_first_packet=True)
        config.cut_angle = float(np.radians(self.cut_angle))
        config.min_range, config.max_range = self.min_range, self.max_range
        return config

    # -- packet sources -------------------------------------------------------------------------

    def _pcap_packets(self) -> Iterator[tuple[float, bytes]]:
        for stamp, payload, sender in iter_pcap_payloads(self.path, self.pcap_counts):
            if len(payload) != PACKET_SIZE:  # other UDP traffic in the capture is not the LiDAR's
                continue
            if self.sensor_ip and sender != self.sensor_ip:
                self.packets_from_others += 1  # counted in the next scan's warnings, as live
                continue
            yield stamp, payload

    def _udp_packets(self) -> Iterator[tuple[float, bytes]]:
        """Packets from the socket, received by a thread of their own.

        The pipeline reads the next scan only when it is done with the previous one; while
        it registers or flushes, a LiDAR keeps sending ~750 packets/s, more than the
        kernel's default receive buffer (~200 kB) holds for long. The receiver thread
        empties the socket at once and stamps each packet with its arrival time (not the
        time the pipeline got round to it); packets it must drop because the pipeline has
        fallen ``_QUEUE_SECONDS`` behind show up as lost packets in the scans.
        """
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket = sock
        received: queue.Queue = queue.Queue(maxsize=int(_QUEUE_SECONDS * 1e6 / PACKET_PERIOD_US))
        stop = threading.Event()
        receiver = None
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
            try:
                sock.bind((self.address, self.port))
            except OSError as error:
                raise UserError(f"vlp16: cannot listen on {self.address}:{self.port} ({error})") from error
            # Short receive timeouts so the idle limit is checked often; every wait is bounded.
            sock.settimeout(min(0.25, max(self.idle_timeout, 0.01)))
            receiver = threading.Thread(
                target=self._receive, args=(sock, received, stop), name="vlp16-receiver", daemon=True
            )
            receiver.start()
            self.listening.set()
            yield from handed_over(received, _END)
        finally:
            stop.set()
            sock.close()
            if receiver is not None:
                receiver.join(timeout=2.0)
            self._socket = None
            self.listening.clear()

    def _receive(self, sock: socket.socket, received: queue.Queue, stop: threading.Event) -> None:
        """The receiver thread: packets (or the error / the end) into ``received``."""
        try:
            self._receive_packets(sock, received, stop)
        except BaseException as error:  # never leave the reading side waiting for ever
            self._hand_over(received, stop, error)

    @staticmethod
    def _hand_over(received: queue.Queue, stop: threading.Event, item) -> None:
        while not stop.is_set():
            try:
                received.put(item, timeout=0.25)
                return
            except queue.Full:
                continue

    def _receive_packets(self, sock: socket.socket, received: queue.Queue, stop: threading.Event) -> None:
        def hand_over(item) -> None:
            self._hand_over(received, stop, item)

        started = last = time.monotonic()
        received_any = False
        while not stop.is_set():
            try:
                payload, (sender, _) = sock.recvfrom(2048)
            except TimeoutError:
                now = time.monotonic()
                if not received_any and now - started > self.start_timeout:
                    hand_over(
                        InputError(
                            f"vlp16: no packet on {self.address}:{self.port} within "
                            f"{self.start_timeout:g} s (is the LiDAR connected and sending there?)"
                        )
                    )
                    return
                if received_any and now - last > self.idle_timeout:
                    log.info("vlp16: no packet for %.1f s; stopping", self.idle_timeout)
                    hand_over(_END)
                    return
                continue
            except OSError:  # closed by close()
                hand_over(_END)
                return
            if self.sensor_ip and sender != self.sensor_ip:
                self.packets_from_others += 1
                continue
            last = time.monotonic()
            if len(payload) == PACKET_SIZE:  # checked in frames(): a bad one is counted there
                received_any = received_any or _is_data_packet(payload)
                try:
                    received.put_nowait((time.time(), payload))
                except queue.Full:  # the pipeline is far behind: drop it (counted as lost in its scan)
                    self.packets_overflowed += 1

    # -- the Sensor interface -------------------------------------------------------------------

    def frames(self) -> Iterator[Frame]:
        packets = self._pcap_packets() if self.path is not None else self._udp_packets()
        decoder = self.vd.StreamDecoder(self._config())
        scan_packets = ScanPackets()  # the packets of each scan, for Frame.source (the relay re-emits them)
        index = 0
        received = lost = 0  # since the last scan
        previous_device_us = previous_host = None
        counted = {"rejected": 0, "others": 0, "undecodable": 0}  # totals already reported in a scan
        for host_stamp, payload in packets:
            if not self.check.accept(payload):
                continue
            device_us = int.from_bytes(payload[1200:1204], "little")
            if previous_device_us is not None:
                gap = (device_us - previous_device_us) % _HOUR_US
                if abs(gap * 1e-6 - (host_stamp - previous_host)) > CLOCK_JUMP_TOLERANCE_S + 0.1 * gap * 1e-6:
                    self.clock_jumps += 1
                    log.warning("vlp16: the device clock jumped by %.3f s (sensor restarted?)", gap / 1e6)
                elif gap > 1.5 * PACKET_PERIOD_US:
                    lost += int(round(gap / PACKET_PERIOD_US)) - 1
            previous_device_us, previous_host = device_us, host_stamp
            received += 1
            self.packets_received += 1
            scan_packets.pushed(host_stamp, payload)
            try:
                result = decoder.decode(host_stamp, payload, False)
            except Exception as error:  # a malformed packet must not end a live run
                log.warning("vlp16: cannot decode a packet (%s); dropped", error)
                scan_packets.dropped_last()
                lost += 1
                continue
            if result is not None:
                frame = self._frame(index, result, received, lost, scan_packets, on_decode=True)
                self._note_rejections(frame, counted)
                yield frame
                index += 1
                received = lost = 0
                if self.max_scans and index >= self.max_scans:
                    return
        result = decoder.finish(False)
        if result is not None and (not self.max_scans or index < self.max_scans):
            frame = self._frame(index, result, received, lost, scan_packets, on_decode=False)
            self._note_rejections(frame, counted)
            yield frame
        elif self.check.rejected_total + self.packets_from_others > counted["rejected"] + counted["others"]:
            log.warning(
                "vlp16: %d packets rejected after the last scan (%s)",
                self.check.rejected_total - counted["rejected"],
                self._reasons(),
            )

    def _reasons(self) -> str:
        return ", ".join(f"{count} {reason}" for reason, count in self.check.rejected.items())

    def _note_rejections(self, frame: Frame, counted: dict) -> None:
        """Packets rejected since the last scan: a warning on this one (so counted in the summary)."""
        totals = {
            "rejected": self.check.rejected_total,
            "others": self.packets_from_others,
            "undecodable": self.pcap_counts.get("undecodable", 0),
        }
        rejected, others, undecodable = (totals[key] - counted[key] for key in ("rejected", "others", "undecodable"))
        counted.update(totals)
        if rejected:
            frame.warnings.append(f"{rejected} VLP-16 packets rejected since the last scan (in all: {self._reasons()})")
        if others:
            frame.warnings.append(f"{others} packets from another address than sensor_ip {self.sensor_ip} ignored")
        if undecodable:
            frame.warnings.append(f"{undecodable} capture records that do not decode skipped")
        if rejected or others:
            log.warning("vlp16: scan %d: %d packets rejected, %d from other senders", frame.index, rejected, others)

    def _frame(self, index: int, result, received: int, lost: int, scan_packets, *, on_decode: bool) -> Frame:
        stamps, cloud = result
        fields = self.vd.PointField
        timestamp = float(stamps.host if self.clock == "host" else stamps.device)
        frame = Frame(
            index=index,
            timestamp=timestamp,
            points=np.ascontiguousarray(cloud[:, [fields.x, fields.y, fields.z]], dtype=np.float32),
            intensity=np.ascontiguousarray(cloud[:, fields.intensity], dtype=np.float32),
            ring=cloud[:, fields.ring].astype(np.uint16),
            point_times=cloud[:, fields.time].astype(np.float64),
        )
        device_start = None if self.clock == "host" else timestamp
        frame.source = scan_packets.scan_done(cloud, fields, on_decode=on_decode, device_start=device_start)
        if lost:
            self.packets_lost += lost
            share = 100.0 * lost / (lost + received)
            frame.warnings.append(
                f"packet loss: {lost} of {lost + received} VLP-16 packets missing ({share:.1f} %) in this scan"
            )
            log.warning("vlp16: scan %d: %d packets lost", index, lost)
        return frame

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()


def open_vlp16_path(path: Path) -> dict | None:
    """``{"path": ...}`` for a ``.pcap`` with VLP-16 packets, otherwise None."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() in (".pcap", ".pcapng"):
        try:
            vlp16_packets_in_pcap(path, limit=1)
        except InputError:
            return None
        return {"path": str(path)}
    return None


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "Velodyne VLP-16: live UDP packets (port 2368) or .pcap playback, decoded by velodyne-decoder"


@hookimpl
def dynfilter_providers():
    """The sensor ``vlp16``: its factory, description and options."""
    return [Provider("sensor", "vlp16", VLP16Sensor, DESCRIPTION, VLP16Params, open_path=open_vlp16_path)]
