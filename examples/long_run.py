"""Long and faulty runs: memory and robustness of dynfilter over thousands of frames.

Two runs, each reporting frames, skipped frames, flagged frames, peak RSS and time,
with the RSS sampled every ``--sample-every`` frames into a JSON file (rewritten as
the run goes, so an unfinished run still leaves its figures) and a PNG plot:

``simulated``
    the ``simulated-corridor`` preset ``long`` (back and forth along the corridor,
    three people standing, three walking), ``--frames`` frames (default 10000),
    backend ``kiss-icp`` (or ``--backend simple-icp``), rerun off. With
    ``--render-images`` the camera is rendered and people are removed by the
    ``ground-truth`` detector + ``frustum`` removal, as in the paper's pipeline; that
    costs ~0.5 s of rendering per frame (about 1.5 h for 10,000 frames on 2 cores).
    Without it (the default) the frames are LiDAR-only and the people's points are
    removed by their ground-truth instance ids (the ``ground-truth-ids`` removal this
    script registers: an oracle, so the run exercises sensor, removal bookkeeping,
    backend and outputs at full length without the cost of rendering).
    After the run: is RSS flat after frame 1,000 (least-squares slope of RSS over the
    later samples, MB per 1,000 frames)?

``loopback``
    a live VLP-16 over the loopback: a sender thread streams real VLP-16 packets of
    a simulated room to 127.0.0.1 with ``--loss`` random packet loss, stops for
    ``--pause`` s after ``--pause-after`` s and restarts, while ``dynfilter``'s
    pipeline reads the ``vlp16`` sensor live on that port; the run ends on the
    sensor's idle timeout. Reports the frames flagged with packet loss.

    python examples/long_run.py simulated --frames 10000
    python examples/long_run.py simulated --frames 2000 --render-images
    python examples/long_run.py loopback --seconds 60 --loss 0.07
    python examples/long_run.py plot bench_results/long_run_simulated.json
"""

from __future__ import annotations

import argparse
import json
import resource
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from dynfilter import Provider, hookimpl
from dynfilter.config import validate_config
from dynfilter.pipeline import Pipeline
from dynfilter.plugins import Registry, plugin_manager
from dynfilter.types import STATIC_ID, RemovalResult

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_io import write_summary  # noqa: E402  (beside this script: the one way results are written)

RESULTS = Path(__file__).resolve().parents[1] / "bench_results"


# -- the oracle removal (LiDAR-only simulated frames) --------------------------------------------


class GroundTruthIdRemoval:
    """Removes the points whose ground-truth instance is one of ``classes`` (an oracle for benchmarks)."""

    def __init__(self, classes=("person",)):
        self.classes = set(classes)

    def remove(self, frame, detections) -> RemovalResult:
        truth = frame.ground_truth
        if truth is None or truth.point_instance_ids is None:
            return RemovalResult.nothing()
        wanted = [i for i, name in truth.instance_classes.items() if name in self.classes and i != STATIC_ID]
        return RemovalResult(np.flatnonzero(np.isin(truth.point_instance_ids, wanted)).astype(np.int64))


class _OraclePlugin:
    @hookimpl
    def dynfilter_providers(self):
        return [
            Provider(
                "removal",
                "ground-truth-ids",
                GroundTruthIdRemoval,
                "oracle: remove the points of ground-truth people (benchmarks only)",
            )
        ]


