"""The consistency gate: a registration may not disagree with the odometry by more than
the odometry can plausibly be wrong over that step.

Scan matching is better than wheel odometry where the scene constrains it and
arbitrarily worse where it does not (a corridor along its axis, a scan that is mostly
people, a local map that slid). The odometry's own error over one step is small and
grows with the step: a few per cent of the distance (scale), a few degrees per 10 m
(heading drift). A registration whose motion ``T_prev_curr`` differs from the prior's
by more than that bound is rejected: the frame keeps the prior-propagated pose, and
the backend's state follows (its local map or target takes the scan at the accepted
pose), so a wrong registration is neither reported nor built upon.

The bounds, per step with the prior moving ``d`` metres and turning ``a`` degrees:

* translation: ``gate_translation_m + gate_translation_fraction * d``;
* rotation: ``gate_rotation_deg + gate_rotation_fraction * a + gate_rotation_deg_per_m * d``.

After a rejection the frame's pose is the odometry's, so the next registration is
compared with odometry chained over two steps: the bounds of consecutive rejected
steps add up (the odometry's error over the steps since the last accepted
registration). A registration that was right all along, and was rejected for a
moment of doubt, is so taken back within a few frames instead of being locked out.

Without a prior (no odometry) there is nothing to compare with and the gate is open.
Options are declared once here (:class:`GateParams`), a base of every
scan-matching backend's params.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynfilter.api import RegistrationReport, invert, option, rotation_angle_deg

__all__ = ["GateParams", "ConsistencyGate", "predicted_report"]


@dataclass(frozen=True)
class GateParams:
    """The consistency gate's options, a base of every scan-matching backend's params."""

    gate: bool = option(
        True,
        "reject a registration whose motion disagrees with the odometry prior by more than the odometry's "
        "plausible error over that step (bounds below): the frame keeps the prior's pose and the backend's "
        "map takes the scan there; counted in summary.json (gate_rejections)",
    )
    gate_translation_m: float = option(
        0.25, "gate: plausible odometry translation error over one step: this (m) ...", min=0.0
    )
    gate_translation_fraction: float = option(0.25, "... plus this fraction of the step's distance", min=0.0)
    gate_rotation_deg: float = option(
        2.5, "gate: plausible odometry rotation error over one step: this (deg) ...", min=0.0
    )
    gate_rotation_fraction: float = option(0.25, "... plus this fraction of the step's rotation ...", min=0.0)
    gate_rotation_deg_per_m: float = option(2.0, "... plus this many degrees per metre of the step", min=0.0)


def predicted_report() -> RegistrationReport:
    """The report of a frame that had nothing to register (against): the prediction was kept."""
    return RegistrationReport("predicted")


class ConsistencyGate:
    """Accepts or rejects one registration against the odometry prior (see the module)."""

    def __init__(self, params: GateParams | None = None):
        params = params or GateParams()
        self.enabled = bool(params.gate)
        self.translation_m, self.translation_fraction = params.gate_translation_m, params.gate_translation_fraction
        self.rotation_deg, self.rotation_fraction = params.gate_rotation_deg, params.gate_rotation_fraction
        self.rotation_deg_per_m = params.gate_rotation_deg_per_m
        #: Frames the gate rejected so far (count).
        self.rejections = 0
        #: The summed bounds of the rejected steps since the last accepted registration.
        self._carried = (0.0, 0.0)

    def bounds(self, prior: np.ndarray) -> tuple[float, float]:
        """The plausible odometry error over the step ``prior``: (translation m, rotation deg)."""
        distance = float(np.linalg.norm(prior[:3, 3]))
        turn = rotation_angle_deg(prior)
        return (
            self.translation_m + self.translation_fraction * distance,
            self.rotation_deg + self.rotation_fraction * turn + self.rotation_deg_per_m * distance,
        )

    def judge(
        self, predicted: np.ndarray, registered: np.ndarray, prior: np.ndarray | None, degenerate_directions: int = 0
    ) -> tuple[np.ndarray, RegistrationReport]:
        """The pose to keep for the frame and the report: ``registered``, or ``predicted`` when the
        gate rejects it. ``predicted`` is the previous pose times ``prior`` (when there is one)."""
        correction = invert(predicted) @ registered
        shift, turn = float(np.linalg.norm(correction[:3, 3])), rotation_angle_deg(correction)
        if prior is None:
            return registered, RegistrationReport(
                "registered", shift, turn, degenerate_directions=degenerate_directions
            )
        step_m, step_deg = self.bounds(prior)
        bound_m, bound_deg = step_m + self._carried[0], step_deg + self._carried[1]
        rejected = self.enabled and (shift > bound_m or turn > bound_deg)
        report = RegistrationReport(
            "gate-rejected" if rejected else "registered", shift, turn, bound_m, bound_deg, degenerate_directions
        )
        if rejected:
            self.rejections += 1
            self._carried = (bound_m, bound_deg)
            return np.array(predicted, dtype=np.float64), report
        self._carried = (0.0, 0.0)
        return registered, report
