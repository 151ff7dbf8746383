"""The observers of one run, on a plugin manager of their own.

A run's own observers (output writer, metrics, overview, rerun logger, scan writers)
and the installed plugins that implement the observer hooks are registered on a
fresh :class:`pluggy.PluginManager` made for that run, never on the process-wide
registry's manager: two runs in one process (a batch worker, a test, a notebook)
each see only their own observers.
"""

from __future__ import annotations

import logging

import pluggy

from . import hookspecs
from .errors import UserError
from .types import Frame, FrameResult, RemovalResult, RunContext

__all__ = ["RunObservers", "OBSERVER_HOOKS", "log_follow_on"]

log = logging.getLogger("dynfilter.pipeline")

#: The hooks an observer may implement (see :mod:`dynfilter.hookspecs`).
OBSERVER_HOOKS = ("dynfilter_run_started", "dynfilter_frame_removed", "dynfilter_frame_done", "dynfilter_run_finished")


class RunObservers:
    """``started`` once, ``frame_removed`` and ``frame_done`` per frame, ``finished`` once (also after a failure).

    ``observers`` are objects with ``@hookimpl`` methods; ``registry`` (optional) adds
    every installed plugin that implements an observer hook, as an entry point registered it.
    """

    def __init__(self, observers, registry=None):
        self.manager = pluggy.PluginManager(hookspecs.PROJECT_NAME)
        self.manager.add_hookspecs(hookspecs)
        for plugin in _installed_observers(registry):
            self.manager.register(plugin)
        for observer in observers:
            self.manager.register(observer)

    def started(self, run: RunContext) -> None:
        self.manager.hook.dynfilter_run_started(run=run)

    @property
    def watch_removal(self) -> bool:
        """Whether an observer implements ``dynfilter_frame_removed`` (else the driver need not call it)."""
        return bool(self.manager.hook.dynfilter_frame_removed.get_hookimpls())

    def frame_removed(self, run: RunContext, frame: Frame, removal: RemovalResult) -> None:
        self.manager.hook.dynfilter_frame_removed(run=run, frame=frame, removal=removal)

    def frame_done(self, run: RunContext, result: FrameResult) -> None:
        self.manager.hook.dynfilter_frame_done(run=run, result=result)

    def finished(self, run: RunContext, summary: dict, interrupted: bool) -> None:
        """Every observer finishes, in pluggy's order, even after one failed (a bad map stopping the
        overview must not cost the trajectory and ``removed.npz``); the first error is raised after."""
        impls = self.manager.hook.dynfilter_run_finished.get_hookimpls()
        if any(impl.hookwrapper or getattr(impl, "wrapper", False) for impl in impls):  # only pluggy runs those
            self.manager.hook.dynfilter_run_finished(run=run, summary=summary, interrupted=interrupted)
            return
        first: Exception | None = None
        for impl in reversed(impls):
            try:
                impl.function(run=run, summary=summary, interrupted=interrupted)
            except Exception as error:
                if first is None:
                    first = error
                else:
                    log_follow_on(f"while finishing {type(impl.plugin).__name__} as well", error)
        if first is not None:
            raise first


def _installed_observers(registry) -> list:
    """The plugins of the registry's manager that implement an observer hook (each once, in load order)."""
    if registry is None:
        return []
    plugins: list = []
    for name in OBSERVER_HOOKS:
        for impl in getattr(registry.manager.hook, name).get_hookimpls():
            if impl.plugin not in plugins:
                plugins.append(impl.plugin)
    return plugins


def log_follow_on(what: str, error: Exception) -> None:
    """Log an error that followed the one that stopped the run (a traceback only for bugs or --debug)."""
    bug = not isinstance(error, UserError)
    log.error("%s: %s", what, error, exc_info=bug or log.isEnabledFor(logging.DEBUG))
