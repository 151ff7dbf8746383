"""The ``run`` driver: a recording (or a live sensor) through the engine, into a run folder.

:class:`Pipeline.run` reads as its verbs: lock the folder, start the observers, then
for every frame read (and detect, one frame ahead in a worker thread with ``[pipeline]
overlap``, :mod:`.overlap`), ``step`` the engine (:mod:`.engine`: remove, tell the
observers of ``dynfilter_frame_removed``, prior, register), tell the observers; finish
the observers and write the summary, also when the run was interrupted. The engine
computes; this driver owns files, threads, signals, progress and the summary. Observers
see read-only data, so a run computes the same result whoever watches it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from datetime import datetime
from pathlib import Path

import numpy as np

from .backend_guard import sensor_label
from .config import PipelineConfig, apply_overrides, load_config, resolve_planar, validate_config
from .engine import Engine, EngineState, UnusableFrame
from .errors import CorruptFrame, InputError, PluginError, RunTerminated, UserError, note_stopped
from .frame_map import FrameMap
from .frame_source import FrameSource
from .observers import RunObservers, log_follow_on
from .outputs import SUMMARY_FILE, write_json
from .overlap import Prepared, prepared_frames
from .removal.stage import RemovalStage
from .run_folder import RunFolder
from .run_signals import held_signals
from .run_summary import STAGES, RunStats
from .thread_plan import limit_blas_threads, thread_plan
from .types import RunContext

__all__ = ["run_pipeline", "resume_run", "Pipeline", "default_output_dir", "STAGES"]

log = logging.getLogger("dynfilter.pipeline")


def default_output_dir() -> Path:
    """``runs/<timestamp>``, or ``runs/<timestamp>-2`` ... when a run started in the same second."""
    base = Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate, number = base, 1
    while candidate.exists():
        number += 1
        candidate = base.with_name(f"{base.name}-{number}")
    return candidate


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
        self._scans_path: Path | None = None  # the filtered scans written for other SLAM systems
        if config.output.get("scans") is not None:  # refused now, not at the first frame, models loaded
            from .scans_out.observer import check_scans_target

            bag = getattr(self.sensor, "recording_bag", None)
            try:
                self._scans_path = check_scans_target(
                    config.output["scans"],
                    self.output_dir,
                    None if bag is None else Path(bag),
                    resuming=resuming,
                    overwrite=overwrite,
                )
            except UserError as error:  # named by the config it came from (its [output.scans] table)
                raise UserError(str(error) if config.source == "<dict>" else f"{config.source}: {error}") from None
        self.frame_source = FrameSource(
            self.sensor,
            on_corrupt_frame=config.pipeline["on_corrupt_frame"],
            max_frames=max_frames,
            name=self._input_name(),
        )
        self.threads = thread_plan(config)
        limit_blas_threads()
        detector_stage = config.stages["detector"]
        if self.threads.detector_threads is not None:
            detector_stage = replace(
                detector_stage, options={**detector_stage.options, "intra_op_threads": self.threads.detector_threads}
            )
        self.removal = RemovalStage.from_config(config)
        self.planar = resolve_planar(config, getattr(self.sensor, "platform", None))
        backend_stage = config.stages["backend"]
        self.backend = backend_stage.build()
        self.engine = Engine(
            self.backend,
            detector=detector_stage.build(),
            removal=self.removal,
            backend_entry=backend_stage.entry,
            sensor_label=sensor_label(config.stages["sensor"]),
            replay=self.replay,
        )
        self.stats = RunStats()
        self._frame_map = FrameMap(self.backend, backend_stage.entry)
        self._folder = RunFolder(self.output_dir)
        self._metrics = None
        self._final_summary: dict = {}

    # -- the verbs ------------------------------------------------------------------
    def run(self) -> dict:
        """Process every frame; returns the summary (also written to ``summary.json``)."""
        self._folder.acquire(overwrite=self.overwrite, resume=self.resuming)
        try:
            run = self._run_context()
            self._write_summary(None, running=True)  # a killed run can still be resumed and read
            with self._observed(run) as observers:
                self._process_frames(run, observers)
            return self._final_summary
        finally:
            self._folder.release()

    @contextmanager
    def _observed(self, run: RunContext) -> Iterator[RunObservers]:
        """The run's observers, started on entry and finished on exit, also when the run fails or is
        interrupted (then with the reason); the final summary is ``self._final_summary``."""
        observers = RunObservers(self._observers(), self.registry)
        interrupted: str | None = None
        try:
            observers.started(run)
            yield observers
        except BaseException as error:
            interrupted = _interruption(error)
            if isinstance(error, KeyboardInterrupt):
                note_stopped(error, self._stopped_outputs())
            raise
        finally:
            with held_signals(stopping=True):  # the outputs are written whole, whatever else arrives
                self._final_summary = self._finish(run, observers, interrupted)

    def _stopped_outputs(self) -> str:
        """What the outputs of a run stopped by a signal cover, in the command line's last line."""
        frames = self.stats.frames
        outputs = f"the outputs in {self.output_dir}"
        if self._scans_path is not None:
            outputs += f" and the filtered scans in {self._scans_path}"
        return f"after {frames} frame{'' if frames == 1 else 's'}; {outputs} cover them"

    def _process_frames(self, run: RunContext, observers: RunObservers) -> None:
        state = EngineState()
        flush_every = self.config.output["flush_every"]
        removal_observed_ms = [0.0]  # this frame's time in dynfilter_frame_removed, counted as "observe"

        def frame_removed(frame, removal) -> None:
            start = time.perf_counter()
            observers.frame_removed(run, frame, removal)
            removal_observed_ms[0] = (time.perf_counter() - start) * 1000.0

        on_removed = frame_removed if observers.watch_removal else None
        passed = time.perf_counter()
        prepared_frames = self._prepared_frames()
        try:
            for prepared in prepared_frames:
                removal_observed_ms[0] = 0.0
                try:
                    if prepared.corrupt is not None:
                        raise prepared.corrupt
                    result = self.engine.step(prepared.frame, state, prepared.detections, on_removed)
                except UnusableFrame as unusable:
                    self._skip(unusable.index, unusable.reason)
                    continue
                except CorruptFrame as corrupt:  # an image decoded on first use (detection, removal) was damaged
                    self.frame_source.corrupt(corrupt)
                    continue
                except PluginError as error:  # a backend's garbage pose: its map is not fetched again
                    self._frame_map.poison(str(error))
                    raise
                result = replace(result, timings_ms={**prepared.timings_ms, **result.timings_ms})
                # Counted and handed to every observer, or neither: a Ctrl-C waits for the hand-over.
                with held_signals():
                    self.stats.count(result, result.timings_ms)
                    self._frame_map.new_frame()
                    start = time.perf_counter()
                    observers.frame_done(run, result)
                    observed_ms = (time.perf_counter() - start) * 1000.0
                self.stats.timings_ms["map"].append(self._frame_map.fetch_ms)
                self.stats.timings_ms["observe"].append(observed_ms - self._frame_map.fetch_ms + removal_observed_ms[0])
                if flush_every and self.stats.frames % flush_every == 0:
                    self._write_summary(None, running=True)
                self._progress_update()
                now = time.perf_counter()
                self.stats.frame_wall_ms.append((now - passed) * 1000.0)
                passed = now
        finally:
            # The reading worker stopped here, not whenever the garbage collector closes the generator
            # (where a further Ctrl-C would print "Exception ignored in ...").
            with held_signals(stopping=True):
                prepared_frames.close()
        if self.stats.frames == 0:
            raise InputError(
                f"no frame could be read from {self._input_name()}{self._skips_text()}; nothing was processed"
            )

    def _finish(self, run: RunContext, observers: RunObservers, interrupted: str | None) -> dict:
        """Close the progress bar, finish the observers, write the summary, close the sensor; log the outcome.

        After a failure, an error while finishing is logged (the first error is the one raised).
        """
        self._progress_close()
        summary = self._summary(interrupted)
        started = time.perf_counter()
        try:
            observers.finished(run, summary, interrupted is not None)
            self.stats.finish_s = time.perf_counter() - started
            summary["throughput"] = self.stats.throughput()
        except Exception as error:
            if interrupted is None:
                # The outputs' last write failed (a full disk): the summary written below must not say
                # complete, or --resume and batch would take the run as done.
                summary = self._summary(f"stopped by an error while writing the outputs: {error}")
                raise
            # The run already failed: report that error, not this follow-on one.
            log_follow_on("while finishing the outputs of the failed run", error)
        finally:
            try:
                if self._metrics is not None and self._metrics.metrics:
                    summary["metrics"] = self._metrics.metrics
                self._write_summary_dict(summary)
            except Exception as error:
                if summary["complete"]:  # (not after a failure of the run or of its outputs' last write)
                    raise
                # E.g. the disk that stopped the run (or its outputs) is still full: the earlier summary
                # stays, and the first error is the one raised.
                log_follow_on("while writing the summary of the failed run", error)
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

    # -- reading --------------------------------------------------------------------
    def _prepared_frames(self) -> Iterator[Prepared]:
        return prepared_frames(iter(self.frame_source), self.engine.detect, overlap=self.threads.overlap)

    # -- helpers ------------------------------------------------------------------
    def _run_context(self) -> RunContext:
        return RunContext(
            output_dir=self.output_dir,
            config=self.config.resolved(),
            plugins={table: stage.entry.describe() for table, stage in self.config.stages.items()},
            current_map=self._frame_map,
            static_map=self._static_map(),
            timings_ms=self.stats.timings_ms,
        )

    def _observers(self) -> list:
        from .evaluation import MetricsObserver
        from .outputs import OutputWriter
        from .overview import OverviewObserver

        state = self.removal.state if self.removal.stateful else None
        observers = [OutputWriter(self.output_dir, self.config.output, removal_state=state)]
        observers.append(OverviewObserver(self.output_dir, self.config.output))  # overview.png, gt.tum
        if self.config.output["evaluate"]:
            self._metrics = MetricsObserver()
            observers.append(self._metrics)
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
        if self.config.relay["enabled"]:
            from .relay import RelayObserver, relay_sensor_options

            # Last registered, first called (pluggy): packets go out before any file is written.
            sensor = relay_sensor_options(self.config.stages["sensor"], self.registry)
            observers.append(RelayObserver(self.output_dir, self.config.relay, sensor))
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
        for index, reason in self.frame_source.skipped:
            skipped.append({"frame": index, "reason": reason})
        return skipped

    def _static_map(self):
        static_map = getattr(self.sensor, "static_map", None)
        return None if static_map is None else static_map()

    def _skip(self, index: int, reason: str) -> None:
        log.warning("frame %d skipped: %s", index, reason)
        self.stats.skipped.append({"frame": index, "reason": reason})

    def _summary(self, interrupted: str | None, running: bool = False) -> dict:
        status = "running" if running else ("complete" if interrupted is None else "interrupted")
        return {
            **self.stats.summary(
                skipped=self._skipped(),
                status=status,
                interrupted=interrupted,
                max_skipped_share=self.config.pipeline["max_skipped_share"],
            ),
            "resumed_frames": len(self.replay),
            "max_frames": self.max_frames,
            "threads": {
                "overlap": self.threads.overlap,
                "detector_threads": self.threads.detector_threads,
                "cores": self.threads.cores,
            },
            "planar": self.planar,
            **self.engine.backend.summary(),
            "plugins": {table: stage.entry.describe() for table, stage in self.config.stages.items()},
            "config": self.config.resolved(),
            "output_dir": str(self.output_dir),
        }

    def _write_summary(self, interrupted: str | None, running: bool = False) -> None:
        self._write_summary_dict(self._summary(interrupted, running=running))

    def _write_summary_dict(self, summary: dict) -> None:
        write_json(self.output_dir / SUMMARY_FILE, summary)

    def _progress_update(self) -> None:
        if not self.progress:
            return
        if not hasattr(self, "_bar"):
            from tqdm import tqdm

            total = len(self.frame_source) if hasattr(self.sensor, "__len__") else self.max_frames
            self._bar = tqdm(total=total, unit="frame", desc="dynfilter run", dynamic_ncols=True)
        self._bar.update(1)

    def _progress_close(self) -> None:
        if hasattr(self, "_bar"):
            self._bar.close()


def _interruption(error: BaseException) -> str:
    """How an exception ended the run, in the words of summary.json's ``interrupted``."""
    if isinstance(error, RunTerminated):
        return "terminated (SIGTERM)"
    if isinstance(error, KeyboardInterrupt):
        return "interrupted by the user (Ctrl-C)"
    return f"stopped by an error: {error}"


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
