"""The removal stage: the camera strategy, LiDAR verification of its detections, then
(optionally) LiDAR tracks and moving clusters.

Strategies see only a scan's finite points; their indices are mapped back onto the
full scan. The tracker's and moving filter's state can be saved and restored, so a
resumed run continues them exactly.
"""

from __future__ import annotations

import pickle
from dataclasses import replace

import numpy as np

from .config import PipelineConfig
from .types import Detection, Frame, RemovalResult

__all__ = ["RemovalStage"]


class RemovalStage:
    """The camera strategy, its LiDAR verification, then (optionally) LiDAR tracks and moving-object removal."""

    def __init__(self, strategy, tracker=None, moving=None, verifier=None):
        self.strategy, self.tracker, self.moving = strategy, tracker, moving
        self.verifier = verifier

    @classmethod
    def from_config(cls, config: PipelineConfig) -> RemovalStage:
        stage = config.stages["removal"]
        tracker = moving = None
        tracking = stage.subtables.get("tracking", {})
        if tracking.get("enabled"):
            from .removal.tracking import DetectionSeededTracker

            tracker = DetectionSeededTracker(**{k: v for k, v in tracking.items() if k != "enabled"})
        moving_options = stage.subtables.get("moving", {})
        if moving_options.get("enabled"):
            from .removal.moving_objects import MovingObjectFilter

            moving = MovingObjectFilter(**{k: v for k, v in moving_options.items() if k != "enabled"})
        strategy = stage.build()
        verifier = None
        verify = stage.subtables.get("verify", {})
        if verify.get("enabled"):
            from .removal.person_verification import PersonVerifier

            # The strategy's size priors when it has them: one table of sizes per run.
            verifier = PersonVerifier(**verify, sizes=getattr(strategy, "sizes", None))
        return cls(strategy, tracker, moving, verifier)

    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        finite = np.isfinite(frame.points).all(axis=1)
        if finite.all():
            return self._remove(frame, detections)
        # Strategies see only finite points; their indices are mapped back onto the full scan.
        frame.warnings.append(f"{int((~finite).sum())} non-finite points ignored")
        original = np.flatnonzero(finite)
        result = self._remove(_subset(frame, finite), detections)
        return RemovalResult(
            original[result.removed],
            {k: original[v] for k, v in result.per_detection.items()},
            result.extra,
            result.rejected,
        )

    def state(self) -> bytes:
        """The tracker's and the moving filter's state (what a resumed run needs to continue them)."""
        return pickle.dumps(
            {
                "tracker": None if self.tracker is None else self.tracker.get_state(),
                "moving": None if self.moving is None else self.moving.get_state(),
            },
            protocol=pickle.HIGHEST_PROTOCOL,
        )

    def restore(self, state: bytes) -> None:
        saved = pickle.loads(state)
        if self.tracker is not None and saved.get("tracker") is not None:
            self.tracker.set_state(saved["tracker"])
        if self.moving is not None and saved.get("moving") is not None:
            self.moving.set_state(saved["moving"])

    @property
    def stateful(self) -> bool:
        return self.tracker is not None or self.moving is not None

    def _remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        result = self.strategy.remove(frame, detections)
        if self.verifier is not None:  # LiDAR verification (and whole-object growth) before tracks start
            result = self.verifier.apply(frame, detections, result)
        rejected = result.rejected
        if self.tracker is not None:
            result = self.tracker.update(frame, detections, result)
        if self.moving is not None:
            result = self.moving.update(frame, result)
        if rejected and not result.rejected:  # the later stages build new results: keep the record
            result.rejected = list(rejected)
        return result


def _subset(frame: Frame, mask: np.ndarray) -> Frame:
    """The frame with only the points selected by ``mask`` (per-point arrays sliced alike)."""

    def pick(values):
        return None if values is None else values[mask]

    truth = frame.ground_truth
    if truth is not None:
        truth = replace(truth, point_instance_ids=pick(truth.point_instance_ids))
    return replace(
        frame,
        points=frame.points[mask],
        intensity=pick(frame.intensity),
        ring=pick(frame.ring),
        point_times=pick(frame.point_times),
        ground_truth=truth,
    )
