"""The ``dynfilter`` command line: parse, then delegate.

Exit codes:

=====  ======================================================================
0      the run is complete
1      a bug in dynfilter: Python's traceback is printed
2      a user error (a bad config, a missing or unreadable file, a folder in use,
       no frame readable) or a plugin that returned unusable data: one line, the
       file / plugin named; ``--debug`` adds the traceback and still exits with 2
3      the run is complete but skipped more than ``[pipeline] max_skipped_share``
       of its frames
130    Ctrl-C (SIGINT), also during start-up; the last line says what the outputs cover
143    SIGTERM (systemd, docker stop): handled as Ctrl-C, outputs flushed
=====  ======================================================================
"""

from __future__ import annotations

import sys

try:  # a Ctrl-C while the command line itself is being imported ends cleanly too
    import json
    import logging
    from pathlib import Path

    import click

    from .errors import RunTerminated, UserError, stopped_outputs
except KeyboardInterrupt:
    sys.stderr.write("interrupted during start-up\n")
    raise SystemExit(130) from None

EXIT_USER_ERROR = 2
EXIT_TOO_MANY_SKIPPED = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 128 + 15
# A bug is not caught: Python prints its traceback and exits with 1.

#: Whether the command runs as this process's command line (True) or for an in-process caller.
_WHOLE_PROCESS = [False]


def _stopped(stop: BaseException | None) -> None:
    """Say how far the run got when Ctrl-C or SIGTERM stopped it, and exit with the signal's code."""
    terminated = isinstance(stop, RunTerminated)
    outputs = stopped_outputs(stop) or "during start-up, before any frame: no run's outputs were started"
    click.echo(f"{'terminated (SIGTERM)' if terminated else 'interrupted'} {outputs}", err=True)
    sys.exit(EXIT_TERMINATED if terminated else EXIT_INTERRUPTED)


class _Group(click.Group):
    def main(self, *args, **kwargs):
        kwargs.setdefault("standalone_mode", False)
        # The arguments given (in-process callers, click's CliRunner), else the command line.
        argv = kwargs.get("args", args[0] if args else None)
        debug = "--debug" in (sys.argv[1:] if argv is None else list(argv))
        _WHOLE_PROCESS[0] = argv is None  # the command line of this process, which exits when it ends
        try:
            return super().main(*args, **kwargs)
        except click.exceptions.Exit as exit_:
            sys.exit(exit_.exit_code)
        except click.ClickException as error:
            error.show()
            sys.exit(EXIT_USER_ERROR)
        except click.exceptions.Abort as abort:
            # click turns Ctrl-C (KeyboardInterrupt) into Abort before it gets here; dynfilter never prompts.
            _stopped(abort.__cause__)
        except KeyboardInterrupt as stop:  # (RunTerminated too)
            _stopped(stop)
        except UserError as error:
            if debug:
                import traceback

                traceback.print_exc()
            click.echo(f"error: {error}", err=True)
            sys.exit(EXIT_USER_ERROR)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show debug logs and tracebacks for user errors too.")
@click.version_option(package_name="dynfilter")
def main(debug: bool) -> None:
    """dynfilter: remove people (and other dynamic objects) from LiDAR scans before SLAM."""
    logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


_set_option = click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="TABLE.KEY=VALUE",
    help="Override a config value (TOML syntax), e.g. --set backend.voxel_size=0.2.",
)


@main.command()
@click.argument("config", required=False, type=click.Path(path_type=Path))
@click.option(
    "--input",
    "input_path",
    type=click.Path(path_type=Path),
    help="Run the default pipeline on a recording; the sensor is guessed from what PATH is.",
)
@_set_option
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop after N frames.")
@click.option(
    "--output", "output_dir", type=click.Path(path_type=Path), help="Output folder (default runs/<timestamp>/)."
)
@click.option("--spawn", is_flag=True, help="Open the rerun viewer and stream to it live.")
@click.option(
    "--resume",
    "resume_dir",
    type=click.Path(path_type=Path),
    help="Continue an interrupted run in RUN_DIR (recorded inputs) with its own config; "
    "--max-frames is a total over the whole run (default: the first part's).",
)
@click.option(
    "--overwrite", is_flag=True, help="Replace another run's outputs in the output folder (only dynfilter's own files)."
)
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def run(config, input_path, overrides, max_frames, output_dir, spawn, resume_dir, overwrite, no_progress):
    """Run a pipeline: dynfilter run pipeline.toml.

    Exit codes: 0 complete; 2 user error (or a plugin's unusable data); 3 complete but
    more than [pipeline] max_skipped_share of the frames skipped; 130 Ctrl-C;
    143 SIGTERM; 1 a bug.
    """
    # SIGTERM is handled as Ctrl-C: the run stops, flushes its outputs and says "interrupted".
    with _stop_signals():
        _run(config, input_path, overrides, max_frames, output_dir, spawn, resume_dir, overwrite, no_progress)


