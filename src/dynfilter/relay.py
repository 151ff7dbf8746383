"""The live relay: a packet sensor's scans out again as the same UDP packets, people removed.

``dynfilter relay pipeline.toml`` is ``dynfilter run`` with ``[relay] enabled = true``: the
sensor (``vlp16``, live) receives the LiDAR's packets and yields scans, the pipeline
detects and removes people, and :class:`RelayObserver` re-emits each scan's own packets
(``Frame.source.packets``: same bytes, azimuths, timestamps) with the 2-byte distance
field of every removed return zeroed (``Frame.source.point_offsets``): a zero distance
is "no return" to every Velodyne driver, so an unmodified driver or SLAM system listening
on ``[relay] address:port`` gets people-free scans. The packets go out as soon as the
scan's removal is known (``dynfilter_frame_removed``), before the backend registers it.
Position packets (GPS/PPS, port 8308) are forwarded untouched by a thread of their own as
they arrive.

The sender accepted is the sensor's (``[sensor] sensor_ip``; the position forwarder takes
the same one); the relay listens where the sensor does (``[sensor] address``) and sends
from ``[relay] bind_address``. The defaults send to the loopback, data to port 2369 and
position to 8309 (a driver on this machine set to those ports), never back into the
sensor's own port.

Latency (``relay.json`` in the run folder, live with ``clock = "host"`` only): per packet,
its arrival (the receiver thread's stamp) to its re-emission. ``all`` (the last hour's
packets) includes waiting for the rotation to complete (up to one rotation, inherent to
removing people from whole scans); ``processing`` is from the arrival of the scan's last packet to the emission of
its last, the latency the pipeline adds (decode, detect, remove, send; not the registration);
``processing_after_warmup`` is the same without the first ``WARMUP_SCANS`` scans.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import socket
import threading
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np

from .errors import ConfigError, InputError, UserError
from .hookspecs import hookimpl
from .outputs import RELAY_FILE, write_json
from .providers import Option
from .types import Frame, RemovalResult, RunContext

__all__ = [
    "RELAY_OPTIONS",
    "RELAY_FILE",
    "RelayObserver",
    "PositionForwarder",
    "latency_summary",
    "relay_loop_problem",
    "relay_problems",
    "relay_sensor_options",
    "relay_command",
]

log = logging.getLogger("dynfilter.relay")

#: relay.json's ``processing_after_warmup`` leaves out this many first scans.
WARMUP_SCANS = 10
#: The per-packet latencies are kept for the most recent this many scans (an hour at 10 Hz: 100 MB
#: of float64 for a day's 0.9 M scans would be too much); the per-scan ones for every scan.
_LATENCY_SCANS_KEPT = 36_000

RELAY_OPTIONS = (
    Option(
        "enabled",
        bool,
        False,
        "re-emit the sensor's packets with the removed returns zeroed (dynfilter relay turns it on)",
    ),
    Option("address", str, "127.0.0.1", "IPv4 address the filtered packets are sent to (where the driver listens)"),
    Option("port", int, 2369, "UDP port the filtered data packets are sent to", min=1, max=65535),
    Option(
        "position_port",
        int,
        8308,
        "UDP port the sensor's position packets arrive on (listened on at [sensor] address); 0: not forwarded",
        min=0,
        max=65535,
    ),
    Option("position_out_port", int, 8309, "UDP port the position packets are forwarded to", min=1, max=65535),
    Option("bind_address", str, "", "local IPv4 address the relay sends from (empty: the system chooses)"),
)


def _is_local(address: str) -> bool:
    """Whether packets sent to ``address`` reach this machine's own sockets (loopback or unspecified)."""
    try:
        parsed = ipaddress.ip_address(address)
    except ValueError:
        return address == "localhost"
    return parsed.is_loopback or parsed.is_unspecified


