"""The hooks of dynfilter, all in one place (entry-point group ``dynfilter``).

A plugin is a module (or object) registered through an entry point in the
``dynfilter`` group::

    [project.entry-points.dynfilter]
    my-detector = "my_package.my_detector"

It implements any of these hooks with ``@dynfilter.hookimpl``:

* ``dynfilter_providers`` to add sensors, detectors, removal strategies or backends;
* the three observer hooks to watch a run. Observers receive read-only data and
  must not change it: a run computes the same result with or without them.
"""

from __future__ import annotations

import pluggy

from .providers import Provider
from .types import FrameResult, RunContext

PROJECT_NAME = "dynfilter"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def dynfilter_providers() -> list[Provider]:
    """Return the providers (sensors, detectors, removal strategies, backends) of this plugin."""


@hookspec
def dynfilter_run_started(run: RunContext) -> None:
    """Called once before the first frame."""


@hookspec
def dynfilter_frame_done(run: RunContext, result: FrameResult) -> None:
    """Called after each frame went through every stage."""


@hookspec
def dynfilter_run_finished(run: RunContext, summary: dict, interrupted: bool) -> None:
    """Called once at the end, also when the run was interrupted or failed midway."""
