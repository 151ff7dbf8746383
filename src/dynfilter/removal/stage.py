"""The removal stage: the camera strategy, LiDAR verification of its detections, then
(optionally) LiDAR tracks and moving clusters.

Its sub-stages are configured in sub-tables of ``[removal]`` (:data:`SUBSTAGES`: each a
params dataclass, validated by :mod:`dynfilter.config` from :func:`substage_options`).
Strategies see only a scan's finite points; their indices (also those of the tracks) are
mapped back onto the full scan. The tracker's and moving filter's state can be saved and
restored, so a resumed run continues them exactly.
"""

from __future__ import annotations

import pickle
from typing import TYPE_CHECKING

from ..errors import ConfigError
from ..providers import Option, options_of
from ..types import Detection, Frame, RemovalResult
from .class_sizes import ClassSizes
from .detection_tracking import DetectionSeededTracker, TrackingParams
from .moving_objects import MovingObjectFilter, MovingParams
from .person_verification import PersonVerifier, VerifyParams

if TYPE_CHECKING:
    from ..config import PipelineConfig

__all__ = ["RemovalStage", "SUBSTAGES", "substage_options", "check_size_priors"]

#: The removal stage's own sub-tables: ``[removal.<name>]`` -> the params dataclass declaring its
#: options (each led by ``enabled``), in the order they run.
SUBSTAGES: dict[str, type] = {"verify": VerifyParams, "tracking": TrackingParams, "moving": MovingParams}


def substage_options() -> dict[str, tuple[Option, ...]]:
    """The options of every sub-table of ``[removal]`` (for validation, ``dynfilter plugins`` and the docs)."""
    return {name: options_of(params) for name, params in SUBSTAGES.items()}


def check_size_priors(strategy_name: str, strategy_options: dict, verify: dict | None, source) -> None:
    """The size priors of ``[removal]`` (when its strategy declares them) and ``[removal.verify]``, at
    validation (before any run or batch starts, so that an error names the file or ``--set``): parsed
    always; the verification's refused when changed under a strategy that declares its own (every
    built-in one), which the verification uses instead (one table of sizes per run) -- where they would
    do nothing."""
    tables = []
    if "class_sizes" in strategy_options and "default_size" in strategy_options:
        tables.append(("removal", strategy_options))
    if verify is not None:
        tables.append(("removal.verify", verify))
    for table, values in tables:
        try:
            ClassSizes(list(values["class_sizes"]), values["default_size"], table=table)
        except ConfigError as error:
            raise ConfigError(error.detail, file=source, table=error.table, key=error.key) from None
    if verify is None or "class_sizes" not in strategy_options:
        return
    defaults = VerifyParams()
    for key in ("class_sizes", "default_size"):
        if verify[key] != getattr(defaults, key):
            raise ConfigError(
                f"not used: removal {strategy_name!r} has its own size priors, which the verification "
                f"uses too (one table of sizes per run); set [removal] {key} instead",
                file=source,
                table="removal.verify",
                key=key,
            )


class RemovalStage:
    """The camera strategy, its LiDAR verification, then (optionally) LiDAR tracks and moving-object removal."""

    def __init__(self, strategy, tracker=None, moving=None, verifier=None):
        self.strategy, self.tracker, self.moving = strategy, tracker, moving
        self.verifier = verifier

    @classmethod
    def from_config(cls, config: PipelineConfig) -> RemovalStage:
        stage = config.stages["removal"]
        # A sub-stage runs when its table (validated, defaults filled in) enables it.
        on = {
            name: SUBSTAGES[name](**values)
            for name, values in stage.subtables.items()
            if name in SUBSTAGES and values.get("enabled")
        }
        strategy = stage.build()
        tracker = DetectionSeededTracker(on["tracking"]) if "tracking" in on else None
        moving = MovingObjectFilter(on["moving"]) if "moving" in on else None
        # The strategy's size priors when it has them (check_size_priors refused others), else the
        # verification's own table (PersonVerifier reads it).
        verifier = PersonVerifier(on["verify"], getattr(strategy, "sizes", None)) if "verify" in on else None
        return cls(strategy, tracker, moving, verifier)

    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        """The frame's removal; its points are all finite (the engine's boundary sees to that)."""
        result = self.strategy.remove(frame, detections)
        if self.verifier is not None:  # LiDAR verification (and whole-object growth) before tracks start
            result = self.verifier.apply(frame, detections, result)
        if self.tracker is not None:
            result = self.tracker.update(frame, detections, result)
        if self.moving is not None:
            result = self.moving.update(frame, result)
        return result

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