def relay_sensor_options(sensor_stage, registry) -> dict:
    """The options of the sensor whose packets are relayed: ``[sensor]``'s, or for a sensor that takes its
    LiDAR from a ``lidar`` sub-table (the rig), that table's, its sensor's defaults filled in."""
    lidar = sensor_stage.options.get("lidar")
    if not isinstance(lidar, dict) or "name" not in lidar:
        return dict(sensor_stage.options)
    try:
        declared = registry.get("sensor", lidar["name"]).provider.options
    except UserError:  # an unknown sensor there: the rig's own validation says so
        return dict(lidar)
    return {**{option.name: option.default for option in declared}, **lidar}


def relay_loop_problem(relay: dict, sensor: dict) -> tuple[str, str] | None:
    """Why the relay would feed its own output back into the process: ``(key, message)`` of the
    ``[relay]`` key to change (``None`` when it cannot). Any port it sends to (data, and position
    packets when forwarded) that is one it listens on (the sensor's data port, the position port), at an
    address that reaches that listener."""
    listen = sensor.get("address") or "0.0.0.0"
    listened = {"the sensor's data port": sensor.get("port"), "[relay] position_port": relay["position_port"] or None}
    sent = [("data", "port", relay["port"])]
    if relay["position_port"]:
        sent.append(("position", "position_out_port", relay["position_out_port"]))
    reaches = relay["address"] == listen or (_is_local(relay["address"]) and _is_local(listen))
    for what, key, out_port in sent if reaches else ():
        for where, in_port in listened.items():
            if in_port is not None and out_port == in_port:
                return key, (
                    f"sends {what} packets to {relay['address']}:{out_port}, {where}, on which dynfilter listens "
                    f"({listen}:{in_port}): they would come back in; choose another [relay] {key} or address"
                )
    return None


def relay_problems(relay: dict, sensor: dict) -> list[ConfigError]:
    """What is wrong with an enabled ``[relay]`` table for this sensor (:func:`relay_sensor_options`;
    table and key named, no file): an address that is not a dotted IPv4 address, a loop back into the
    process. Checked at validation, and again by the relay (for configs built in code). A disabled
    table is not checked: nothing reads it."""
    if not relay["enabled"]:
        return []
    problems = [
        ConfigError(f"{relay[key]!r} is not an IPv4 address (four numbers, e.g. 192.168.1.77)", table="relay", key=key)
        for key in ("address", "bind_address")
        if (key == "address" or relay[key]) and not _is_ipv4(relay[key])
    ]
    loop = relay_loop_problem(relay, sensor) if not problems else None
    if loop is not None:
        problems.append(ConfigError(loop[1], table="relay", key=loop[0]))
    return problems


def _is_ipv4(value: str) -> bool:
    try:
        ipaddress.IPv4Address(value)  # (not inet_aton, which takes "10.1" for 10.0.0.1)
    except ValueError:
        return False
    return True


def latency_summary(values_ms) -> dict:
    values = np.asarray(values_ms, dtype=np.float64)
    if values.size == 0:
        return {"count": 0}
    return {
        "count": int(values.size),
        "median_ms": float(np.median(values)),
        "p95_ms": float(np.percentile(values, 95)),
        "max_ms": float(values.max()),
    }


class PositionForwarder:
    """Position packets (the sensor's GPS/PPS status, 512 bytes on port 8308) passed on unchanged.

    A thread receives on ``listen`` and sends each packet from ``sender_ip`` (every sender
    when empty) to ``destination`` as it comes: they carry no points to filter.
    """

    def __init__(self, listen: tuple[str, int], destination: tuple[str, int], sender_ip: str, send_socket):
        self.listen, self.destination, self.sender_ip = listen, destination, sender_ip
        self._send = send_socket
        self.forwarded = 0
        self.from_others = 0
        self._stop = threading.Event()
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._socket.bind(listen)
        except OSError as error:
            self._socket.close()
            raise UserError(
                f"[relay] cannot listen for position packets on {listen[0]}:{listen[1]} ({error}); "
                f"set [relay] position_port (0: do not forward them)"
            ) from error
        self._socket.settimeout(0.25)
        self._thread = threading.Thread(target=self._forward, name="relay-position", daemon=True)
        self._thread.start()

    def _forward(self) -> None:
        while not self._stop.is_set():
            try:
                payload, (sender, _) = self._socket.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:  # closed
                return
            if self.sender_ip and sender != self.sender_ip:
                self.from_others += 1
                continue
            try:
                self._send.sendto(payload, self.destination)
                self.forwarded += 1
            except OSError as error:  # a full buffer or a vanished route must not end the run
                log.warning("relay: a position packet could not be forwarded (%s)", error)

    def close(self) -> None:
        self._stop.set()
        self._socket.close()
        self._thread.join(timeout=2.0)


