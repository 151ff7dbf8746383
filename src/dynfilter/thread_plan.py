"""How a run uses the machine's cores: overlapped or not, and how many threads the detector gets.

Decided once per run from the cores this process may use, so that the default
config is the fast one on any machine without tuning (``[pipeline] overlap``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["ThreadPlan", "thread_plan", "available_cores", "limit_blas_threads"]


@dataclass(frozen=True)
class ThreadPlan:
    """How a run uses the machine: overlapped or not, and the detector's intra-op threads (None: its own)."""

    overlap: bool
    detector_threads: int | None
    cores: int


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's total)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def thread_plan(config, cores: int | None = None) -> ThreadPlan:
    """Overlap when asked and there are 2+ cores; the detector then gets the cores the backend leaves.

    Two stages that each spread over every core fight for them (docs/speed.md has the
    measured cost on 2 cores), so when overlapping, a detector whose ``intra_op_threads`` is left at 0 (automatic) gets
    ``cores - backend threads`` (at least 1); a value set in the config is kept.
    """
    cores = available_cores() if cores is None else cores
    overlap = bool(config.pipeline["overlap"]) and cores >= 2
    detector = config.stages["detector"].options
    if not overlap or detector.get("intra_op_threads", None) != 0:
        return ThreadPlan(overlap, None, cores)
    backend_threads = config.stages["backend"].options.get("num_threads", 1) or cores  # 0: all of them
    return ThreadPlan(overlap, max(1, cores - int(backend_threads)), cores)


def limit_blas_threads() -> None:
    """NumPy's BLAS on one thread for the rest of the process.

    The pipeline's products are N x 3 by 3 x 3 (transforms of scans): too small for
    BLAS threads to pay, and on a busy machine OpenBLAS's threads wait for each other
    (docs/speed.md has the measured cost). Per-element results are the same: the threads split the rows.
    """
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")
