"""``dynfilter batch pipeline.toml INPUT...``: the command line of :mod:`dynfilter.batch`.

Exit codes: 0 every recording complete; 2 a user error before any work (bad config, an INPUT
that is no recording, OUT in use by another batch, Ray not installed or not reachable); 4 the
batch ran to the end but some recordings failed (``batch.json`` says why); 130 Ctrl-C.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from .errors import UserError

__all__ = ["batch", "EXIT_SOME_FAILED"]

EXIT_SOME_FAILED = 4


@click.command()
@click.argument("config", type=click.Path(path_type=Path))
@click.argument("inputs", nargs=-1, required=True)
@click.option(
    "--output", "output_dir", type=click.Path(path_type=Path), help="Batch folder (default runs/batch-<timestamp>/)."
)
@click.option(
    "--ray", "ray_address", help="Join this Ray cluster (e.g. 10.0.0.1:6379; default RAY_ADDRESS, else a local Ray)."
)
@click.option(
    "--workers", type=click.IntRange(min=1), help="At most N recordings at once (default: as many as Ray fits)."
)
@click.option(
    "--retries",
    type=click.IntRange(min=0),
    default=2,
    show_default=True,
    help="Runs again a recording whose worker died (killed, out of memory) this many times.",
)
@click.option(
    "--set", "overrides", multiple=True, metavar="TABLE.KEY=VALUE", help="Override a config value for every recording."
)
@click.option("--max-frames", type=click.IntRange(min=1), help="Stop each run after N frames.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def batch(config, inputs, output_dir, ray_address, workers, retries, overrides, max_frames, no_progress):
    """Run a pipeline over many recordings, one Ray task each: dynfilter batch pipeline.toml 'bags/*.bag'.

    Each INPUT is a recording (anything `dynfilter run --input` recognises) or a glob. Outputs go
    to OUT/<recording name>/ as with dynfilter run, with OUT/batch.json, batch.csv and batch.png.
    Run again with the same OUT: complete recordings are skipped, interrupted ones resumed.
    """
    try:
        import ray  # noqa: F401
    except ImportError:
        raise UserError(
            'dynfilter batch runs on Ray, which is not installed: pip install "dynfilter[cluster]"'
        ) from None
    from .batch import BatchSettings, run_batch
    from .batch.report import BATCH_CSV, BATCH_JSON, BATCH_PLOT, format_table

    if output_dir is None:
        from datetime import datetime

        output_dir = Path("runs") / f"batch-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    settings = BatchSettings(
        config=config, inputs=tuple(inputs), output_dir=output_dir, overrides=tuple(overrides), ray_address=ray_address,
        workers=workers, retries=retries, max_frames=max_frames, progress=not no_progress,
    )  # fmt: skip
    results = run_batch(settings)
    click.echo(format_table(results))
    click.echo(f"results in {Path(results['batch']['output_dir']) / BATCH_JSON}, {BATCH_CSV} and {BATCH_PLOT}")
    if results["batch"]["failed"]:
        sys.exit(EXIT_SOME_FAILED)
