"""What a run counts as it goes, and the ``summary.json`` made from it."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from . import __version__
from .types import FrameResult

__all__ = ["RunStats", "MAX_REPORTED_WARNINGS", "STAGES"]

#: summary.json lists the first this many frame warnings (a lossy live link warns every scan); all are counted.
MAX_REPORTED_WARNINGS = 200

#: The timed stages, in order. "register" includes the backend's own map update;
#: "map" is getting the map out of the backend for the observers (outputs, rerun), and
#: "observe" the rest of what the observers do (writing files, logging).
STAGES = ("read", "detect", "remove", "register", "map", "observe")


@dataclass
class RunStats:
    """Frames, points, skips, warnings and per-stage milliseconds of one run."""

    frames: int = 0
    points_in: int = 0
    points_removed: int = 0
    skipped: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    warnings_total: int = 0
    timings_ms: dict = field(default_factory=lambda: defaultdict(list))
    #: Wall time of each pass of the frame loop (one frame in, its observers done): the run's throughput,
    #: which the stage times do not give when reading and detection overlap the rest.
    frame_wall_ms: list = field(default_factory=list)
    #: Wall time the observers took to finish (final map, overview, trajectory files), s.
    finish_s: float | None = None

    def count(self, result: FrameResult, timings_ms: dict[str, float]) -> None:
        """One processed frame: its points, removals, warnings and stage timings."""
        frame = result.frame
        for stage, value in timings_ms.items():
            self.timings_ms[stage].append(value)
        self.frames += 1
        self.points_in += len(frame.points)
        self.points_removed += len(result.removal.removed)
        for warning in frame.warnings:
            self.warnings_total += 1
            if len(self.warnings) < MAX_REPORTED_WARNINGS:
                self.warnings.append({"frame": frame.index, "warning": warning})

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

    def throughput(self) -> dict:
        """Frames per second of the frame loop (its mean pass), its passes' quantiles, and the finishing time."""
        walls = np.asarray(self.frame_wall_ms, dtype=np.float64)
        loop = {}
        if len(walls):
            loop = {
                "frame_wall_ms": {
                    "median": float(np.median(walls)),
                    "p95": float(np.percentile(walls, 95)),
                    "mean": float(walls.mean()),
                },
                "frames_per_s": float(1000.0 / walls.mean()) if walls.mean() > 0 else None,
            }
        return {**loop, "finish_s": self.finish_s}

    def summary(self, *, skipped: list[dict], status: str, interrupted: str | None, max_skipped_share: float) -> dict:
        """The counted part of summary.json (the driver adds config, plugins, threads ...)."""
        seen = len(skipped) + self.frames
        share = len(skipped) / seen if seen else 0.0
        return {
            "dynfilter_version": __version__,
            "status": status,
            "complete": status == "complete",
            "interrupted": interrupted,
            "frames": self.frames,
            "points_in": self.points_in,
            "points_removed": self.points_removed,
            "skipped_frames": skipped,
            "skipped_share": share,
            "too_many_skipped": share > max_skipped_share,
            "warnings": self.warnings,
            "warnings_total": self.warnings_total,
            "timings_ms": self.timing_summary(),
            "throughput": self.throughput(),
        }
