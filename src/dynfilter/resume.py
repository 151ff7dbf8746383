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

import logging
from pathlib import Path

from .config import validate_config
from .errors import UserError
from .outputs import REMOVAL_STATE_FILE, SUMMARY_FILE
from .run_folder import RunFolder

__all__ = ["resume_run"]

log = logging.getLogger("dynfilter.pipeline")


def resume_run(run_dir: Path | str, *, max_frames: int | None = None, progress: bool = False) -> dict:
    from .pipeline import Pipeline

    run_dir = Path(run_dir).absolute()
    folder = RunFolder(run_dir)
    previous = folder.summary("--resume ")
    if previous.get("complete"):
        raise UserError(
            f"--resume {run_dir}: that run is complete ({previous.get('frames')} frames); nothing to resume"
        )
    removed = folder.removed()
    poses = folder.trajectory()[1]
    done = sorted(removed)[: len(poses)]  # a flush writes the trajectory last: it may lag removed.npz
    config = validate_config(previous["config"], source=run_dir / SUMMARY_FILE, base_dir=run_dir)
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
        state = folder.removal_state(len(done))
        if state is None:
            log.warning(
                "%s has no removal state after frame %d: tracks and moving clusters start afresh",
                run_dir / REMOVAL_STATE_FILE,
                done[-1],
            )
        else:
            pipeline.removal.restore(state)
    return pipeline.run()