def _run(config, input_path, overrides, max_frames, output_dir, spawn, resume_dir, overwrite, no_progress):
    from .evaluation import format_metrics
    from .pipeline import resume_run, run_pipeline
    from .sensor_guess import config_for_input

    if resume_dir is not None:
        given = [
            name
            for name, value in (
                ("a config argument", config),
                ("--input", input_path),
                ("--set", overrides),
                ("--output", output_dir),
                ("--overwrite", overwrite),
            )
            if value
        ]
        if given:
            raise UserError(
                f"--resume {resume_dir} continues that run with its own config and folder; "
                f"it takes no {', '.join(given)} (only --max-frames and --no-progress)"
            )
        summary = resume_run(resume_dir, max_frames=max_frames, progress=not no_progress)
    else:
        if config is None and input_path is None:
            raise UserError(
                "give a pipeline config (dynfilter run pipeline.toml) or --input PATH (a recording); "
                "to try dynfilter without either, run: dynfilter demo"
            )
        if (config is None) == (input_path is None):
            raise UserError("give a pipeline config (dynfilter run pipeline.toml) or --input PATH, not both or neither")
        source = config if config is not None else config_for_input(input_path)
        summary = run_pipeline(
            source,
            output_dir=output_dir,
            max_frames=max_frames,
            overrides=overrides,
            progress=not no_progress,
            spawn=spawn or None,
            overwrite=overwrite,
        )
    _print_run(summary)
    if "metrics" in summary:
        click.echo(format_metrics(summary["metrics"]))
    if summary.get("too_many_skipped"):
        click.echo(
            f"error: {len(summary['skipped_frames'])} of "
            f"{len(summary['skipped_frames']) + summary['frames']} frames skipped, more than "
            f"[pipeline] max_skipped_share = {summary['config']['pipeline']['max_skipped_share']:g}",
            err=True,
        )
        sys.exit(EXIT_TOO_MANY_SKIPPED)


