"""``dynfilter filter INPUT --output OUT``: the default pipeline on a recording, its scans written out filtered.

The pipeline is ``dynfilter run --input``'s (:mod:`dynfilter.sensor_guess`: the sensor
guessed from INPUT, YOLO people, KISS-ICP), with ``[output.scans]`` pointing at OUT and the
rerun recording off (``--set rerun.enabled=true`` turns it on). The run's own outputs (map,
trajectory, removed.npz, summary.json) go to ``--run-dir`` (default ``runs/<timestamp>``);
``dynfilter run --resume RUN_DIR`` continues an interrupted filter, its bag or folder too.
"""

from __future__ import annotations

from pathlib import Path

import click

from ..errors import UserError
from .choices import FORMATS, MODES, STORAGES

__all__ = ["filter_recording", "filter_config", "make_filter_command"]


def filter_config(input_path: Path, output: Path, *, format_: str = "auto", mode: str = "drop", storage: str = "auto"):
    """The pipeline config (a dict of tables) ``dynfilter filter`` runs."""
    from ..sensor_guess import config_for_input

    if storage != "auto" and format_ not in ("auto", "rosbag"):
        raise UserError(f"--storage {storage} is a bag's storage: it needs --format rosbag, not --format {format_}")
    config = config_for_input(Path(input_path))
    output = Path(output).absolute()
    if format_ == "auto" and storage != "auto":  # a storage asks for a bag
        format_ = "rosbag"
    if format_ == "auto" and output.suffix.lower() == ".bag":  # (its storage: ROS 1, the scans writer's rule)
        format_ = "rosbag"
    config.setdefault("output", {})["scans"] = {
        "format": format_,
        "path": str(output),
        "mode": mode,
        "storage": storage,
    }
    config.setdefault("rerun", {})["enabled"] = False
    return config


def filter_recording(
    input_path: Path,
    output: Path,
    *,
    format_: str = "auto",
    mode: str = "drop",
    storage: str = "auto",
    overrides=(),
    max_frames: int | None = None,
    run_dir: Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Run ``dynfilter filter``; returns the run's summary."""
    from ..config import apply_overrides, validate_config
    from ..pipeline import run_pipeline

    # The tables come from the command line: errors name the command, not a file.
    source = "dynfilter filter"
    raw = filter_config(input_path, output, format_=format_, mode=mode, storage=storage)
    config = validate_config(apply_overrides(raw, overrides, source=source), source=source, overrides=overrides)
    return run_pipeline(config, output_dir=run_dir, max_frames=max_frames, progress=progress, overwrite=overwrite)


def make_filter_command(set_option, print_run, stop_signals) -> click.Command:
    """The ``filter`` command, given the command line's shared ``--set`` option and run helpers
    (passed in: this module never imports :mod:`dynfilter.cli`, which may be running as ``__main__``)."""

    @click.command("filter")
    @click.argument("input_path", metavar="INPUT", type=click.Path(path_type=Path, exists=True))
    @click.option(
        "--output", "output", required=True, type=click.Path(path_type=Path), help="The filtered bag or folder."
    )
    @click.option(
        "--format",
        "format_",
        type=click.Choice(FORMATS),
        default="auto",
        show_default=True,
        help="auto: a bag from a bag input (or when OUT ends in .bag), a KITTI-style folder otherwise.",
    )
    @click.option(
        "--mode",
        type=click.Choice(MODES),
        default="drop",
        show_default=True,
        help="Drop the removed points, or keep them flagged (a 'dynamic' field; SemanticKITTI labels).",
    )
    @click.option(
        "--storage", type=click.Choice(STORAGES), default="auto", show_default=True, help="The bag's storage."
    )
    @set_option
    @click.option("--max-frames", type=click.IntRange(min=1), help="Stop after N frames.")
    @click.option(
        "--run-dir", type=click.Path(path_type=Path), help="The run's own outputs (default runs/<timestamp>/)."
    )
    @click.option("--overwrite", is_flag=True, help="Replace another run's outputs and scans there.")
    @click.option("--no-progress", is_flag=True, help="No progress bar.")
    def filter_command(
        input_path, output, format_, mode, storage, overrides, max_frames, run_dir, overwrite, no_progress
    ):
        """Write INPUT's scans with the people removed, for any SLAM: dynfilter filter in.bag --output out.bag.

        Resume an interrupted one with dynfilter run --resume RUN_DIR (the run folder it printed).
        """
        # SIGTERM is handled as Ctrl-C (as by dynfilter run): the bag or folder is finished up to the last frame.
        with stop_signals():
            summary = filter_recording(
                input_path,
                output,
                format_=format_,
                mode=mode,
                storage=storage,
                overrides=overrides,
                max_frames=max_frames,
                run_dir=run_dir,
                overwrite=overwrite,
                progress=not no_progress,
            )
        print_run(summary)
        click.echo(f"filtered scans in {Path(output).absolute()}")

    return filter_command
