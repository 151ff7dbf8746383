"""The batch driver: lock OUT, connect to Ray, submit one task per recording, gather the records.

Recordings whose run is complete in OUT are not submitted (their record is read from their
summary); the others are submitted as Ray tasks declaring their CPUs and memory, at most
``workers`` at a time when asked. ``batch.json`` and ``batch.csv`` are rewritten as each record
arrives, so a batch that is itself killed still says what it finished.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from ..errors import UserError, note_stopped
from ..run_folder import RunFolder
from ..run_signals import held_signals
from ..thread_plan import available_cores
from .plan import Recording, plan_batch
from .report import BATCH_JSON, BATCH_PLOT, plot_batch, write_results
from .task import failed_record, record_from_summary, run_recording

__all__ = ["BatchSettings", "run_batch", "connect_ray"]

log = logging.getLogger("dynfilter.batch")

#: How long the driver tries to open a TCP connection to ``--ray HOST:PORT`` before giving up (s).
CONNECT_TIMEOUT_S = 5.0
#: How long an interrupted batch waits for its cancelled runs to flush their outputs (s).
CANCEL_WAIT_S = 20.0
#: How often the driver looks at the running recordings' summaries for the frame count (s).
PROGRESS_POLL_S = 1.0


@dataclass(frozen=True)
class BatchSettings:
    """What `dynfilter batch` was asked: the pipeline file, the INPUTs (paths or globs), OUT and how to run."""

    config: Path
    inputs: tuple
    output_dir: Path
    overrides: tuple = ()
    ray_address: str | None = None  # None: RAY_ADDRESS, else a local Ray sized to this machine's cores
    workers: int | None = None  # at most this many recordings at once (None: as many as Ray fits)
    retries: int = 2  # times a task whose worker died is run again
    max_frames: int | None = None
    progress: bool = True


def connect_ray(address: str | None) -> bool:
    """Join the cluster at ``address`` (or RAY_ADDRESS), else start a local Ray; True when started here.

    A Ray already initialised in this process (a test's, a notebook's) is used as it is.
    """
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    common = {"log_to_driver": False, "logging_level": logging.WARNING, "configure_logging": True}
    if address:
        _check_reachable(address)
        try:
            ray.init(address=address, **common)
        except (ConnectionError, RuntimeError, ValueError) as error:
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise UserError(f"--ray {address}: no Ray cluster reachable there ({first})") from None
    else:
        ray.init(num_cpus=available_cores(), include_dashboard=False, **common)
    return True


def _check_reachable(address: str) -> None:
    """A clear error in seconds for a ``HOST:PORT`` nothing listens on (Ray itself retries for minutes)."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return  # "auto", "local" and other forms Ray resolves itself
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as error:
        raise UserError(
            f"--ray {address}: no Ray cluster reachable there ({error.strerror or error}); start one with "
            f"`ray start --head --port {port}` on {host}, or leave --ray out for a local Ray"
        ) from None


def run_batch(settings: BatchSettings) -> dict:
    """Run the batch; returns ``batch.json``'s content. The config is validated before any work."""
    import ray

    out = Path(settings.output_dir).absolute()
    lock = RunFolder(out)  # one batch per OUT: the kernel releases the lock when the driver dies
    lock.acquire(resume=True)
    started_here = False
    try:
        started_here = connect_ray(settings.ray_address)
        recordings = plan_batch(
            settings.config,
            settings.inputs,
            overrides=settings.overrides,
            cluster_cpus=ray.cluster_resources().get("CPU"),
        )
        return _Batch(settings, out, recordings).run()
    finally:
        if started_here:
            ray.shutdown()
        lock.release()


