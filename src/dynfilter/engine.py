"""The engine: one frame in, one :class:`~dynfilter.types.FrameResult` out.

``Engine.step(frame, state)`` is everything dynfilter does to a frame, in order:

1. **boundary**: a scan that is not N x 3, has no finite point, or is not later than
   the previous frame is refused (:class:`UnusableFrame`, the driver skips and counts
   it); non-finite points are found here, once, and nothing after this sees them;
2. **detect**: the detector on the frame's images (or the detections a driver computed
   ahead, in another thread);
3. **remove**: the removal stage on the finite points; its indices are mapped back onto
   the full input scan (removed indices always index the scan as the sensor gave it);
4. **prior**: the motion since the previous frame from the wheel odometry, checked
   rigid (:func:`~dynfilter.backend_guard.checked_motion_prior`);
5. **register**: the kept points to the backend, whose failure on one frame stays that
   frame's (:class:`~dynfilter.backend_guard.GuardedBackend`).

The engine knows nothing of files, signals, threads, progress bars or Ray: drivers
(``dynfilter run``, the relay, the batch, benchmarks and tests) own those and call
``step`` once per frame. :class:`EngineState` is all that is carried between frames
outside the plugins themselves.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .backend_guard import GuardedBackend, checked_motion_prior
from .types import Detection, Frame, FrameResult, RemovalResult

__all__ = ["Engine", "EngineState", "UnusableFrame", "frame_problem", "read_only"]


#: Points with a coordinate beyond this (metres, in the LiDAR frame) are ignored like NaN: no LiDAR
#: measures that far, and float32 still resolves 6 cm there.
MAX_COORDINATE_M = 1e6


class UnusableFrame(Exception):
    """A frame the engine cannot use (the driver skips it and counts it); ``reason`` says why."""

    def __init__(self, index: int, reason: str):
        super().__init__(f"frame {index}: {reason}")
        self.index, self.reason = index, reason


@dataclass
class EngineState:
    """What one frame hands to the next: the last frame registered (its time and odometry)."""

    previous: Frame | None = None
    frames: int = 0


class NoDetector:
    """Used when a driver gives the engine no detector: nothing is detected."""

    def detect(self, frame: Frame) -> list[Detection]:
        return []


class NoRemoval:
    """Used when a driver gives the engine no removal: nothing is removed."""

    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        return RemovalResult.nothing()


class Engine:
    """detect -> remove -> prior -> register for one frame at a time.

    ``backend`` is a backend plugin's object (wrapped in a :class:`GuardedBackend`;
    ``backend_entry`` is its registry entry, for error messages); ``detector`` and
    ``removal`` default to nothing detected and nothing removed. ``sensor_label``
    names the sensor in errors about its odometry. ``replay`` maps frame indices to
    removed indices already decided by an interrupted run: those frames are neither
    detected nor removed again, only registered (``dynfilter run --resume``).
    """

    def __init__(
        self,
        backend,
        *,
        detector=None,
        removal=None,
        backend_entry=None,
        sensor_label: str = "the sensor",
        replay: dict[int, np.ndarray] | None = None,
    ):
        self.detector = detector or NoDetector()
        self.removal = removal or NoRemoval()
        self.backend = GuardedBackend(backend, backend_entry)
        self.sensor_label = sensor_label
        self.replay = replay or {}

    def detect(self, frame: Frame) -> list[Detection]:
        """The frame's detections (none without cameras, or when its removal is replayed)."""
        if not frame.cameras or frame.index in self.replay:
            return []
        return list(self.detector.detect(frame))

    def step(
        self,
        frame: Frame,
        state: EngineState,
        detections: list[Detection] | None = None,
        on_removed: Callable[[Frame, RemovalResult], None] | None = None,
    ) -> FrameResult:
        """Process one frame; ``detections`` when the driver already detected (else timed here).

        ``on_removed(frame, removal)`` (optional) is called between removal and registration,
        with a read-only view of the frame (the driver's ``dynfilter_frame_removed``).
        Raises :class:`UnusableFrame` for a frame the boundary refuses (``state`` is
        then unchanged). ``FrameResult.timings_ms`` has "detect" (when detected here),
        "remove" and "register".
        """
        problem = frame_problem(frame, state.previous)
        if problem is not None:
            raise UnusableFrame(frame.index, problem)
        # The points' check: nothing after sees NaN, inf, or a coordinate no LiDAR measures
        # (1e20 m overflows the int64 grids and voxel keys of the removal and the map).
        points = frame.points
        if points.size and points.min() >= -MAX_COORDINATE_M and points.max() <= MAX_COORDINATE_M:
            finite = np.ones(len(points), dtype=bool)  # (NaN fails both tests) two flat passes: 0.08 ms
        else:  # the row-wise test: 2.2 ms for a 113k-point scan
            finite = (np.abs(points) <= MAX_COORDINATE_M).all(axis=1)
        if not finite.any():
            raise UnusableFrame(frame.index, f"empty scan (no finite points within {MAX_COORDINATE_M:g} m)")
        timings: dict[str, float] = {}
        if detections is None:
            start = time.perf_counter()
            detections = self.detect(frame)
            timings["detect"] = _ms_since(start)

        start = time.perf_counter()
        removed = self._removal(frame, detections, finite)
        kept = finite.copy()
        kept[removed.removed] = False
        timings["remove"] = _ms_since(start)
        if on_removed is not None:
            on_removed(read_only(frame), removed)

        start = time.perf_counter()
        motion_prior = checked_motion_prior(state.previous, frame, self.sensor_label)
        point_times = None if frame.point_times is None else frame.point_times[kept]
        # (take: boolean indexing of an N x 3 scan costs ~2x as much, on the critical path of every frame)
        pose, report = self.backend.register(
            frame, frame.points.take(np.flatnonzero(kept), axis=0), point_times, motion_prior
        )
        timings["register"] = _ms_since(start)

        state.previous = frame
        state.frames += 1
        return FrameResult(read_only(frame), detections, removed, _freeze(kept), _freeze(pose), timings, report)

    def _removal(self, frame: Frame, detections: list[Detection], finite: np.ndarray) -> RemovalResult:
        """The removal stage's result, its indices into the full scan (checked and sorted)."""
        if frame.index in self.replay:
            replayed = _checked_indices(self.replay[frame.index], len(frame.points), frame.index)
            return RemovalResult(replayed, replayed=True)
        if finite.all():
            result = self.removal.remove(frame, detections)
            return replace(result, removed=_checked_indices(result.removed, len(frame.points), frame.index))
        # Strategies see only finite points; their indices are mapped back onto the full scan
        # (``original`` is increasing, so checked subset indices stay sorted and unique).
        not_finite = int((~np.isfinite(frame.points).all(axis=1)).sum())
        far = int((~finite).sum()) - not_finite
        if not_finite:
            frame.warnings.append(f"{not_finite} non-finite points ignored")
        if far:
            frame.warnings.append(f"{far} points farther than {MAX_COORDINATE_M:g} m along an axis ignored")
        original = np.flatnonzero(finite)
        result = self.removal.remove(finite_subset(frame, finite), detections)
        checked = _checked_indices(result.removed, len(original), frame.index)
        return replace(result, removed=checked).onto(original)