# -- memory sampling ------------------------------------------------------------------------------


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MB (getrusage: kB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class MemorySampler:
    """Observer: RSS (psutil) every ``every`` frames, written to ``path`` as JSON as it goes."""

    def __init__(self, path: Path, every: int, meta: dict, flat_after: int = 1000):
        self.path, self.every, self.meta = Path(path), int(every), dict(meta)
        self.flat_after = int(flat_after)
        self.process = psutil.Process()
        self.samples: list[dict] = []
        self.frames = 0
        self.start = time.perf_counter()
        self.flagged = 0
        self._sample(frame=0)

    def _sample(self, frame: int, after_run: bool = False) -> None:
        self.samples.append(
            {
                "frame": frame,
                "rss_mb": self.process.memory_info().rss / 2**20,
                "peak_rss_mb": peak_rss_mb(),
                "elapsed_s": time.perf_counter() - self.start,
                "after_run": after_run,
            }
        )

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        self.frames += 1
        if any(w.startswith("packet loss") for w in result.frame.warnings):
            self.flagged += 1
        if self.frames % self.every == 0:
            self._sample(self.frames)
            self.write(status="running")

    def write(self, status: str, **extra) -> dict:
        report = {
            **self.meta,
            "status": status,
            "frames": self.frames,
            "flagged_frames": self.flagged,
            "elapsed_s": time.perf_counter() - self.start,
            "peak_rss_mb": peak_rss_mb(),
            **flatness(self.samples, self.flat_after),
            **extra,
            "samples": self.samples,
        }
        write_summary(self.path, report)  # through a temporary file: a killed run leaves a whole report
        return report


def flatness(samples: list[dict], after: int = 1000) -> dict:
    """RSS growth after frame ``after``: slope of a least-squares line (MB per 1,000 frames) and the range."""
    later = [s for s in samples if s["frame"] >= after and not s.get("after_run")]
    if len(later) < 3:
        return {
            "rss_flat_after": after,
            "rss_slope_mb_per_1000_frames": None,
            "rss_range_after_mb": None,
            "rss_flat": None,
        }
    frames = np.array([s["frame"] for s in later], dtype=float)
    rss = np.array([s["rss_mb"] for s in later])
    slope = float(np.polyfit(frames, rss, 1)[0] * 1000.0)
    spread = float(rss.max() - rss.min())
    # Flat: less than 5 MB per 1,000 frames (50 MB over 10,000 frames, on a process of ~1 GB).
    return {
        "rss_flat_after": after,
        "rss_slope_mb_per_1000_frames": slope,
        "rss_range_after_mb": spread,
        "rss_flat": bool(abs(slope) < 5.0),
    }


def plot(report_path: Path) -> Path:
    """A PNG beside the JSON: RSS over frames (and the peak)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    report = json.loads(Path(report_path).read_text())
    samples = report["samples"]
    frames = [s["frame"] for s in samples]
    figure, axis = plt.subplots(figsize=(8, 4))
    axis.plot(frames, [s["rss_mb"] for s in samples], label="RSS")
    axis.plot(frames, [s["peak_rss_mb"] for s in samples], "--", label="peak RSS")
    axis.set_xlabel("frame")
    axis.set_ylabel("MB")
    slope = report.get("rss_slope_mb_per_1000_frames")
    axis.set_title(
        f"{report['run']}: {report['frames']} frames, peak {report['peak_rss_mb']:.0f} MB"
        + ("" if slope is None else f", slope after frame {report['rss_flat_after']}: {slope:+.2f} MB/1000 frames")
    )
    axis.set_ylim(bottom=0)
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    out = Path(report_path).with_suffix(".png")
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out


def _registry(*extra) -> Registry:
    manager = plugin_manager()
    manager.register(_OraclePlugin(), name="long-run-oracle")
    for plugin in extra:
        manager.register(plugin)
    return Registry(manager)


def _run(
    config: dict, output_dir: Path, report_path: Path, every: int, meta: dict, flat_after: int = 1000
) -> tuple[dict, dict, Pipeline]:
    registry = _registry()
    sampler = MemorySampler(report_path, every, meta, flat_after)
    registry.manager.register(sampler)
    validated = validate_config(config, registry=registry)
    pipeline = Pipeline(validated, output_dir)
    status = "complete"
    try:
        summary = pipeline.run()
    except KeyboardInterrupt:
        status = "interrupted"
        summary = json.loads((Path(output_dir) / "summary.json").read_text())
    finally:
        registry.manager.unregister(sampler)
    sampler._sample(sampler.frames, after_run=True)  # once the run has let go of its sensor and backend
    report = sampler.write(
        status=status,
        skipped_frames=len(summary["skipped_frames"]),
        skipped=summary["skipped_frames"][:20],
        summary_frames=summary["frames"],
        timings_ms=summary["timings_ms"],
    )
    plot(report_path)
    return report, summary, pipeline


# -- (a) the long simulated run -------------------------------------------------------------------


def simulated_config(
    frames: int, backend: str = "kiss-icp", render_images: bool = False, flush_every: int = 10
) -> dict:
    """The long simulated run's config (see the module docstring for the two removal set-ups)."""
    if render_images:
        detector, removal = {"name": "ground-truth"}, {"name": "frustum"}
    else:
        detector, removal = {"name": "none"}, {"name": "ground-truth-ids"}
    return {
        "sensor": {
            "name": "simulated-corridor",
            "preset": "long",
            "frames": int(frames),
            "render_images": bool(render_images),
        },
        "detector": detector,
        "removal": removal,
        "backend": {"name": backend},
        "output": {"flush_every": flush_every},
        "rerun": {"enabled": False},
    }


def run_simulated(
    frames: int,
    output_dir: Path,
    report_path: Path,
    *,
    backend: str = "kiss-icp",
    render_images: bool = False,
    every: int = 100,
) -> dict:
    config = simulated_config(frames, backend, render_images)
    meta = {
        "run": "simulated",
        "requested_frames": frames,
        "backend": backend,
        "render_images": render_images,
        "removal": config["removal"]["name"],
        "sample_every": every,
    }
    report, _, _ = _run(config, output_dir, report_path, every, meta)
    return report


# -- (b) the live VLP-16 over the loopback --------------------------------------------------------


def wait_until_bound(port: int, timeout: float = 60.0) -> bool:
    """Wait until someone listens on UDP ``127.0.0.1:port`` (then our own bind attempt fails)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return True
        time.sleep(0.05)
    return False


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class LossyLoopbackSender(threading.Thread):
    """Streams simulated VLP-16 rotations to 127.0.0.1 with random packet loss and a pause.

    ``seconds`` of LiDAR time at 600 rpm (10 scans/s), sent at ``speed`` x real time;
    ``loss`` of the packets are dropped at random; from ``pause_after`` seconds on the
    link is silent for ``pause`` seconds (the LiDAR keeps spinning: that window's
    packets are never sent, so the packets' own timestamps jump), then the stream
    goes on. Waits until the port is bound before sending.
    """

    def __init__(
        self,
        port: int,
        seconds: float,
        loss: float = 0.07,
        pause_after: float | None = None,
        pause: float = 3.0,
        seed: int = 0,
        speed: float = 1.0,
    ):
        super().__init__(name="vlp16-loopback-sender", daemon=True)
        self.port, self.seconds, self.loss = port, seconds, loss
        self.pause_after, self.pause, self.speed = pause_after, pause, speed
        self.rng = np.random.default_rng(seed)
        self.sent = self.dropped = self.paused_packets = 0
        self.error: BaseException | None = None

    def _packets(self) -> list:
        """``(time s, payload)`` of every packet of the stream (encoded 10 rotations at a time)."""
        from dynfilter_sensors import velodyne_packets as vp

        rotations = max(1, int(round(self.seconds * 10)))
        packets = []
        for start in range(0, rotations, 10):
            packets += vp.simulated_packets(
                min(10, rotations - start), 600.0, start_time_us=1_000_000.0 + start * 100_000.0
            )
        return packets

    def run(self) -> None:
        from dynfilter_sensors import velodyne_packets as vp

        try:
            packets = self._packets()
            if not wait_until_bound(self.port):
                raise RuntimeError(f"nobody listened on 127.0.0.1:{self.port}")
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
        except BaseException as error:  # reported by the caller
            self.error = error


def loopback_config(port: int, idle_timeout: float, backend: str = "kiss-icp") -> dict:
    return {
        "sensor": {
            "name": "vlp16",
            "address": "127.0.0.1",
            "port": port,
            "start_timeout": 60.0,
            "idle_timeout": idle_timeout,
        },
        "detector": {"name": "none"},
        "removal": {"name": "none"},
        "backend": {"name": backend},
        "output": {"flush_every": 10},
        "rerun": {"enabled": False},
    }


def run_loopback(
    seconds: float,
    output_dir: Path,
    report_path: Path,
    *,
    loss: float = 0.07,
    pause_after: float | None = None,
    pause: float = 3.0,
    idle_timeout: float | None = None,
    backend: str = "kiss-icp",
    every: int = 50,
    speed: float = 1.0,
    seed: int = 0,
) -> dict:
    """The live-LiDAR run; ``idle_timeout`` defaults to the pause + 2 s, so the run rides out the pause."""
    port = free_udp_port()
    idle = idle_timeout if idle_timeout is not None else (pause / max(speed, 1e-9) + 2.0 if pause_after else 2.0)
    sender = LossyLoopbackSender(port, seconds, loss, pause_after, pause, seed, speed)
    sender.start()
    meta = {
        "run": "loopback",
        "seconds": seconds,
        "loss": loss,
        "pause_after_s": pause_after,
        "pause_s": pause,
        "idle_timeout_s": idle,
        "backend": backend,
        "sample_every": every,
        "speed": speed,
    }
    started = time.perf_counter()
    # 10 scans/s: a minute is ~600 scans, so "flat" is judged after scan 100.
    report, summary, pipeline = _run(
        loopback_config(port, idle, backend), output_dir, report_path, every, meta, flat_after=100
    )
    sender.join(timeout=30)
    sensor = pipeline.sensor
    loss_warnings = [w for w in summary["warnings"] if w["warning"].startswith("packet loss")]
    extra = {
        "wall_s": time.perf_counter() - started,
        "packets_sent": sender.sent,
        "packets_dropped_by_sender": sender.dropped,
        "packets_in_pause": sender.paused_packets,
        "packets_received": sensor.packets_received,
        "packets_lost_counted": sensor.packets_lost,
        "flagged": loss_warnings[:20],  # examples; the count is the sampler's flagged_frames
        "sender_error": None if sender.error is None else repr(sender.error),
        "complete": summary["complete"],
    }
    report = {**report, **extra}
    write_summary(report_path, report)
    plot(report_path)
    return report


def _print(report: dict) -> None:
    keys = (
        "run",
        "status",
        "frames",
        "skipped_frames",
        "flagged_frames",
        "peak_rss_mb",
        "elapsed_s",
        "rss_slope_mb_per_1000_frames",
        "rss_range_after_mb",
        "rss_flat",
        "packets_sent",
        "packets_dropped_by_sender",
        "packets_in_pause",
        "packets_received",
        "packets_lost_counted",
    )
    for key in keys:
        if key in report:
            value = report[key]
            print(f"{key:<32}{value:.1f}" if isinstance(value, float) else f"{key:<32}{value}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    simulated = commands.add_parser("simulated", help="the long simulated run")
    simulated.add_argument("--frames", type=int, default=10000)
    simulated.add_argument("--backend", default="kiss-icp", choices=("kiss-icp", "simple-icp"))
    simulated.add_argument(
        "--render-images", action="store_true", help="render the camera; ground-truth detector + frustum removal (slow)"
    )
    simulated.add_argument("--sample-every", type=int, default=100)
    loopback = commands.add_parser("loopback", help="the live VLP-16 over the loopback")
    loopback.add_argument("--seconds", type=float, default=60.0, help="LiDAR time streamed")
    loopback.add_argument("--loss", type=float, default=0.07)
    loopback.add_argument("--pause-after", type=float, default=20.0)
    loopback.add_argument("--pause", type=float, default=3.0)
    loopback.add_argument("--backend", default="kiss-icp", choices=("kiss-icp", "simple-icp"))
    loopback.add_argument("--sample-every", type=int, default=50)
    for sub in (simulated, loopback):
        sub.add_argument("--out", type=Path, help="report JSON (default bench_results/long_run_<run>.json)")
        sub.add_argument("--output-dir", type=Path, help="the run folder (default: a temporary folder)")
    plotting = commands.add_parser("plot", help="(re)draw the PNG of a report")
    plotting.add_argument("report", type=Path)
    args = parser.parse_args(argv)

    if args.command == "plot":
        print(plot(args.report))
        return
    out = args.out or RESULTS / f"long_run_{args.command}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="dynfilter-long-run-") as scratch:
        output_dir = args.output_dir or Path(scratch) / "run"
        if args.command == "simulated":
            report = run_simulated(
                args.frames,
                output_dir,
                out,
                backend=args.backend,
                render_images=args.render_images,
                every=args.sample_every,
            )
        else:
            report = run_loopback(
                args.seconds,
                output_dir,
                out,
                loss=args.loss,
                pause_after=args.pause_after,
                pause=args.pause,
                backend=args.backend,
                every=args.sample_every,
            )
    _print(report)
    print(f"report: {out} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
