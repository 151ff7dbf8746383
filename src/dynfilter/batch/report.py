"""The batch's results: ``batch.json`` (everything), ``batch.csv`` (one flat row per recording),
the table printed at the end and ``batch.png`` (time per recording, removed share, failures)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from ..outputs import atomic_path, write_json

__all__ = ["write_results", "format_table", "plot_batch", "csv_rows", "BATCH_JSON", "BATCH_CSV", "BATCH_PLOT"]

BATCH_JSON = "batch.json"
BATCH_CSV = "batch.csv"
BATCH_PLOT = "batch.png"

#: The CSV's first columns; the per-stage timings (``ms_<stage>``) and the metrics (``metrics.<path>``) follow.
CSV_COLUMNS = (
    "name", "status", "reused", "frames", "resumed_frames", "skipped_frames", "points_in", "points_removed",
    "removed_share", "wall_s", "ms_per_frame_total",
)  # fmt: skip


def write_results(out: Path, results: dict) -> None:
    write_json(out / BATCH_JSON, results)
    rows = csv_rows(results["recordings"])
    columns = list(CSV_COLUMNS)
    for row in rows:
        columns += [key for key in row if key not in columns and key not in ("error", "input", "output_dir")]
    columns += ["error", "input", "output_dir"]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_path(out / BATCH_CSV) as temporary:
        temporary.write_text(text.getvalue(), encoding="utf-8")


def csv_rows(records: list[dict]) -> list[dict]:
    """Flat rows: per-stage timings as ``ms_<stage>``, every scalar metric as ``metrics.<path>``."""
    rows = []
    for record in records:
        row = {key: record[key] for key in (*CSV_COLUMNS, "error", "input", "output_dir")}
        row.update({f"ms_{stage}": value for stage, value in record["ms_per_frame"].items()})
        row.update(_flat(record["metrics"] or {}, "metrics"))
        rows.append(row)
    return rows


def _flat(node, prefix: str) -> dict:
    flat = {}
    for key, value in node.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}.{key}"))
        elif isinstance(value, (int, float, str, bool)) or value is None:
            flat[f"{prefix}.{key}"] = value
    return flat


def format_table(results: dict) -> str:
    """The final table: one line per recording, then the totals."""
    header = results["batch"]
    lines = [f"{'recording':<28}{'status':<10}{'frames':>7}{'removed %':>10}{'ms/frame':>10}{'wall s':>8}  error"]
    for row in results["recordings"]:
        status = "done" if row["reused"] else row["status"]
        wall = "-" if row["wall_s"] is None else f"{row['wall_s']:.1f}"
        error = _short_error(row)[:70]
        lines.append(
            f"{row['name'][:27]:<28}{status:<10}{row['frames']:>7}{100 * row['removed_share']:>10.2f}"
            f"{row['ms_per_frame_total']:>10.1f}{wall:>8}  {error}"
        )
    lines.append(
        f"{header['recordings']} recordings: {header['complete']} complete ({header['reused']} done earlier), "
        f"{header['failed']} failed; {header['frames']} frames in {header['wall_s']:.1f} s"
    )
    return "\n".join(lines)


def plot_batch(results: dict, path: Path) -> Path:
    """Three panels over the recordings: wall time (failed in red), ms per frame by stage, share removed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["recordings"]
    names = [row["name"] for row in rows]
    y = list(range(len(rows)))
    height = max(2.5, 0.28 * len(rows) + 1.4)
    figure, (wall_axis, stage_axis, share_axis) = plt.subplots(1, 3, figsize=(15, height), sharey=True)
    colours = {"complete": "tab:blue", "failed": "tab:red"}
    walls = [row["wall_s"] or 0.0 for row in rows]
    wall_axis.barh(y, walls, color=[("0.7" if row["reused"] else colours[row["status"]]) for row in rows])
    wall_axis.set_yticks(y, names, fontsize=7)
    wall_axis.invert_yaxis()
    wall_axis.set_xlabel("wall time of the run, s (grey: done by an earlier batch, red: failed)")
    left = [0.0] * len(rows)
    stages = list(dict.fromkeys(stage for row in rows for stage in row["ms_per_frame"]))
    palette = plt.get_cmap("viridis")
    for number, stage in enumerate(stages):
        values = [row["ms_per_frame"].get(stage, 0.0) for row in rows]
        stage_axis.barh(y, values, left=left, label=stage, color=palette(number / max(1, len(stages) - 1)))
        left = [a + b for a, b in zip(left, values)]
    if stages:
        stage_axis.legend(fontsize=7, loc="lower right")
    stage_axis.set_xlabel("mean ms per frame, by stage")
    shares = [100 * row["removed_share"] for row in rows]
    share_axis.barh(y, shares, color="tab:green")
    share_axis.set_xlim(0, max(1.0, 1.15 * max(shares, default=0.0)))
    share_axis.set_xlabel("points removed, % of the points read (failed: why)")
    for index, row in enumerate(rows):
        if row["status"] == "failed":
            share_axis.text(0, index, " " + _short_error(row), va="center", fontsize=7, color="tab:red", clip_on=True)
    header = results["batch"]
    figure.suptitle(
        f"dynfilter batch: {header['recordings']} recordings, {header['complete']} complete, "
        f"{header['failed']} failed, {header['frames']} frames, {header['wall_s']:.0f} s"
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _short_error(row: dict) -> str:
    """The first line of a record's error, without the recording's path it usually starts with."""
    if not row["error"]:
        return ""
    first = row["error"].splitlines()[0]
    return first.removeprefix(f"{row['input']}: ").replace(row["input"] + "/", "")
