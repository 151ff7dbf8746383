"""The core's side of the backend boundary: odometry checked before it becomes a motion
prior, and a backend's failure on one frame kept to that frame.

* A frame's odometry pose (``T_odom_lidar``) must be a rigid transform up to rounding
  (:data:`dynfilter.geometry.RIGID_TOLERANCE`). Rounding is removed; a matrix farther
  off (a scale, a shear, NaN) is an :class:`~dynfilter.errors.InputError` naming the
  frame and the sensor with its source, not a silent fix: the recording is wrong.
* A pose the backend *returns* must be a finite rigid transform
  (:func:`~dynfilter.plugin_checks.checked_pose`): garbage is the plugin's bug, a
  :class:`~dynfilter.errors.PluginError` that stops the run before anything of the
  frame is written.
* A backend that raises on one frame (a library's error, not a
  :class:`~dynfilter.errors.UserError`) does not stop the run: the frame's pose is
  the previous pose times the prior (the previous pose without one), the frame gets a
  warning, and ``summary.json`` counts it (``backend_fallbacks``). The backend's next
  prior spans the frames it missed, since its "previous scan" is the last it took.
* What the backend reports of each registration (``last_registration``, a
  :class:`~dynfilter.types.RegistrationReport`) is handed on to the observers, and
  the consistency gate's rejections are counted (``gate_rejections``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .errors import InputError, UserError
from .geometry import invert, rigid_transform
from .plugin_checks import checked_pose
from .types import Frame, RegistrationReport

__all__ = ["sensor_label", "checked_motion_prior", "GuardedBackend", "MAX_REPORTED_FRAMES"]

log = logging.getLogger("dynfilter.pipeline")

#: summary.json lists at most this many frames per counter (all are counted).
MAX_REPORTED_FRAMES = 200


def sensor_label(stage) -> str:
    """``sensor 'kitti' (path = /data/corridor)``: the sensor's name and its file or folder options."""
    sources = [f"{key} = {value}" for key, value in stage.options.items() if isinstance(value, Path)]
    return f"sensor {stage.entry.name!r}" + (f" ({', '.join(sources)})" if sources else "")


def checked_odometry(frame: Frame, sensor: str) -> np.ndarray:
    """The frame's odometry pose, exactly rigid; InputError naming the frame and the sensor otherwise."""
    try:
        return rigid_transform(frame.odometry)
    except ValueError as error:
        raise InputError(
            f"frame {frame.index}: the odometry pose (T_odom_lidar) from {sensor} is {error}; "
            f"expected a rigid 4 x 4 transform (rotation and translation)"
        ) from None


def checked_motion_prior(previous: Frame | None, frame: Frame, sensor: str) -> np.ndarray | None:
    """``T_prev_curr`` from the two frames' odometry (None when either has none)."""
    if previous is None or previous.odometry is None or frame.odometry is None:
        return None
    return invert(checked_odometry(previous, sensor)) @ checked_odometry(frame, sensor)


class GuardedBackend:
    """Calls a backend's ``register`` so that one frame's failure stays that frame's."""

    def __init__(self, backend, entry):
        self.backend, self.entry = backend, entry
        self._pose: np.ndarray | None = None
        #: The odometry motion of the frames the backend failed on since it last took one.
        self._missed: np.ndarray | None = None
        self.fallbacks: list[int] = []
        self.fallbacks_total = 0
        self.gate_rejections: list[int] = []
        self.gate_rejections_total = 0

    def register(
        self, frame: Frame, points: np.ndarray, point_times, motion_prior
    ) -> tuple[np.ndarray, RegistrationReport | None]:
        before = getattr(self.backend, "last_registration", None)
        given = motion_prior
        if self._missed is not None and motion_prior is not None:
            motion_prior = self._missed @ motion_prior
        try:
            returned = self.backend.register(points, point_times=point_times, motion_prior=motion_prior)
        except UserError:
            raise
        except Exception as error:  # a library's error on this frame: keep the prior, go on
            return self._fallback(frame, given, error)
        pose = checked_pose(returned, self.entry, frame.index)
        report = getattr(self.backend, "last_registration", None)
        report = None if report is before else report  # a backend that did not report this frame
        if report is not None and report.status == "gate-rejected":
            self.gate_rejections_total += 1
            if len(self.gate_rejections) < MAX_REPORTED_FRAMES:
                self.gate_rejections.append(frame.index)
        self._pose, self._missed = pose, None
        return pose, report

    def _fallback(self, frame: Frame, motion_prior, error: Exception):
        previous = np.eye(4) if self._pose is None else self._pose
        pose = previous if motion_prior is None else previous @ motion_prior
        message = f"backend failed ({type(error).__name__}: {error}); pose from the odometry prior"
        log.warning("frame %d: %s", frame.index, message, exc_info=self.fallbacks_total == 0)
        frame.warnings.append(message)
        self.fallbacks_total += 1
        if len(self.fallbacks) < MAX_REPORTED_FRAMES:
            self.fallbacks.append(frame.index)
        self._pose = pose
        if motion_prior is not None:
            self._missed = motion_prior if self._missed is None else self._missed @ motion_prior
        return pose, RegistrationReport("fallback", message=message)

    def summary(self) -> dict:
        """The counters for summary.json."""
        return {
            "backend_fallbacks": self.fallbacks_total,
            "backend_fallback_frames": list(self.fallbacks),
            "gate_rejections": self.gate_rejections_total,
            "gate_rejection_frames": list(self.gate_rejections),
        }