class RelayObserver:
    """Each scan's packets re-emitted with its removed returns zeroed (see the module's docstring)."""

    def __init__(self, output_dir: Path, options: dict, sensor_options: dict):
        self.output_dir = Path(output_dir)
        self.options = dict(options)
        problems = relay_problems({**self.options, "enabled": True}, sensor_options)
        if problems:
            raise problems[0]
        self.destination = (self.options["address"], int(self.options["port"]))
        self.bind_address = self.options["bind_address"]
        self.sensor_listen = sensor_options.get("address") or "0.0.0.0"
        self.sensor_ip = (sensor_options.get("sensor_ip") or "").strip()
        # Arrival stamps are the host clock only for a live sensor on clock = "host".
        self.measures_latency = not sensor_options.get("path") and sensor_options.get("clock", "host") == "host"
        self.scans = self.packets = self.zeroed = self.send_errors = 0
        self.latency_all_ms: deque[np.ndarray] = deque(maxlen=_LATENCY_SCANS_KEPT)
        self.latency_processing_ms: list[float] = []
        self._socket: socket.socket | None = None
        self._position: PositionForwarder | None = None

    @hookimpl
    def dynfilter_run_started(self, run: RunContext) -> None:
        # The run's first output flush would import Open3D (the map writer's) mid-stream: seconds
        # during which no scan goes out. Imported now, before the sensor listens.
        from .open3d_loader import load_open3d

        load_open3d()
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        if self.bind_address:
            try:
                self._socket.bind((self.bind_address, 0))
            except OSError as error:
                raise UserError(f"[relay] cannot send from bind_address {self.bind_address} ({error})") from error
        if self.options["position_port"]:
            self._position = PositionForwarder(
                (self.sensor_listen, self.options["position_port"]),
                (self.destination[0], self.options["position_out_port"]),
                self.sensor_ip,
                self._socket,
            )
        log.info("relay: filtered packets to %s:%d", *self.destination)

    @hookimpl
    def dynfilter_frame_removed(self, run: RunContext, frame: Frame, removal: RemovalResult) -> None:
        # Right after removal, before the backend registers the scan: the packets need only the removal.
        source = frame.source
        if source is None or source.packets is None:
            raise InputError(
                f"[relay]: frame {frame.index} carries no packets (Frame.source.packets): the relay needs "
                f"a packet sensor such as vlp16"
            )
        if source.point_offsets is None:
            raise InputError(
                f"[relay]: frame {frame.index}'s packets are in a return mode the relay cannot filter "
                f"(dual return); set the LiDAR to strongest or last return"
            )
        data = bytearray(b"".join(source.packets))
        offsets = source.point_offsets[removal.removed]
        view = np.frombuffer(data, dtype=np.uint8)  # writable: a view of the copy, not of the frame
        view[offsets] = 0
        view[offsets + 1] = 0
        sent_at = np.empty(len(source.packets), dtype=np.float64)
        start = 0
        for number, packet in enumerate(source.packets):
            end = start + len(packet)
            try:
                self._socket.sendto(memoryview(data)[start:end], self.destination)
            except OSError as error:  # e.g. no route to a remote driver yet: counted, the run goes on
                self.send_errors += 1
                if self.send_errors in (1, 100, 10_000):
                    log.warning(
                        "relay: %d packets could not be sent to %s:%d (%s)", self.send_errors, *self.destination, error
                    )
            sent_at[number] = time.time()
            start = end
        self.scans += 1
        self.packets += len(source.packets)
        self.zeroed += len(offsets)
        if self.measures_latency and len(source.packets):
            arrivals = np.asarray(source.packet_times, dtype=np.float64)
            self.latency_all_ms.append((sent_at - arrivals) * 1000.0)
            self.latency_processing_ms.append(float(sent_at[-1] - arrivals.max()) * 1000.0)

    @hookimpl
    def dynfilter_run_finished(self, run: RunContext, summary: dict, interrupted: bool) -> None:
        if self._position is not None:
            self._position.close()
        if self._socket is not None:
            self._socket.close()
        report = self.report()
        write_json(self.output_dir / RELAY_FILE, report)
        log.info("relay: %d scans, %d packets sent, %d returns zeroed", self.scans, self.packets, self.zeroed)

    def report(self) -> dict:
        all_ms = np.concatenate(self.latency_all_ms) if self.latency_all_ms else np.empty(0)
        report = {
            "destination": f"{self.destination[0]}:{self.destination[1]}",
            "scans": self.scans,
            "data_packets_sent": self.packets - self.send_errors,
            "send_errors": self.send_errors,
            "returns_zeroed": self.zeroed,
            "position_packets_forwarded": None if self._position is None else self._position.forwarded,
            "position_packets_from_others": None if self._position is None else self._position.from_others,
        }
        if self.measures_latency:
            report["latency"] = {
                "all": latency_summary(all_ms),
                "processing": latency_summary(self.latency_processing_ms),
                # Without the start-up (the detector's first inferences, first allocations): the steady state.
                "processing_after_warmup": latency_summary(self.latency_processing_ms[WARMUP_SCANS:]),
                "warmup_scans": WARMUP_SCANS,
            }
        else:
            report["latency"] = "not measured: only a live sensor with clock = 'host' stamps packets on arrival"
        return report