def frame_problem(frame: Frame, previous: Frame | None) -> str | None:
    """Why a frame's shape or time make it unusable (then it is skipped and reported), or None;
    a scan with no finite point is refused by :meth:`Engine.step` itself."""
    points = frame.points
    if points.ndim != 2 or points.shape[1] != 3:
        return f"scan has shape {points.shape}, expected N x 3"
    if previous is not None and not frame.timestamp > previous.timestamp:
        return (
            f"timestamp {frame.timestamp:.6f} s is not after the previous frame's "
            f"({previous.timestamp:.6f} s, frame {previous.index})"
        )
    return None


def finite_subset(frame: Frame, mask: np.ndarray) -> Frame:
    """The frame with only the points selected by ``mask`` (per-point arrays sliced alike)."""

    def pick(values):
        return None if values is None else values[mask]

    truth = frame.ground_truth
    if truth is not None:
        truth = replace(truth, point_instance_ids=pick(truth.point_instance_ids))
    return replace(
        frame,
        points=frame.points.take(np.flatnonzero(mask), axis=0),
        intensity=pick(frame.intensity),
        ring=pick(frame.ring),
        point_times=pick(frame.point_times),
        ground_truth=truth,
    )


def _checked_indices(indices, count: int, frame_index: int) -> np.ndarray:
    indices = np.unique(np.asarray(indices, dtype=np.int64))
    if len(indices) and (indices[0] < 0 or indices[-1] >= count):
        raise RuntimeError(
            f"frame {frame_index}: removal returned indices outside the scan "
            f"(0..{count - 1}): min {indices[0]}, max {indices[-1]}"
        )
    return indices


def _ms_since(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0


def _freeze(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.setflags(write=False)
    return view


def read_only(frame: Frame) -> Frame:
    """A view of the frame whose arrays cannot be written (observers only read)."""
    from .types import GroundTruth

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
        cameras=[frozen_view(view) for view in frame.cameras],
        ground_truth=truth,
    )
