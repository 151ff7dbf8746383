"""The pipeline loop: sensor -> detector -> removal -> backend, watched by observers.

Reads top to bottom: build the stages from a validated config, then for each
frame read it, detect, remove, register the kept points, and tell the observers
(output writer, metrics, rerun logger, any plugin's). Observers see read-only
data, so a run computes the same result whoever watches it.

With ``[pipeline] overlap = true`` (the default) and two or more cores, reading and
detection of frame k+1 run in a worker thread while frame k is removed and
registered (onnxruntime and the C++ backends release the GIL); removal and
registration stay in frame order, so the results are identical to a sequential
run. The two threads are given cores that do not overlap (:mod:`.thread_plan`).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path

import numpy as np

from . import __version__
from .backend_guard import GuardedBackend, checked_motion_prior, sensor_label
from .config import PipelineConfig, apply_overrides, load_config, resolve_planar, validate_config
from .errors import InputError, PluginError, RunTerminated, UserError
from .frame_map import FrameMap
from .outputs import METRICS_FILE, SUMMARY_FILE, open_no_follow, write_json
from .removal_stage import RemovalStage
from .run_folder import RunFolder
from .thread_plan import limit_blas_threads, thread_plan
from .types import Detection, Frame, FrameResult, GroundTruth, RemovalResult, RunContext

__all__ = ["run_pipeline", "resume_run", "Pipeline", "RemovalStage", "default_output_dir", "STAGES"]

log = logging.getLogger("dynfilter.pipeline")

#: summary.json lists the first this many frame warnings (a lossy live link warns every scan); all are counted.
MAX_REPORTED_WARNINGS = 200

#: The timed stages, in order. "register" includes the backend's own map update;
#: "map" is getting the map out of the backend for the observers (outputs, rerun), and
#: "observe" the rest of what the observers do (writing files, logging).
STAGES = ("read", "detect", "remove", "register", "map", "observe")


#: How long an interrupted run waits for the read-and-detect worker to finish its frame (seconds);
#: a slower detector is left to finish in its (daemon) thread while the run ends.
WORKER_STOP_WAIT_S = 0.2


def default_output_dir() -> Path:
    """``runs/<timestamp>``, or ``runs/<timestamp>-2`` ... when a run started in the same second."""
    base = Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate, number = base, 1
    while candidate.exists():
        number += 1
        candidate = base.with_name(f"{base.name}-{number}")
    return candidate


@dataclass
class _Prepared:
    """A frame read and detected (possibly ahead, in the worker thread)."""

    frame: Frame
    detections: list[Detection]
    timings_ms: dict[str, float]


@dataclass
class RunStats:
    frames: int = 0
    points_in: int = 0
    points_removed: int = 0
    skipped: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    warnings_total: int = 0
    timings_ms: dict = field(default_factory=lambda: defaultdict(list))

    def timing_summary(self) -> dict:
        table = {}
        for stage, values in self.timings_ms.items():
            values = np.asarray(values)
            table[stage] = {
                "median": float(np.median(values)),
                "p95": float(np.percentile(values, 95)),
                "mean": float(values.mean()),
            }
        return table


class Pipeline:
    """A configured pipeline, ready to run once."""

    def __init__(
        self,
        config: PipelineConfig,
        output_dir: Path | None = None,
        *,
        progress: bool = False,
        max_frames: int | None = None,
        spawn: bool | None = None,
        replay: dict[int, np.ndarray] | None = None,
        overwrite: bool = False,
        resuming: bool = False,
    ):
        self.config = config
        # Frames already processed by an interrupted run: their removed indices are
        # taken from it (no detection, no removal) and re-registered to rebuild the backend.
        self.replay = replay or {}
        self.output_dir = Path(output_dir or config.output.get("dir") or default_output_dir()).absolute()
        self.overwrite, self.resuming = overwrite, resuming
        self.progress = progress
        self.max_frames = max_frames
        self.spawn = config.rerun["spawn"] if spawn is None else spawn
        self.registry = config.registry
        self.sensor = config.stages["sensor"].build()
        self.threads = thread_plan(config)
        limit_blas_threads()
        detector_stage = config.stages["detector"]
        if self.threads.detector_threads is not None:
            detector_stage = replace(
                detector_stage, options={**detector_stage.options, "intra_op_threads": self.threads.detector_threads}
            )
        self.detector = detector_stage.build()
        self.removal = RemovalStage.from_config(config)
        self.planar = resolve_planar(config, getattr(self.sensor, "platform", None))
        self.backend = config.stages["backend"].build()
        self._guarded = GuardedBackend(self.backend, config.stages["backend"].entry)
        self.stats = RunStats()
        self._frame_map = FrameMap(self.backend, config.stages["backend"].entry)
        self._folder = RunFolder(self.output_dir)

    # -- the loop -----------------------------------------------------------------
    def run(self) -> dict:
        self._folder.acquire(overwrite=self.overwrite, resume=self.resuming)
        try:
            return self._run()
        finally:
            self._folder.release()

    def _run(self) -> dict:
        run = RunContext(
            output_dir=self.output_dir,
            config=self.config.resolved(),
            plugins={table: stage.entry.describe() for table, stage in self.config.stages.items()},
            current_map=self._frame_map,
            static_map=self._static_map(),
            timings_ms=self.stats.timings_ms,
        )
        observers = self._observers()
        manager = self.registry.manager
        for observer in observers:
            manager.register(observer)
        interrupted: str | None = None
        # Written now and at every flush, so a killed run can still be resumed and read.
        write_json(self.output_dir / SUMMARY_FILE, self._summary(None, running=True))
        flush_every = self.config.output["flush_every"]
        try:
            manager.hook.dynfilter_run_started(run=run)
            previous: Frame | None = None
            for prepared in self._prepared_frames():
                frame = prepared.frame
                problem = _frame_problem(frame, previous)
                if problem is not None:
                    self._skip(frame.index, problem)
                    continue
                try:
                    result = self._process(prepared, previous)
                except PluginError as error:  # a backend's garbage pose: its map is not fetched again
                    self._frame_map.poison(str(error))
                    raise
                previous = frame
                self._frame_map.new_frame()
                start = time.perf_counter()
                manager.hook.dynfilter_frame_done(run=run, result=result)
                observed_ms = (time.perf_counter() - start) * 1000.0
                self.stats.timings_ms["map"].append(self._frame_map.fetch_ms)
                self.stats.timings_ms["observe"].append(observed_ms - self._frame_map.fetch_ms)
                if flush_every and self.stats.frames % flush_every == 0:
                    write_json(self.output_dir / SUMMARY_FILE, self._summary(None, running=True))
                self._progress_update()
            if self.stats.frames == 0:
                raise InputError(
                    f"no frame could be read from {self._input_name()}{self._skips_text()}; nothing was processed"
                )
        except KeyboardInterrupt as error:
            interrupted = (
                "terminated (SIGTERM)" if isinstance(error, RunTerminated) else "interrupted by the user (Ctrl-C)"
            )
            raise
        except BaseException as error:
            interrupted = f"stopped by an error: {error}"
            raise
        finally:
            self._progress_close()
            summary = self._summary(interrupted)
            try:
                manager.hook.dynfilter_run_finished(run=run, summary=summary, interrupted=interrupted is not None)
            except Exception as error:
                if interrupted is None:
                    raise
                # The run already failed: report that error, not this follow-on one.
                _log_follow_on("while finishing the outputs of the failed run", error)
            finally:
                for observer in observers:
                    manager.unregister(observer)
                try:
                    metrics_path = self.output_dir / METRICS_FILE
                    if metrics_path.is_file() and not metrics_path.is_symlink():
                        with open_no_follow(metrics_path) as stream:
                            summary["metrics"] = json.loads(stream.read().decode("utf-8"))
                    write_json(self.output_dir / SUMMARY_FILE, summary)
                except Exception as error:
                    if interrupted is None:
                        raise
                    # E.g. the disk that stopped the run is still full: the earlier summary stays.
                    _log_follow_on("while writing the summary of the failed run", error)
                finally:
                    getattr(self.sensor, "close", lambda: None)()
            if interrupted:
                log.warning(
                    "run %s after %d frames; outputs in %s cover frames processed so far",
                    interrupted,
                    self.stats.frames,
                    self.output_dir,
                )
            elif summary["too_many_skipped"]:
                log.warning(
                    "%d of %d frames skipped (%.0f %%), more than [pipeline] max_skipped_share = %g",
                    len(summary["skipped_frames"]),
                    len(summary["skipped_frames"]) + summary["frames"],
                    100 * summary["skipped_share"],
                    self.config.pipeline["max_skipped_share"],
                )
        return summary

    def _process(self, prepared: _Prepared, previous: Frame | None) -> FrameResult:
        frame, detections, timings = prepared.frame, prepared.detections, dict(prepared.timings_ms)
        start = time.perf_counter()
        if frame.index in self.replay:
            removal = RemovalResult(self.replay[frame.index], extra={"replayed": True})
        else:
            removal = self.removal.remove(frame, detections)
        removal.removed = _checked_indices(removal.removed, len(frame.points), frame.index)
        kept = np.ones(len(frame.points), dtype=bool)
        kept[removal.removed] = False
        kept &= np.isfinite(frame.points).all(axis=1)
        timings["remove"] = (time.perf_counter() - start) * 1000.0

        start = time.perf_counter()
        motion_prior = checked_motion_prior(previous, frame, sensor_label(self.config.stages["sensor"]))
        point_times = None if frame.point_times is None else frame.point_times[kept]
        pose, report = self._guarded.register(frame, frame.points[kept], point_times, motion_prior)
        timings["register"] = (time.perf_counter() - start) * 1000.0

        for stage, value in timings.items():
            self.stats.timings_ms[stage].append(value)
        self.stats.frames += 1
        self.stats.points_in += len(frame.points)
        self.stats.points_removed += len(removal.removed)
        for warning in frame.warnings:
            self.stats.warnings_total += 1
            if len(self.stats.warnings) < MAX_REPORTED_WARNINGS:
                self.stats.warnings.append({"frame": frame.index, "warning": warning})
        return FrameResult(_read_only(frame), detections, removal, _freeze(kept), _freeze(pose), timings, report)

    def _prepared_frames(self) -> Iterator[_Prepared]:
        """Frames read and detected, in order: in this thread, or one frame ahead in a worker."""
        frames = self._limited(self.sensor.frames())
        detector = _ReplayAwareDetector(self.detector, self.replay)
        if not self.threads.overlap:
            yield from (_prepare(frame, detector, read_ms) for frame, read_ms in frames)
            return
        ahead: queue.Queue = queue.Queue(maxsize=2)
        stop = threading.Event()
        done = object()

        def work():
            try:
                for frame, read_ms in frames:
                    if stop.is_set():
                        return
                    ahead.put(_prepare(frame, detector, read_ms))
                ahead.put(done)
            except BaseException as error:  # handed to the main thread, raised there
                ahead.put(error)

        worker = threading.Thread(target=work, name="dynfilter-read-detect", daemon=True)
        worker.start()
        try:
            while True:
                item = ahead.get()
                if item is done:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            # Unblock a worker waiting on a full queue, but never wait for a busy detector:
            # an interrupted run ends now; the daemon worker ends with its frame or the process.
            deadline = time.monotonic() + WORKER_STOP_WAIT_S
            while worker.is_alive() and time.monotonic() < deadline:
                try:
                    ahead.get(timeout=0.05)
                except queue.Empty:
                    pass
            while True:
                try:
                    ahead.get_nowait()
                except queue.Empty:
                    break

    def _limited(self, frames: Iterator[Frame]) -> Iterator[tuple[Frame, float]]:
        count = 0
        while self.max_frames is None or count < self.max_frames:
            start = time.perf_counter()
            try:
                frame = next(frames)
            except StopIteration:
                return
            count += 1
            yield frame, (time.perf_counter() - start) * 1000.0

    # -- helpers ------------------------------------------------------------------
    def _observers(self) -> list:
        from .evaluation import MetricsObserver
        from .outputs import OutputWriter
        from .overview import OverviewObserver

        state = self.removal.state if self.removal.stateful else None
        observers = [OutputWriter(self.output_dir, self.config.output, removal_state=state)]
        observers.append(OverviewObserver(self.output_dir, self.config.output))  # overview.png, gt.tum
        if self.config.output["evaluate"]:
            observers.append(MetricsObserver())
        if self.config.output.get("scans") is not None:  # [output.scans]: the filtered scans, for any SLAM
            from .scans_out.observer import ScansWriter

            # First in the list: pluggy calls the last registered first, so the run's own outputs are
            # flushed at the end before the scans' bag is merged (a failed merge cannot hold them back).
            observers.insert(
                0,
                ScansWriter(
                    self.output_dir,
                    self.config.output["scans"],
                    flush_every=self.config.output["flush_every"],
                    resuming=self.resuming,
                    overwrite=self.overwrite,
                ),
            )
        if self.config.rerun["enabled"] or self.spawn:
            from .rerun_logger import RerunLogger

            observers.append(RerunLogger(self.output_dir, self.config.rerun, spawn=self.spawn))
        return observers

    def _input_name(self) -> str:
        stage = self.config.stages["sensor"]
        path = stage.options.get("path")
        return f"sensor {stage.entry.name!r}" + (f" at {path}" if path else "")

    def _skips_text(self) -> str:
        skipped = self._skipped()
        if not skipped:
            return ""
        first = skipped[0]
        return f" ({len(skipped)} frames skipped; frame {first['frame']}: {first['reason']})"

    def _skipped(self) -> list[dict]:
        skipped = list(self.stats.skipped)
        for index, reason in getattr(self.sensor, "skipped", []) or []:
            skipped.append({"frame": index, "reason": reason})
        return skipped

    def _static_map(self):
        static_map = getattr(self.sensor, "static_map", None)
        return None if static_map is None else static_map()

    def _skip(self, index: int, reason: str) -> None:
        log.warning("frame %d skipped: %s", index, reason)
        self.stats.skipped.append({"frame": index, "reason": reason})

    def _summary(self, interrupted: str | None, running: bool = False) -> dict:
        skipped = self._skipped()
        seen = len(skipped) + self.stats.frames
        share = len(skipped) / seen if seen else 0.0
        return {
            "dynfilter_version": __version__,
            "status": "running" if running else ("complete" if interrupted is None else "interrupted"),
            "complete": interrupted is None and not running,
            "interrupted": interrupted,
            "frames": self.stats.frames,
            "resumed_frames": len(self.replay),
            "points_in": self.stats.points_in,
            "points_removed": self.stats.points_removed,
            "skipped_frames": skipped,
            "skipped_share": share,
            "too_many_skipped": share > self.config.pipeline["max_skipped_share"],
            "max_frames": self.max_frames,
            "warnings": self.stats.warnings,
            "warnings_total": self.stats.warnings_total,
            "timings_ms": self.stats.timing_summary(),
            "threads": {
                "overlap": self.threads.overlap,
                "detector_threads": self.threads.detector_threads,
                "cores": self.threads.cores,
            },
            "planar": self.planar,
            **self._guarded.summary(),
            "plugins": {table: stage.entry.describe() for table, stage in self.config.stages.items()},
            "config": self.config.resolved(),
            "output_dir": str(self.output_dir),
        }

    def _progress_update(self) -> None:
        if not self.progress:
            return
        if not hasattr(self, "_bar"):
            from tqdm import tqdm

            total = len(self.sensor) if hasattr(self.sensor, "__len__") else None
            if self.max_frames is not None:
                total = self.max_frames if total is None else min(total, self.max_frames)
            self._bar = tqdm(total=total, unit="frame", desc="dynfilter run", dynamic_ncols=True)
        self._bar.update(1)

    def _progress_close(self) -> None:
        if hasattr(self, "_bar"):
            self._bar.close()


def _log_follow_on(what: str, error: Exception) -> None:
    """Log an error that followed the one that stopped the run (a traceback only for bugs or --debug)."""
    bug = not isinstance(error, UserError)
    log.error("%s: %s", what, error, exc_info=bug or log.isEnabledFor(logging.DEBUG))


class _ReplayAwareDetector:
    """Skips detection on frames whose removal is replayed from an earlier run."""

    def __init__(self, detector, replay: dict):
        self.detector, self.replay = detector, replay

    def detect(self, frame: Frame) -> list[Detection]:
        return [] if frame.index in self.replay else self.detector.detect(frame)


def _prepare(frame: Frame, detector, read_ms: float) -> _Prepared:
    start = time.perf_counter()
    detections = list(detector.detect(frame)) if frame.cameras else []
    return _Prepared(frame, detections, {"read": read_ms, "detect": (time.perf_counter() - start) * 1000.0})


def _frame_problem(frame: Frame, previous: Frame | None) -> str | None:
    """Why a frame cannot be used (then it is skipped and reported), or None."""
    points = frame.points
    if points.ndim != 2 or points.shape[1] != 3:
        return f"scan has shape {points.shape}, expected N x 3"
    if not np.isfinite(points).all(axis=1).any():
        return "empty scan (no finite points)"
    if previous is not None and not frame.timestamp > previous.timestamp:
        return (
            f"timestamp {frame.timestamp:.6f} s is not after the previous frame's "
            f"({previous.timestamp:.6f} s, frame {previous.index})"
        )
    return None


def _checked_indices(indices, count: int, frame_index: int) -> np.ndarray:
    indices = np.unique(np.asarray(indices, dtype=np.int64))
    if len(indices) and (indices[0] < 0 or indices[-1] >= count):
        raise RuntimeError(
            f"frame {frame_index}: removal returned indices outside the scan "
            f"(0..{count - 1}): min {indices[0]}, max {indices[-1]}"
        )
    return indices


def _freeze(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.setflags(write=False)
    return view


def _read_only(frame: Frame) -> Frame:
    """A view of the frame whose arrays cannot be written (observers only read)."""

    def frozen(value):
        return _freeze(value) if isinstance(value, np.ndarray) else value

    def frozen_view(view):
        # A view whose images were never decoded (no stage needed them) stays undecoded: freezing
        # it would decode both PNGs of every frame for nothing.
        if not getattr(view, "decoded", True):
            return view
        return replace(
            view, image=frozen(view.image), depth=frozen(view.depth), gt_instance_ids=frozen(view.gt_instance_ids)
        )

    cameras = [frozen_view(view) for view in frame.cameras]
    truth = frame.ground_truth
    if truth is not None:
        truth = GroundTruth(
            frozen(truth.pose), frozen(truth.point_instance_ids), dict(truth.instance_classes), truth.detections
        )
    return replace(
        frame,
        points=frozen(frame.points),
        intensity=frozen(frame.intensity),
        ring=frozen(frame.ring),
        point_times=frozen(frame.point_times),
        odometry=frozen(frame.odometry),
        cameras=cameras,
        ground_truth=truth,
    )


def resume_run(run_dir: Path | str, *, max_frames: int | None = None, progress: bool = False) -> dict:
    """Continue an interrupted run in its folder (see :mod:`dynfilter.resume`)."""
    from .resume import resume_run as resume

    return resume(run_dir, max_frames=max_frames, progress=progress)


def run_pipeline(
    config,
    output_dir: Path | str | None = None,
    max_frames: int | None = None,
    overrides=(),
    progress: bool = False,
    spawn: bool | None = None,
    *,
    overwrite: bool = False,
) -> dict:
    """Run a pipeline from a config file path or a dict of tables; returns the summary.

    When the sensor has ground truth, ``summary["metrics"]`` holds the evaluation. An
    output folder holding another run's outputs is refused unless ``overwrite`` (which
    removes dynfilter's output files there, and nothing else).
    """
    if isinstance(config, PipelineConfig):
        validated = config
    elif isinstance(config, dict):
        validated = validate_config(apply_overrides(config, overrides), overrides=overrides)
    else:
        validated = load_config(config, overrides)
    pipeline = Pipeline(
        validated,
        None if output_dir is None else Path(output_dir),
        progress=progress,
        max_frames=max_frames,
        spawn=spawn,
        overwrite=overwrite,
    )
    return pipeline.run()
