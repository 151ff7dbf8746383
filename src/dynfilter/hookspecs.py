"""The hooks of dynfilter, all in one place (entry-point group ``dynfilter``).

A plugin is a module (or object) registered through an entry point in the
``dynfilter`` group::

    [project.entry-points.dynfilter]
    my-detector = "my_package.my_detector"

It implements any of the hooks below with ``@dynfilter.api.hookimpl``; pluggy checks
each implementation's argument names against these specifications when the plugin
loads, and an implementation may take fewer arguments than a hook offers.

Two families:

* **Providers** (``dynfilter_providers``): what a plugin adds to the registry, the
  sensors, detectors, removal strategies and backends a config names. Called once per
  process, when the registry is built.
* **Observers** (``dynfilter_run_started``, ``dynfilter_frame_removed``,
  ``dynfilter_frame_done``, ``dynfilter_run_finished``): what a plugin watches. Every run has its own plugin
  manager for them (:mod:`dynfilter.observers`): an installed observer plugin is
  registered on each run's manager, so two runs in one process never mix their
  events. Observers receive read-only data and must not change it: a run computes the
  same result with or without them. An exception in an observer stops the run (the
  outputs cover the frames before it), as a failing output writer would.
"""

from __future__ import annotations

import pluggy

from .providers import Provider
from .types import Frame, FrameResult, RemovalResult, RunContext

PROJECT_NAME = "dynfilter"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def dynfilter_providers() -> list[Provider]:
    """Return the providers this plugin adds (a list of :class:`~dynfilter.api.Provider`).

    Each provider has a kind (``"sensor"``, ``"detector"``, ``"removal"``,
    ``"backend"``), a name unique within its kind across every installed distribution
    (two of one name are an error naming both), a factory, a one-line description and
    the frozen dataclass declaring its options (:func:`~dynfilter.api.option` fields).
    The factory is called with one validated instance of that dataclass (or with no
    argument when the provider has no options); its signature is checked when the
    plugin registers. Called once, when the registry is built; must not do heavy work
    (import heavy libraries inside the factory instead).
    """


@hookspec
def dynfilter_run_started(run: RunContext) -> None:
    """Called once per run, before the first frame.

    :param run: the run's :class:`~dynfilter.api.RunContext`: its output folder, the
        resolved config, the plugins of each stage, ``current_map()`` and the sensor's
        ground-truth static map (or None). The same object is passed to the other two
        hooks of this run.
    """


@hookspec
def dynfilter_frame_removed(run: RunContext, frame: Frame, removal: RemovalResult) -> None:
    """Called for each frame right after its removal, before the backend registers it, in frame order.

    For an observer that needs what was removed but not the pose (the live relay re-emits the
    scan's packets from here): it acts one registration earlier than in ``dynfilter_frame_done``,
    which follows for the same frame once the backend is done.

    :param run: the run's context (as in ``dynfilter_run_started``).
    :param frame: the frame (read-only views of its arrays).
    :param removal: its :class:`~dynfilter.api.RemovalResult` (indices into the full scan).

    A frame the engine refuses at its boundary never gets here; a run that stops in the
    backend (an error) has called this hook for that last frame but not ``dynfilter_frame_done``.
    """


@hookspec
def dynfilter_frame_done(run: RunContext, result: FrameResult) -> None:
    """Called after each frame went through every stage of the engine, in frame order.

    :param run: the run's context (as in ``dynfilter_run_started``).
    :param result: the frame's :class:`~dynfilter.api.FrameResult`: the frame, its
        detections, the removal (indices into the full scan), the kept mask, the pose
        ``T_map_lidar`` and per-stage timings. Its arrays are read-only views.

    Skipped frames (unreadable, or refused at the engine's boundary) are not reported
    here; ``summary["skipped_frames"]`` lists them.
    """


@hookspec
def dynfilter_run_finished(run: RunContext, summary: dict, interrupted: bool) -> None:
    """Called once at the end, also when the run was interrupted (Ctrl-C, SIGTERM) or failed midway.

    :param run: the run's context.
    :param summary: what will be written to ``summary.json`` (frames, skips, warnings,
        timings, config, plugins); observers may read it, not change it.
    :param interrupted: True when the run did not reach the end of its input; the
        outputs then cover the frames processed so far.
    """
