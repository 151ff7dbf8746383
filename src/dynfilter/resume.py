"""``dynfilter run --resume RUN_DIR``: continue an interrupted run in its folder.

The frames it had flushed (those both in ``trajectory.tum`` and ``removed.npz``) are
re-read and re-registered with their saved removal, without detection, so the
backend's map and state are rebuilt; the tracker's and moving filter's state come
from ``removal-state.pkl`` (saved at the same flush); then the run goes on from there,
exactly as the uninterrupted run would have.

The run's own config (``summary.json``, every path absolute) is used as it was: a
resume takes no other config, ``--set`` or ``--output``. ``--max-frames`` is a total
over the whole run: without it a resumed run stops where its first part would have.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from .config import validate_config
from .errors import InputError, UserError
from .outputs import (
    REMOVAL_STATE_FILE,
    REMOVED_FILE,
    SUMMARY_FILE,
    TRAJECTORY_FILE,
    open_no_follow,
    read_removal_state,
    read_removed,
    read_trajectory,
)

__all__ = ["resume_run", "read_summary"]

log = logging.getLogger("dynfilter.pipeline")


def read_summary(path: Path) -> dict:
    """A run's ``summary.json``; an InputError naming the file when it is not one."""
    try:
        with open_no_follow(path) as stream:
            summary = json.loads(stream.read().decode("utf-8"))
    except OSError as error:
        raise InputError(f"{path}: cannot read it: {error.strerror or error}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not a readable run summary (invalid JSON: {error})") from None
    if not isinstance(summary, dict) or not isinstance(summary.get("config"), dict):
        raise InputError(f"{path}: not a dynfilter run summary (expected a JSON object with the run's 'config')")
    return summary


def resume_run(run_dir: Path | str, *, max_frames: int | None = None, progress: bool = False) -> dict:
    from .pipeline import Pipeline

    run_dir = Path(run_dir).absolute()
    summary_path = run_dir / SUMMARY_FILE
    if not summary_path.is_file():
        raise InputError(f"--resume {run_dir}: not a dynfilter run folder (no {SUMMARY_FILE})")
    previous = read_summary(summary_path)
    if previous.get("complete"):
        raise UserError(
            f"--resume {run_dir}: that run is complete ({previous.get('frames')} frames); nothing to resume"
        )
    removed = read_removed(run_dir / REMOVED_FILE) if (run_dir / REMOVED_FILE).exists() else {}
    poses = read_trajectory(run_dir / TRAJECTORY_FILE)[1] if (run_dir / TRAJECTORY_FILE).exists() else []
    done = sorted(removed)[: len(poses)]  # a flush writes the trajectory last: it may lag removed.npz
    config = validate_config(previous["config"], source=summary_path, base_dir=run_dir)
    if max_frames is None:
        max_frames = previous.get("max_frames")
    pipeline = Pipeline(
        config,
        run_dir,
        progress=progress,
        max_frames=max_frames,
        replay={index: removed[index] for index in done},
        resuming=True,
    )
    if pipeline.removal.stateful and done:
        state = read_removal_state(run_dir / REMOVAL_STATE_FILE, len(done))
        if state is None:
            log.warning(
                "%s has no removal state after frame %d: tracks and moving clusters start afresh",
                run_dir / REMOVAL_STATE_FILE,
                done[-1],
            )
        else:
            pipeline.removal.restore(state)
    return pipeline.run()