def relay_command(
    config, overrides, output_dir: Path | None, max_frames: int | None, overwrite: bool, progress: bool
) -> dict:
    """``dynfilter relay``: the run with ``[relay] enabled``; rerun logging off unless the overrides set it.

    The run's outputs (map, trajectory, removed.npz, summary.json, relay.json) are written to
    its folder as for ``dynfilter run``; the recording.rrd is off by default, as its logging
    would add to every scan's latency.
    """
    from .config import PipelineConfig
    from .pipeline import run_pipeline

    if isinstance(config, PipelineConfig):  # already validated (tests, benchmarks): taken as it is, relay on
        config = replace(config, relay={**config.relay, "enabled": True})
    else:
        overrides = [*overrides, "relay.enabled=true"]
        if not any(text.startswith("rerun.") for text in overrides):
            overrides.append("rerun.enabled=false")
    summary = run_pipeline(
        config,
        output_dir=output_dir,
        max_frames=max_frames,
        overrides=overrides,
        progress=progress,
        overwrite=overwrite,
    )
    report_path = Path(summary["output_dir"]) / RELAY_FILE
    summary["relay"] = json.loads(report_path.read_text()) if report_path.is_file() else None
    return summary


def format_relay(report: dict | None) -> str:
    if not report:
        return "relay: no report"
    text = f"relay: {report['scans']} scans, {report['data_packets_sent']} packets to {report['destination']}, "
    text += f"{report['returns_zeroed']} returns zeroed"
    latency = report["latency"]
    if isinstance(latency, dict) and latency["processing"].get("count"):
        processing, every = latency["processing"], latency["all"]
        text += (
            f"\nadded latency (scan complete -> sent): median {processing['median_ms']:.1f} ms, "
            f"p95 {processing['p95_ms']:.1f} ms; packet in -> out: median {every['median_ms']:.1f} ms, "
            f"p95 {every['p95_ms']:.1f} ms"
        )
    return text