class _Batch:
    def __init__(self, settings: BatchSettings, out: Path, recordings: list[Recording]):
        self.settings, self.out, self.recordings = settings, out, recordings
        self.records: dict[str, dict] = {}
        self.started = time.perf_counter()
        self.started_at = datetime.now(UTC).isoformat(timespec="seconds")

    def run(self) -> dict:
        import ray

        remote = ray.remote(run_recording)
        todo = []
        for recording in self.recordings:
            try:
                previous = recording.previous_summary(self.out)
            except UserError:  # unreadable: the task reports it as that recording's failure
                previous = None
            if previous is not None and previous.get("complete"):
                self.records[recording.name] = record_from_summary(self._job(recording), previous, None, reused=True)
            else:
                todo.append(recording)
        bar = self._bar(len(self.recordings), len(self.recordings) - len(todo))
        pending: dict = {}  # ObjectRef -> recording
        queue = list(todo)
        limit = self.settings.workers or len(queue) or 1
        try:
            while queue or pending:
                while queue and len(pending) < limit:
                    recording = queue.pop(0)
                    task = remote.options(
                        num_cpus=recording.num_cpus,
                        memory=recording.memory_mb * 1024 * 1024,
                        max_retries=self.settings.retries,
                        retry_exceptions=False,
                        name=f"dynfilter-batch {recording.name}",
                    )
                    pending[task.remote(self._job(recording))] = recording
                done, _ = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_POLL_S)
                for ref in done:
                    recording = pending.pop(ref)
                    self.records[recording.name] = self._result(ref, recording)
                    self._write()
                    if bar is not None:
                        bar.update(1)
                if bar is not None:
                    bar.set_postfix(self._progress_counts(pending.values()), refresh=True)
        except KeyboardInterrupt as stop:
            note_stopped(stop, f"while running the recordings; {BATCH_JSON} in {self.out} records how each one "
                               "stopped, and running the batch again resumes them")  # fmt: skip
            raise
        finally:
            if bar is not None:
                bar.close()
            if pending:  # an interrupted batch: each run flushes its outputs; the next invocation resumes them
                # Further Ctrl-C are dropped meanwhile: the wait is bounded, and batch.json is still written.
                with held_signals(stopping=True):
                    self._stop(pending)
                    self._report()
        return self._report()

    def _report(self) -> dict:
        """``batch.json`` and ``batch.csv`` as they stand, and ``batch.png``; returns the results."""
        results = self._write()
        plot_batch(results, self.out / BATCH_PLOT)
        return results

    def _stop(self, pending: dict) -> None:
        """Cancel the running recordings, wait for their runs to flush, and record them as they stopped."""
        import ray

        for ref in pending:
            ray.cancel(ref)  # a KeyboardInterrupt in the task: the run stops as on Ctrl-C
        ray.wait(list(pending), num_returns=len(pending), timeout=CANCEL_WAIT_S)
        for recording in pending.values():
            self.records[recording.name] = self._stopped_record(recording)

    def _stopped_record(self, recording: Recording) -> dict:
        """A cancelled recording's record, from the summary its run left (the next batch resumes it)."""
        job, reason = self._job(recording), "interrupted with the batch (Ctrl-C); the next run of the batch resumes it"
        try:
            summary = recording.previous_summary(self.out)
        except UserError as error:
            return failed_record(job, "interrupted", f"{reason}; its summary: {error}", None)
        if summary is None:
            return failed_record(job, "interrupted", f"{reason} (before its first frame)", None)
        record = record_from_summary(job, summary, None, reused=False)
        if record["status"] == "complete":
            return record
        return {**record, "error": summary.get("interrupted") or reason, "error_kind": "interrupted"}

    def _result(self, ref, recording: Recording) -> dict:
        import ray

        try:
            return ray.get(ref)
        except ray.exceptions.RayError as error:  # the worker died more often than --retries
            first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            attempts = self.settings.retries + 1
            return failed_record(
                self._job(recording),
                "worker",
                f"{type(error).__name__} after {attempts} attempt{'s' if attempts > 1 else ''}: {first_line}",
                None,
            )

    def _job(self, recording: Recording) -> dict:
        return {
            "name": recording.name,
            "input": str(recording.input),
            "table": recording.table,
            "source": str(recording.source),
            "output_dir": str(recording.output_dir(self.out)),
            "max_frames": self.settings.max_frames,
        }

    def _write(self) -> dict:
        rows = [self.records[r.name] for r in self.recordings if r.name in self.records]
        statuses = [row["status"] for row in rows]
        header = {
            "config": str(Path(self.settings.config).absolute()),
            "output_dir": str(self.out),
            "started": self.started_at,
            "wall_s": round(time.perf_counter() - self.started, 3),
            "ray_address": self.settings.ray_address or os.environ.get("RAY_ADDRESS") or "local",
            "workers": self.settings.workers,
            "retries": self.settings.retries,
            "recordings": len(self.recordings),
            "finished": len(rows),
            "complete": statuses.count("complete"),
            "failed": statuses.count("failed"),
            "reused": sum(bool(row["reused"]) for row in rows),
            "frames": sum(row["frames"] for row in rows),
        }
        results = {"batch": header, "recordings": rows}
        write_results(self.out, results)
        return results

    def _bar(self, total: int, initial: int):
        if not self.settings.progress:
            return None
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, unit="recording", desc="dynfilter batch", dynamic_ncols=True)

    def _progress_counts(self, running) -> dict:
        """Frames done (finished recordings, and running ones from their last flushed summary)."""
        frames = sum(row["frames"] for row in self.records.values())
        for recording in running:
            try:
                summary = recording.previous_summary(self.out)
            except UserError:  # being replaced right now: counted at the next poll
                summary = None
            frames += (summary or {}).get("frames", 0)
        failed = sum(row["status"] == "failed" for row in self.records.values())
        return {"frames": frames, "failed": failed}
