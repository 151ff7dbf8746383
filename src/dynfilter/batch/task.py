"""The work of one Ray task: one recording's run, started afresh or resumed, reported as a record.

A run's own failure (a corrupt recording, a bug) is caught here and returned as a failed record,
so Ray never retries it: running it again would fail the same way. Ray retries only a task whose
worker died (SIGKILL, out of memory); the retry finds the killed run's flushed outputs in its
folder and resumes it (``dynfilter run --resume``), so the frames already done are not detected again.
"""

from __future__ import annotations

import time
import traceback
from pathlib import Path

from ..errors import PluginError, UserError
from ..outputs import SUMMARY_FILE
from ..run_folder import read_summary

__all__ = ["run_recording", "record_from_summary", "failed_record"]


def run_recording(job: dict) -> dict:
    """Run ``job`` (name, input, table, source, output_dir, max_frames) to the end; the recording's record.

    Resumes when the folder holds an incomplete run that processed frames (an earlier attempt
    killed or interrupted: its own config, as ``dynfilter run --resume``); a run that failed before
    its first frame is started again from the batch's config (its files replaced); otherwise the
    run starts. Never raises for the run's own errors.
    """
    from ..config import validate_config
    from ..pipeline import resume_run, run_pipeline

    output_dir = Path(job["output_dir"])
    start = time.perf_counter()
    try:
        summary_path = output_dir / SUMMARY_FILE
        previous = read_summary(summary_path) if summary_path.is_file() else None
        if previous is not None and previous.get("complete"):  # finished since the driver looked
            return record_from_summary(job, previous, time.perf_counter() - start, reused=True)
        if previous is not None and previous.get("frames", 0) > 0:
            summary = resume_run(output_dir, max_frames=job["max_frames"])
        else:
            source = Path(job["source"])  # validated again here: a config holds this process's plugin registry
            config = validate_config(job["table"], source=source, base_dir=source.parent)
            summary = run_pipeline(config, output_dir, max_frames=job["max_frames"], overwrite=previous is not None)
    except UserError as error:
        kind = "plugin" if isinstance(error, PluginError) else "input"
        return _failed_run(job, kind, str(error), time.perf_counter() - start)
    except Exception as error:  # noqa: BLE001 -- a bug in a stage: recorded, and the batch goes on
        lines = traceback.format_exception(error)
        text = f"{type(error).__name__}: {error}\n{''.join(lines[-4:])}".strip()
        return _failed_run(job, "bug", text, time.perf_counter() - start)
    return record_from_summary(job, summary, time.perf_counter() - start, reused=False)


def _failed_run(job: dict, kind: str, error: str, wall_s: float) -> dict:
    """A failed run's record: its figures so far from the summary it left, if it left one."""
    try:
        summary = read_summary(Path(job["output_dir"]) / SUMMARY_FILE)
    except UserError:  # none (the run failed before its first write) or unreadable
        return failed_record(job, kind, error, wall_s)
    return {**record_from_summary(job, summary, wall_s, reused=False), "status": "failed", "error": error,
            "error_kind": kind}  # fmt: skip


def record_from_summary(job: dict, summary: dict, wall_s: float | None, *, reused: bool) -> dict:
    """A recording's row in ``batch.json`` from its run's ``summary.json``."""
    timings = summary.get("timings_ms") or {}
    ms_per_frame = {stage: round(values["mean"], 3) for stage, values in timings.items()}
    points_in = summary.get("points_in", 0)
    return {
        **_identity(job),
        "status": "complete" if summary.get("complete") else "failed",
        "reused": reused,
        "frames": summary.get("frames", 0),
        "resumed_frames": summary.get("resumed_frames", 0),
        "skipped_frames": len(summary.get("skipped_frames") or []),
        "too_many_skipped": bool(summary.get("too_many_skipped")),
        "points_in": points_in,
        "points_removed": summary.get("points_removed", 0),
        "removed_share": summary.get("points_removed", 0) / points_in if points_in else 0.0,
        "ms_per_frame": ms_per_frame,
        "ms_per_frame_total": round(sum(ms_per_frame.values()), 3),
        "wall_s": None if wall_s is None else round(wall_s, 3),
        "metrics": summary.get("metrics"),
        "error": None if summary.get("complete") else summary.get("interrupted"),
        "error_kind": None if summary.get("complete") else "interrupted",
    }


def failed_record(job: dict, kind: str, error: str, wall_s: float | None) -> dict:
    """A recording whose run failed: ``kind`` is ``input`` (a user error: a corrupt or unreadable
    recording), ``plugin`` (a plugin returned unusable data, e.g. a backend's non-rigid pose),
    ``bug`` (an exception in dynfilter or a plugin) or ``worker`` (the worker died more often
    than ``--retries``)."""
    return {
        **_identity(job),
        "status": "failed",
        "reused": False,
        "frames": 0,
        "resumed_frames": 0,
        "skipped_frames": 0,
        "too_many_skipped": False,
        "points_in": 0,
        "points_removed": 0,
        "removed_share": 0.0,
        "ms_per_frame": {},
        "ms_per_frame_total": 0.0,
        "wall_s": None if wall_s is None else round(wall_s, 3),
        "metrics": None,
        "error": error,
        "error_kind": kind,
    }


def _identity(job: dict) -> dict:
    return {
        "name": job["name"],
        "input": job["input"],
        "sensor": job["table"]["sensor"]["name"],
        "output_dir": job["output_dir"],
    }
