"""What a writer writes of one frame: the rows it keeps and each per-point field, as arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..types import FrameResult

__all__ = ["ScanColumns", "scan_columns", "DROP", "FLAG"]

DROP, FLAG = "drop", "flag"


@dataclass(frozen=True)
class ScanColumns:
    """The written points of a frame. ``columns``: ``x y z`` (float32), then ``intensity`` (float32),
    ``time`` (float32, s after the frame's timestamp), ``ring`` (uint16) where the frame has them,
    and ``dynamic`` (uint8, 1 = removed) in flag mode. ``rows``: the indices of the written points
    in the frame's input scan."""

    columns: dict[str, np.ndarray]
    rows: np.ndarray


def scan_columns(result: FrameResult, mode: str) -> ScanColumns:
    """Drop mode: the points the pipeline kept (``result.kept``); flag mode: every point, flagged."""
    frame = result.frame
    rows = np.flatnonzero(result.kept) if mode == DROP else np.arange(len(frame.points))
    points = np.asarray(frame.points, dtype=np.float32)[rows]
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    if frame.intensity is not None:
        columns["intensity"] = np.asarray(frame.intensity, dtype=np.float32)[rows]
    if frame.point_times is not None:
        columns["time"] = np.asarray(frame.point_times, dtype=np.float32)[rows]
    if frame.ring is not None:
        columns["ring"] = np.asarray(frame.ring, dtype=np.uint16)[rows]
    if mode == FLAG:
        dynamic = np.zeros(len(frame.points), dtype=np.uint8)
        dynamic[result.removal.removed] = 1
        columns["dynamic"] = dynamic
    return ScanColumns(columns, rows)