@main.command()
@click.argument("config", type=click.Path(path_type=Path))
@_set_option
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop after N scans.")
@click.option(
    "--output", "output_dir", type=click.Path(path_type=Path), help="Output folder (default runs/<timestamp>/)."
)
@click.option("--overwrite", is_flag=True, help="Replace another run's outputs in the output folder.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def relay(config, overrides, max_frames, output_dir, overwrite, no_progress):
    """Live relay: filtered VLP-16 packets out to [relay] address:port (docs/relay.md)."""
    from .relay import format_relay, relay_command

    with _stop_signals():  # stops, flushes, as for run
        summary = relay_command(config, overrides, output_dir, max_frames, overwrite, not no_progress)
    _print_run(summary)
    click.echo(format_relay(summary["relay"]))


def _stop_signals():
    """The run commands' Ctrl-C and SIGTERM (:func:`.run_signals.stop_signals`); ignored after the first
    when this process exits next (run from the command line, not by an in-process caller)."""
    from .run_signals import stop_signals

    return stop_signals(leave_ignored=_WHOLE_PROCESS[0])


def _print_run(summary: dict) -> None:
    click.echo(
        f"{summary['frames']} frames, {summary['points_removed']} of {summary['points_in']} points removed"
        f"{'' if summary['complete'] else ' (incomplete: ' + str(summary['interrupted']) + ')'}"
    )
    if summary["skipped_frames"]:
        click.echo(
            f"skipped {len(summary['skipped_frames'])} frames: "
            + "; ".join(f"{s['frame']}: {s['reason']}" for s in summary["skipped_frames"][:5])
        )
    click.echo(f"outputs in {summary['output_dir']}")


@main.command()
@click.option("--kind", type=click.Choice(["sensor", "detector", "removal", "backend"]), help="Only this kind.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--distribution", help="Only the providers of this distribution (dynfilter: the built-in ones).")
@click.option("--markdown", is_flag=True, help="A Markdown options reference (docs/options.md is this output).")
@click.option(
    "--write",
    "write_path",
    type=click.Path(path_type=Path, dir_okay=False),
    help="With --markdown: write the reference, under its generated-file header, to this file.",
)
def plugins(kind, distribution, as_json, markdown, write_path):
    """List every provider: kind, name, distribution, version, description and options."""
    from .plugins import load_registry

    entries = [
        e
        for e in load_registry().all()
        if (kind is None or e.kind == kind) and (distribution is None or e.distribution == distribution)
    ]
    if write_path is not None and not markdown:
        raise UserError("--write PATH: only with --markdown (it writes the options reference)")
    if markdown:
        reference = _markdown_reference(entries)
        if write_path is None:
            click.echo(reference)
        else:
            write_path.write_text(OPTIONS_REFERENCE_HEADER + reference + "\n", encoding="utf-8")
        return
    if as_json:
        click.echo(
            json.dumps(
                [
                    {
                        "kind": e.kind,
                        "name": e.name,
                        "distribution": e.distribution,
                        "version": e.version,
                        "description": e.provider.description,
                        "options": [
                            {"name": o.name, "type": o.type_name, "default": _plain(o.default), "help": o.help}
                            for o in e.provider.options
                        ],
                    }
                    for e in entries
                ],
                indent=2,
            )
        )
        return
    for e in entries:
        click.echo(f"{e.kind:<9} {e.name:<20} {e.distribution} {e.version}  {e.provider.description}")
        for o in e.provider.options:
            click.echo(f"{'':<11}{o.name} ({o.type_name}, default {_plain(o.default)!r}): {o.help}")


def _plain(value):
    return str(value) if isinstance(value, Path) else value


#: What ``--write`` puts above the reference: docs/options.md is this header plus ``--markdown``'s output.
OPTIONS_REFERENCE_HEADER = (
    "# Options reference\n\n"
    "<!-- Generated: `dynfilter plugins --markdown --distribution dynfilter --write docs/options.md`. "
    "Do not edit; tests/test_docs.py fails when this file is stale. -->\n\n"
)


def _markdown_reference(entries) -> str:
    from .config_tables import CORE_TABLES, removal_stage_tables

    def table(options) -> list[str]:
        rows = ["| key | type | default | meaning |", "|---|---|---|---|"]
        for o in options:
            default = "(required)" if o.required else f"`{_plain(o.default)!r}`"
            choices = f" One of {', '.join(f'`{c}`' for c in o.choices)}." if o.choices else ""
            rows.append(f"| `{o.name}` | {o.type_name} | {default} | {o.help}.{choices} |".replace("..", "."))
        return rows

    lines = []
    from .scans_out.options import SCANS_OPTIONS, SCANS_TABLE

    sub_tables = [(SCANS_TABLE, SCANS_OPTIONS), *((f"removal.{k}", v) for k, v in removal_stage_tables().items())]
    for name, options in [*CORE_TABLES.items(), *sub_tables]:
        lines += [f"## `[{name}]`", "", *table(options), ""]
    for e in entries:
        # The distribution without its version: a release must not make the committed reference stale.
        lines += [f"## {e.kind} `{e.name}` ({e.distribution})", "", e.provider.description + ".", ""]
        if e.provider.options:
            lines += [*table(e.provider.options), ""]
    return "\n".join(lines)


@main.command("eval")
@click.argument("run_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
def eval_(run_dir):
    """Score RUN_DIR against its sensor's ground truth; writes metrics.json."""
    from .evaluation import evaluate_run, format_metrics

    click.echo(format_metrics(evaluate_run(run_dir)))


@main.command()
@click.argument("run_dir", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--web", is_flag=True, help="Serve the web viewer even where a display is available.")
@click.option(
    "--bind", default="127.0.0.1", show_default=True, help="Address the viewer listens on (0.0.0.0: every interface)."
)
@click.option(
    "--port", type=click.IntRange(1, 65535), default=9090, show_default=True, help="HTTP port of the web viewer."
)
@click.option(
    "--grpc-port",
    type=click.IntRange(1, 65535),
    default=9876,
    show_default=True,
    help="Port of the viewer's gRPC server (the web viewer reads the recording from it).",
)
def view(run_dir, web, bind, port, grpc_port):
    """Open RUN_DIR's recording.rrd in the rerun viewer.

    Without a display (DISPLAY and WAYLAND_DISPLAY unset) rerun's web viewer is served
    on 127.0.0.1 instead and its URL printed: open it in a browser (through an SSH
    tunnel from another machine: ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST).
    """
    import subprocess

    from .outputs import RECORDING_FILE
    from .viewer import has_display, viewer_command, web_viewer_command, web_viewer_url

    recording = Path(run_dir) / RECORDING_FILE
    if not recording.is_file():
        raise UserError(f"no {RECORDING_FILE} in {run_dir} (was the run made with [rerun] enabled = false?)")
    if has_display() and not web:
        raise SystemExit(subprocess.call(viewer_command(recording, bind=bind, port=grpc_port)))
    if not web:
        click.echo("no display (DISPLAY and WAYLAND_DISPLAY are unset): serving the web viewer instead", err=True)
    click.echo(f"open {web_viewer_url(bind, port, grpc_port)} in a browser (Ctrl-C stops the viewer)")
    try:
        code = subprocess.call(
            web_viewer_command(recording, bind=bind, web_port=port, grpc_port=grpc_port), stdin=subprocess.DEVNULL
        )
    except KeyboardInterrupt:
        code = 0
    raise SystemExit(code)


@main.command()
@_set_option
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop after N frames.")
@click.option(
    "--output", "output_dir", type=click.Path(path_type=Path), help="Output folder (default runs/<timestamp>/)."
)
@click.option("--spawn", is_flag=True, help="Open the rerun viewer and stream to it live.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--print-config", is_flag=True, help="Print the demo's pipeline.toml and exit (a start for your own).")
def demo(overrides, max_frames, output_dir, spawn, no_progress, print_config):
    """Run the built-in demo: people in the simulated corridor, removed before ICP (no downloads).

    Writes the usual outputs (map, trajectory, removed points, recording.rrd) and
    overview.png, gt.tum and metrics.json into the output folder.
    """
    from importlib import resources

    from .evaluation import format_metrics
    from .pipeline import run_pipeline

    demo_config = resources.files("dynfilter").joinpath("demo.toml")
    if print_config:
        click.echo(demo_config.read_text(encoding="utf-8"), nl=False)
        return
    with _stop_signals(), resources.as_file(demo_config) as config_path:  # Ctrl-C and SIGTERM as for run
        summary = run_pipeline(
            config_path,
            output_dir=output_dir,
            max_frames=max_frames,
            overrides=overrides,
            progress=not no_progress,
            spawn=spawn or None,
        )
    _print_run(summary)
    if "metrics" in summary:
        click.echo(format_metrics(summary["metrics"]))
    click.echo(f"look at it: {Path(summary['output_dir']) / 'overview.png'}, or dynfilter view {summary['output_dir']}")


@main.command()
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path, exists=True, dir_okay=False))
@click.option(
    "--config", "config_path", type=click.Path(path_type=Path), help="Use the [detector] of this pipeline.toml."
)
@_set_option
@click.option("--json", "json_out", type=click.Path(path_type=Path), help="Write the detections as JSON.")
@click.option("--draw", "draw_dir", type=click.Path(path_type=Path), help="Save annotated images in DIR.")
def detect(images, config_path, overrides, json_out, draw_dir):
    """Run the configured detector (default yolo) on image files and print the detections."""
    from .config import load_detector_config
    from .image_detection import detect_images

    detector = load_detector_config(config_path, overrides).build()
    rows = detect_images(detector, list(images), json_out=json_out, draw_dir=draw_dir)
    for row in rows:
        x1, y1, x2, y2 = row["box"]
        click.echo(f"{row['file']}\t{row['class']}\t{row['score']:.3f}\t{x1:.1f} {y1:.1f} {x2:.1f} {y2:.1f}")


@main.command()
@click.argument("config", type=click.Path(path_type=Path))
@_set_option
@click.option("--max-frames", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--output", "output_dir", type=click.Path(path_type=Path))
def bench(config, overrides, max_frames, output_dir):
    """Time a pipeline: frames/s and the per-stage table (median and p95 ms)."""
    import tempfile

    from .pipeline import run_pipeline

    overrides = list(overrides)
    if not any(o.startswith("rerun.") for o in overrides):
        overrides.append("rerun.enabled=false")  # timing the pipeline, not the logger, unless asked
    with tempfile.TemporaryDirectory() as scratch:
        summary = run_pipeline(
            config,
            output_dir=output_dir or Path(scratch) / "bench",
            max_frames=max_frames,
            overrides=overrides,
            progress=True,
        )
    click.echo(format_timings(summary))


def format_timings(summary: dict) -> str:
    timings = summary["timings_ms"]
    total = sum(t["median"] for t in timings.values())
    lines = [f"{'stage':<10}{'median ms':>11}{'p95 ms':>9}"]
    for stage, t in timings.items():
        lines.append(f"{stage:<10}{t['median']:>11.2f}{t['p95']:>9.2f}")
    lines.append(
        f"{'sum':<10}{total:>11.2f}   ({1000.0 / total if total else float('inf'):.1f} frames/s at the median)"
    )
    return "\n".join(lines)


# Registered last: the command takes the shared --set option and run helpers defined above.
from .scans_out.filter_command import make_filter_command  # noqa: E402

main.add_command(make_filter_command(_set_option, _print_run, _stop_signals))
from .cli_batch import batch  # noqa: E402 -- its own module; Ray is imported only when a batch runs

main.add_command(batch)


if __name__ == "__main__":
    main()
