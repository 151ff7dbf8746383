"""Write ``docs/benchmarks.md`` from the summaries in ``bench_results/``.

Every table of measured figures in the docs comes from here, so that a figure is
written once (in the benchmark's JSON) and the docs cannot drift from it:
``tests/test_docs.py`` fails when the committed ``docs/benchmarks.md`` differs from
what this script writes, and when the README's headline table differs from
:func:`headline_table`.

Run: ``python examples/make_benchmarks_doc.py`` (after a benchmark re-run; then commit
the JSON and the page together). ``--check`` exits 1 when the page is stale.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_io import read_summary  # noqa: E402  (examples/ is not a package)

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench_results"
DOC = REPO / "docs" / "benchmarks.md"

#: The paper's rows: (experiment label, JSON key), (method label, JSON key).
EXPERIMENTS = (("1: four standing", "experiment-1"), ("2: one walking", "experiment-2"))
METHODS = (("odometry only", "odometry"), ("ICP without removal", "icp"), ("ICP with removal", "icp+removal"))

#: The removal table's rows (preset, cameras, camera offset in ms) and columns (strategy, label).
REMOVAL_ROWS = (
    ("experiment-1", 1, 0),
    ("experiment-2", 1, 100),
    ("experiment-2", 4, 100),
    ("walkers", 1, 100),
    ("walkers", 4, 0),
    ("walkers", 4, 100),
)
REMOVAL_COLUMNS = (
    ("frustum", "`frustum`"),
    ("frustum +grow", "`frustum` + grow"),
    ("rgbd-cluster-nn", "`rgbd-cluster-nn`"),
    ("rgbd-cluster-nn +grow", "`rgbd-cluster-nn` + grow"),
)

#: The backend table's files, in the order of its rows.
BACKEND_FILES = ("backends_experiments.json", "backends_long.json", "backends_l_corridor.json")


def _fraction(value: float, digits: int = 3) -> str:
    """``0.9935`` -> ``.993``: the removal table's compact fractions; exactly 1 is ``1.0``."""
    if value == 1.0:
        return "1.0"
    return f"{value:.{digits}f}".removeprefix("0")


def _row(*cells: str) -> str:
    """A Markdown table row; an empty cell is ``| |``, as the tables have always been written."""
    return "|" + "|".join(f" {cell} " if cell else " " for cell in cells) + "|"


def _paper_cells(paper: dict):
    """Per row of the paper's tables: the first cells (experiment shown once, method, the paper's map error,
    ours in bold with removal), our figures and whether it is the removal row."""
    for experiment, key in EXPERIMENTS:
        for method, method_key in METHODS:
            ours = paper["ours"][key][method_key]
            removal = method_key == "icp+removal"
            error = f"{ours['map_error_m']:.3f}"
            first = [experiment, method, f"{paper['paper'][key][method_key]:.3f}", f"**{error}**" if removal else error]
            yield first, ours, removal
            experiment = ""


def headline_table(paper: dict) -> str:
    """The README's one short table: the paper's map error and ours, and the people removed in view."""
    rows = [
        "| experiment | method | map error m, paper | map error m, ours | person recall in view |",
        "|---|---|---|---|---|",
    ]
    for first, ours, removal in _paper_cells(paper):
        rows.append(_row(*first, f"{ours['recall_in_view']:.3f}" if removal else "-"))
    return "\n".join(rows)


def paper_table(paper: dict) -> str:
    """The paper's Tables 1 and 2 beside ours (``reproduce_paper.py``)."""
    rows = [
        "| experiment | method | paper | ours | map points > 0.2 m | ATE m | person recall in view "
        "| static kept in view |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for first, ours, removal in _paper_cells(paper):
        recall = f"{ours['recall_in_view']:.3f}" if removal else "-"
        static = f"{ours['static_preservation_in_view']:.4f}" if removal else "-"
        rows.append(_row(*first, f"{ours['map_outlier_fraction']:.3f}", f"{ours['ate_rmse_m']:.3f}", recall, static))
    return "\n".join(rows)


def removal_table(removal: dict) -> str:
    """In-view recall / in-view static kept / recall over all points, per strategy (``bench_removal.py``)."""
    by_key = {(r["preset"], r["cameras"], r["offset_ms"], r["strategy"]): r for r in removal["rows"]}
    rows = [
        "| preset | cameras | offset ms | " + " | ".join(label for _, label in REMOVAL_COLUMNS) + " |",
        "|---|---|---|" + "---|" * len(REMOVAL_COLUMNS),
    ]
    for preset, cameras, offset in REMOVAL_ROWS:
        cells = []
        for strategy, _ in REMOVAL_COLUMNS:
            row = by_key[(preset, cameras, float(offset), strategy)]
            cells.append(
                f"{_fraction(row['recall_in_view'])} / {_fraction(row['static_preservation_in_view'], 4)} / "
                f"{_fraction(row['recall_all'])}"
            )
        rows.append(f"| {preset} | {cameras} | {offset} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def tracking_paragraph(tracking: dict) -> str:
    """People outside the camera's view: ``walkers``, one camera, camera only against tracking + moving."""
    run = next(r for r in tracking["runs"] if r["preset"] == "walkers" and r["cameras"] == 1)
    camera, both = run["variants"]["camera"], run["variants"]["camera+tracking+moving"]
    return (
        f"**People outside the camera's view** (`bench_tracking.py`, `{run['preset']}`, one forward\n"
        f"camera, `{run['strategy']}`): camera only recall {camera['recall']:.3f} "
        f"({camera['recall_out_of_view']:.3f} out of view); with\n"
        f"`[removal.tracking]` and `[removal.moving]` {both['recall']:.3f} "
        f"({both['recall_out_of_view']:.3f} out of view), static kept\n"
        f"{both['static_preservation']:.4f}, person points passed to SLAM "
        f"−{100 * both['scan_people_reduction']:.0f} %, person voxels in the map "
        f"−{100 * both['map_people_reduction']:.1f} %, {both['ms_per_frame_median']:.1f} ms\n"
        f"per frame for both stages."
    )


def pipeline_sentences(pipeline: dict) -> tuple[str, str]:
    """End to end (``bench_pipeline.py``): the backend alone against the whole pipeline, and the map stage."""
    runs = pipeline["results"]
    alone, sequential = runs["backend only"], runs["full, sequential"]
    overlapped, rerun = runs["full, overlapped, 1+1 threads"], runs["full + rerun"]
    stage = sequential["stages_ms"]
    speed = (
        f"backend alone {alone['wall_ms_per_frame']:.1f} ms per frame; the whole pipeline "
        f"{sequential['wall_ms_per_frame']:.1f} ms sequential ({sequential['frames_per_s']:.1f} Hz) and\n"
        f"**{overlapped['wall_ms_per_frame']:.1f} ms overlapped with one thread each for the detector and the "
        f"backend ({overlapped['frames_per_s']:.1f} Hz,\n"
        f"{pipeline['ratio_full_overlapped_1_1']:.2f}× the backend alone)**. In the sequential run, detection "
        f"takes {stage['detect']['median']:.1f} ms median\n"
        f"(p95 {stage['detect']['p95']:.1f}), removal {stage['remove']['median']:.1f} "
        f"({stage['remove']['p95']:.1f}) and registration {stage['register']['median']:.1f} "
        f"({stage['register']['p95']:.1f})."
    )
    map_stage = (
        f"fetched for the outputs, every `flush_every` frames) has a median of "
        f"{sequential['stages_ms']['map']['median']:.0f} ms. With rerun\n"
        f"logging the map every 10 frames, its p95 is {rerun['stages_ms']['map']['p95']:.1f} ms, and the "
        f"observers (files and\nrerun) take {rerun['stages_ms']['observe']['median']:.1f} ms (median)."
    )
    return speed, map_stage


def recorded_table(recorded: dict) -> str:
    """Issue 17 (``bench_pipeline.py --recorded`` and ``--components``): the pipeline on files read from
    disk against KISS-ICP's own API on the same scans, whole run and frame loop; the parts alone."""
    lines = [
        _row("input", "variant", "wall ms", "ratio", "loop ms", "loop ratio", "Hz (loop)", "finish s", "remove ms"),
        _row(*["---"] * 2, *["---:"] * 7),
    ]
    for title, table in recorded["datasets"].items():
        for index, (name, row) in enumerate(table.items()):
            remove = row["stages_ms"].get("remove", {}).get("median")
            lines.append(
                _row(
                    title if index == 0 else "",
                    name,
                    f"{row['wall_ms_per_frame']:.1f}",
                    f"{row['ratio_to_kiss_icp_api']:.2f}",
                    f"{row['loop_ms_per_frame']:.1f}",
                    f"{row['loop_ratio_to_kiss_icp_api']:.2f}",
                    f"{row['loop_frames_per_s']:.1f}",
                    f"{row['finish_s']:.2f}",
                    "-" if remove is None else f"{remove:.1f}",
                )
            )
    parts = recorded.get("components")
    if parts:
        removal = parts["removal_8_people"]
        verified = removal.get("with_verification", {}).get("by_people", {}).get("8")
        inference = parts["yolox_nano_bare_inference"]["1_threads"]["cpu_ms_median"]
        lines += [
            "",
            f"Alone (`--components`): removal of 8 people (ground-truth boxes) "
            f"{removal['by_people']['8']['cpu_ms_median']:.1f} ms CPU for the strategy"
            + (f", {verified['cpu_ms_median']:.1f} with the verification that follows it" if verified else "")
            + f"; ground-truth labelling of {parts['gt_labelling_argoverse']['boxes']} boxes "
            f"{parts['gt_labelling_argoverse']['all_at_once']['wall_ms_median']:.1f} ms; decoding a frame's two PNGs "
            f"{parts['read_vlp16_rgbd']['decode_in_caller_ms_per_frame']['cpu_ms_median']:.1f} ms CPU (off the "
            f"critical path: `read` above); one bare YOLOX-Nano inference {inference:.1f} ms CPU on one thread.",
        ]
    return "\n".join(lines)


def _backend_cell(none: float, removal: float, perfect: float | None) -> str:
    return f"{none:.3f} → **{removal:.3f}**" + ("" if perfect is None else f" ({perfect:.3f})")


def backends_table(results: list[dict]) -> str:
    """Per preset and backend: ATE and map error without → with (perfect) removal (``bench_backends.py``)."""
    rows = ["| preset (frames × seeds) | backend | ATE m | map error m | ms/frame |", "|---|---|---|---|---|"]
    for result in results:
        for preset, data in result["presets"].items():
            summary = {(r["backend"], r["mode"]): r for r in data["summary"]}
            for backend in dict.fromkeys(r["backend"] for r in data["summary"]):
                none, removal = summary[(backend, "none")], summary[(backend, "out-of-view")]
                perfect = summary.get((backend, "perfect"))
                ate = _backend_cell(
                    none["ate_rmse_m_mean"],
                    removal["ate_rmse_m_mean"],
                    None if perfect is None else perfect["ate_rmse_m_mean"],
                )
                error = _backend_cell(
                    none["map_error_m_mean"],
                    removal["map_error_m_mean"],
                    None if perfect is None else perfect["map_error_m_mean"],
                )
                rows.append(
                    f"| {preset} ({data['frames']} × {data['seeds']}) | {backend} | {ate} | {error} | "
                    f"{removal['ms_per_frame_median']:.0f} |"
                )
    return "\n".join(rows)


def backend_speed_list(results: list[dict]) -> str:
    """The range of each default backend's ms per frame (``register``, with removal) over the presets."""

    def ms(backend: str, stop_and_go: bool | None = None) -> str:
        values = [
            round(row["ms_per_frame_median"])
            for result in results
            for preset, data in result["presets"].items()
            if stop_and_go is None or preset.startswith("experiment") == stop_and_go
            for row in data["summary"]
            if row["backend"] == backend and row["mode"] == "out-of-view"
        ]
        return f"{min(values)}–{max(values)}"

    return (
        f"  - `kiss-icp`: {ms('kiss-icp')};\n"
        f"  - `genz-icp`: {ms('genz-icp')};\n"
        f"  - `simple-icp` (point to plane): {ms('simple-icp')};\n"
        f"  - `open3d`: {ms('open3d')};\n"
        f"  - `small-gicp` GICP: {ms('small-gicp', stop_and_go=False)} at 10 Hz, where its target (KD-tree and "
        f"covariances) is\n    rebuilt only when the local map takes a scan, and "
        f"{ms('small-gicp', stop_and_go=True)} stop-and-go, where every\n"
        f"    scan is taken. Its VGICP takes {ms('small-gicp vgicp')}, but is far less accurate here."
    )


#: The backends in their default configuration, in the order the prose names them.
DEFAULT_BACKENDS = ("simple-icp", "kiss-icp", "open3d", "small-gicp", "genz-icp")


def _summary_rows(result: dict, preset: str) -> dict:
    return {(r["backend"], r["mode"]): r for r in result["presets"][preset]["summary"]}


def _change(rows: dict, backend: str, mode: str, key: str = "ate_rmse_m_mean") -> float:
    """Percent change of ``key`` from no removal to ``mode``."""
    return 100.0 * (rows[(backend, mode)][key] / rows[(backend, "none")][key] - 1.0)


def _percent(value: float) -> str:
    return f"{value:.0f} %".replace("-", "−")


def _names(backends: list[str]) -> str:
    quoted = [f"`{b}`" for b in backends]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " and " + quoted[-1]


def long_map_fall(long: dict) -> str:
    """The range of the map error's fall with removal over every scan-matching backend on ``long``."""
    rows = _summary_rows(long, "long")
    falls = [
        -_change(rows, b, "out-of-view", "map_error_m_mean")
        for b, mode in rows
        if mode == "out-of-view" and b != "odometry"
    ]
    return f"{min(falls):.0f}–{max(falls):.0f} %"


def long_trajectory_bullet(long: dict, seeds: dict) -> str:
    """Removal's effect on the ATE on ``long``: one seed of every default backend, then three seeds."""
    one, three = _summary_rows(long, "long"), _summary_rows(seeds, "long")
    n = seeds["presets"]["long"]["seeds"]
    changes = [f"`{b}` {_percent(_change(one, b, 'out-of-view'))}" for b in DEFAULT_BACKENDS]
    falls = [f"{-_change(three, b, 'out-of-view'):.0f} %" for b in DEFAULT_BACKENDS]
    wins = {b: three[(b, "out-of-view")]["ate_lower_than_none_in"] for b in DEFAULT_BACKENDS}
    every = [b for b in DEFAULT_BACKENDS if wins[b] == n]
    some = [b for b in DEFAULT_BACKENDS if wins[b] < n]
    counts = sorted({wins[b] for b in some})
    kiss_perfect = f"{-_change(one, 'kiss-icp', 'perfect'):.0f} %"
    simple_perfect = "raises" if _change(one, "simple-icp", "perfect") > 0 else "lowers"
    return (
        "- **The trajectory on `long`** (three standing people, three walkers). Removal lowers\n"
        f"  the ATE of every backend in its default configuration: {changes[0]},\n"
        f"  {', '.join(changes[1:-1])}, {changes[-1]}. Perfect\n"
        f"  removal lowers `kiss-icp`'s by {kiss_perfect}. Over {n} seeds (`--seeds-long {n}`, the default\n"
        f"  backends only; `bench_results/backends_long_seeds3`) the means fall by {', '.join(falls[:2])},\n"
        f"  {', '.join(falls[2:-1])} and {falls[-1]}. {_names(every)} fall in every seed,\n"
        f"  {_names(some)} in {' or '.join(str(c) for c in counts)} of {n}. Perfect removal {simple_perfect} "
        "`simple-icp`'s ATE,\n"
        "  so for it the walkers removed are worth about as much as the standing people lost\n"
        f"  (who are landmarks); it lowers `kiss-icp`'s by {kiss_perfect}, so the people that the\n"
        "  out-of-view removal misses still cost `kiss-icp`."
    )


def experiment_1_changes(experiments: dict) -> str:
    """Removal's effect on each default backend's mean ATE on ``experiment-1``."""
    rows = _summary_rows(experiments, "experiment-1")
    changes = [f"`{b}` {_percent(_change(rows, b, 'out-of-view'))}" for b in DEFAULT_BACKENDS]
    before, after = (rows[("genz-icp", mode)]["ate_rmse_m_mean"] for mode in ("none", "out-of-view"))
    return f"{', '.join(changes[:3])},\n    {', '.join(changes[3:])} ({before:.4f} → {after:.4f} m)"


def long_runs_list(simulated: dict, loopback: dict) -> str:
    """The 10,000-frame simulated run and the live VLP-16 over loopback (``long_run.py``)."""
    skipped = (
        "no frame skipped" if simulated["skipped_frames"] == 0 else f"{simulated['skipped_frames']} frames skipped"
    )
    lost = "none lost" if loopback["skipped_frames"] == 0 else f"{loopback['skipped_frames']} lost"
    end = "clean end" if loopback["status"] == "complete" else f"ended {loopback['status']}"
    return (
        f"- {simulated['frames']:,} simulated frames with `{simulated['backend']}`: peak RSS "
        f"{simulated['peak_rss_mb']:.0f} MB, flat after frame {simulated['rss_flat_after']:,}\n"
        f"  ({simulated['rss_slope_mb_per_1000_frames']:+.1f} MB per 1,000 frames), {skipped}, "
        f"{simulated['elapsed_s']:,.0f} s;\n"
        f"- a live VLP-16 over loopback with {100 * loopback['loss']:.0f} % packet loss and a "
        f"{loopback['pause_s']:.0f} s silence: {loopback['frames']} scans, {loopback['flagged_frames']}\n"
        f"  flagged, {lost}, {end}."
    )


def street_setup(real_data: dict) -> str:
    """Issue 16 (``eval_real_data.py``): the latest run's ground-truth boxes and street setup, centre-read
    labels, people within 40 m in view."""
    runs = real_data["issue16"]
    street = runs[[key for key in runs if key.endswith(":street profile")][-1]]
    truth = street["argoverse_ground_truth_scores"]["centre"]["all"]["within_40m"]
    found = street["argoverse_scores"]["centre"]["all"]["within_40m"]
    return (
        f"{truth['recall']:.3f} / {truth['precision']:.3f} and the street setup -- `lidar-guided` with "
        f'`profile = "street"` -- {found["recall"]:.3f} / {found["precision"]:.3f} within 40 m,\n'
        f"{found['half_removed_5_points']} of {found['people_5_points']} people half removed, 0016 "
        f"{street['kitti_tracking_0016']['found']} of {street['kitti_tracking_0016']['ground_truth']}, KITTI raw "
        f"{street['kitti_raw']['false_points']} false points, {street['timing']['ratio']:.1f} full-image inferences"
    )


def render(results_dir: Path = RESULTS) -> str:
    """The whole of ``docs/benchmarks.md``: the prose below with its tables filled in from ``results_dir``."""
    backends = [read_summary(results_dir / name) for name in BACKEND_FILES]
    tables = {
        "paper_table": paper_table(read_summary(results_dir / "paper" / "paper_tables.json")),
        "removal_table": removal_table(read_summary(results_dir / "removal.json")),
        "tracking": tracking_paragraph(read_summary(results_dir / "tracking.json")),
        **dict(
            zip(
                ("pipeline", "pipeline_map"),
                pipeline_sentences(read_summary(results_dir / "pipeline.json")),
                strict=True,
            )
        ),
        "recorded_table": recorded_table(read_summary(results_dir / "pipeline_recorded.json")),
        "street_setup": street_setup(read_summary(results_dir / "real_data.json")),
        "backends_table": backends_table(backends),
        "backend_speed": backend_speed_list(backends),
        "long_map_fall": long_map_fall(backends[1]),
        "long_trajectory": long_trajectory_bullet(backends[1], read_summary(results_dir / "backends_long_seeds3.json")),
        "experiment_1_changes": experiment_1_changes(backends[0]),
        "long_runs": long_runs_list(
            read_summary(results_dir / "long_run_simulated.json"), read_summary(results_dir / "long_run_loopback.json")
        ),
    }
    text = TEMPLATE
    for name, table in tables.items():
        text = text.replace("{{" + name + "}}", table)
    return text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS, help="the bench_results folder")
    parser.add_argument("--out", type=Path, default=DOC, help="the page to write")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 when --out is stale")
    args = parser.parse_args()
    text = render(args.results)
    if args.check:
        stale = not args.out.is_file() or args.out.read_text(encoding="utf-8") != text
        print(f"{args.out}: {'stale, run python examples/make_benchmarks_doc.py' if stale else 'up to date'}")
        return 1 if stale else 0
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


#: The page's prose. Figures in it that no JSON in bench_results/ holds (older runs quoted in
#: the text) are written here; every table and the paragraphs marked {{...}} come from the JSON.
TEMPLATE = r"""# Benchmarks and measured figures

<!-- Generated by `python examples/make_benchmarks_doc.py` from bench_results/*.json: edit the script, not this file; tests/test_docs.py fails when it is stale. -->

[← the docs](index.md) · [README](../README.md)

Accuracy and speed come from the scripts in `examples/`, each printing a table and
writing JSON (and a plot) to `bench_results/`. Tests check correctness and coarse
bounds, never wall-clock time. Figures below were measured on the project's
2-core CPU machine (no GPU); where other jobs loaded it, CPU times are given.

| script | measures |
|---|---|
| `examples/reproduce_paper.py` | the paper's Tables 1 and 2 (odometry, ICP without and with removal) on `experiment-1` and `experiment-2`, plots of the maps |
| `examples/bench_removal.py` | every removal strategy, with and without growing, 0/50/100 ms camera offset, 1 and 4 cameras: recall, precision, static preservation in and out of view, ms per frame |
| `examples/bench_tracking.py` | LiDAR tracks and moving clusters on continuous sequences: recall overall and out of view, people points left, ms per frame |
| `examples/bench_detector.py` | YOLO ms per image (1 and 2 threads, 4 cameras, tiles), COCO and KITTI box recall |
| `examples/eval_real_data.py` | the full pipeline on the shared Argoverse frames: per-point person removal recall/precision (people within 40 m, in view), per person |
| `examples/bench_backends.py` | every backend on `experiment-1`, `experiment-2` (5 seeds), `long`, `l-corridor`, without removal, with the one camera's, with out-of-view and with perfect removal: ATE (3-D and x-y), map error, people points in the map, loops closed, ms per frame (`--frames 1300`: `long` out and back) |
| `examples/bench_pipeline.py` | end-to-end ms per frame and frames/s against the backend alone, sequential and overlapped |
| `examples/long_run.py` | a 10,000-frame simulated run and a live VLP-16 over loopback with packet loss: memory, skipped frames, time |
| `dynfilter bench pipeline.toml` | frames/s and the per-stage table of any pipeline |

**The paper's tables** (`reproduce_paper.py`, ground-truth boxes, `rgbd-cluster-nn`, `simple-icp` with the paper's point-to-point metric; mean map error in m):

{{paper_table}}

Removal lowers the map error in both experiments, as in the paper; ICP without
removal is not worse than odometry here (unlike the paper's Experiment I), because
the simulated people are a small share of a scan. The people left in the maps are
those beside and behind the robot, outside the one camera's view: that is what
`[removal.tracking]` and `[removal.moving]` are for. Plots of the three maps and
trajectories: [`bench_results/paper/experiment-1.png`](../bench_results/paper/experiment-1.png),
[`experiment-2.png`](../bench_results/paper/experiment-2.png).

**Removal** (`bench_removal.py`, ground-truth boxes; in-view recall / in-view static kept / recall over all points):

{{removal_table}}

Removal stage, one 640×480 RGB-D image + a VLP-16 scan: `frustum` + grow 3.3 ms
median (p95 4.2), `frustum` 2.1 (2.8), `rgbd-cluster-nn` + grow 4.7–5.1 (6.5).

{{tracking}}

**Real data** (`eval_real_data.py`, Argoverse frames, YOLOX-Nano, `frustum`, people
within 40 m in view): recall 0.373 / precision 0.694 without tiles, **0.695 / 0.755
with `tiles = "2x2"`** (the Argoverse labels read as the kitti sensor reads them, bottom-centred; their
`location` is the box's centre, see [detectors.md](detectors.md): centre-read, ground-truth boxes reach
{{street_setup}}). COCO person images, recall at precision ≥ 0.8: 0.741 (no
tiles), 0.815 (2×1). Detector: 16.4 ms median per 416×416 image with one thread
(13.3 ms inference).

**End to end** (`bench_pipeline.py`, `walkers` frames in memory: VLP-16 + one 640×480
RGB-D image; YOLOX-Nano, `rgbd-cluster-nn`, `kiss-icp`; medians, p95 in the JSON):
{{pipeline}} A run just before on the
same machine measured 28.6 / 48.0 / 33.7 ms (1.18×); one on the previous machine
23.0 / 40.2 / 28.7 ms (1.25×). Earlier runs, before
`kiss-icp`'s local map was keyframed, measured 31.4 / 51.6 / 39.9 ms. On two cores,
set `[detector] intra_op_threads = 1` with `[pipeline] overlap = true`. The `map` stage (the map
{{pipeline_map}}

**On recorded data** (`bench_pipeline.py --recorded --frames 120 --repeats 3`, no other job on the
machine; the files read from disk; KISS-ICP's own `KissICP` on the same scans with dynfilter's voxel,
range and threads is the reference, interleaved, medians of 3). *Loop* is `summary.json`'s
`throughput`, the mean pass of the frame loop (a robot streaming for hours); *finish* is the one-off
end (map, overview, files). The shared machine's speed varies from day to day (the reference's own
time is in the table: compare ratios, not milliseconds). The default pipeline cannot reach 1.3x the
reference on this CPU: one bare inference, decoding two PNGs and KISS-ICP's registration alone need
about 1.4-1.5x the reference on two cores before any removal ([speed.md](speed.md)).

{{recorded_table}}

**Backends** (`bench_backends.py`; JSON and plots in `bench_results/backends_experiments`,
`backends_long`, `backends_l_corridor`). Every scan-matching backend runs with
`planar = true`: the simulated robot drives on one floor with wheel odometry. All
else is each backend's default, plus the variants named in the table. Each cell
reads: without removal → **with removal** (perfect removal). "With removal" is one
forward camera, `ground-truth` boxes, `frustum`, plus `[removal.tracking]` and
`[removal.moving]` (mode `out-of-view`). "Perfect removal" is every LiDAR point of a
person, taken from the simulator's labels: no method can do better. The experiments
are the mean over 5 seeds (people's looks, LiDAR noise, odometry drift). `long` (600
frames) and `l-corridor` (500 frames) are one seed each. ms/frame is the median of
`register` with removal. The plots show seed 0: the trajectories from above, and each
one's position error over the run. The single-camera mode without tracking
(`camera`), x-y ATE, people points left in the map and per-seed win counts are in
the JSON and the printed table.

{{backends_table}}

What the table says:
- **The map.** Removal lowers the map error of every backend on every sequence, in
  every seed of the experiments. The one exception is point-to-point `simple-icp` on
  `l-corridor`, which loses track. On `long` the fall is {{long_map_fall}}. That is the paper's
  result, and more: the people beside and behind the robot are removed too.
{{long_trajectory}}
- **The trajectory on the 7-frame experiments**, where people stand still: by
  millimetres.
  - On `experiment-1`, removal lowers the ATE of every backend in its default
    configuration: {{experiment_1_changes}}. On `experiment-2` it lowers
    `simple-icp`'s, `kiss-icp`'s and `genz-icp`'s, and raises `open3d`'s (+1 mm) and
    `small-gicp`'s (+3 mm).
  - People who stand still for the whole run are rigid, static objects, so they are
    valid landmarks. Removing them takes constraints away along the corridor, its
    weakest direction. The variants that lean on them most (point to point, the
    height band) lose most.
  - **`genz-icp adaptive`** is GenZ with its own adaptive correspondence threshold
    (`fixed_threshold = 0`). It is the clearest case: removal raised its ATE on
    both experiments (+26 % and +20 %; in 12 seeds of `experiment-1`, 0.0138 →
    0.0192 m with perfect removal, lower in 2). With the wheel odometry as its
    prediction the threshold stays wide. The odometry's deviations stay under
    `min_motion_th` at 10 Hz, so it keeps its initial 2 m (matches up to 6 m), and
    stop-and-go it settles near 0.45 m. Registered at its true pose against the
    previous scans, a scan without its people then moved along the corridor, pulled
    by surfaces it was the first to see: up to 2.4 cm with a threshold of 0.3 m, 3.2 cm
    with 0.6 m, under 1 cm with 0.1 m, and not at all against the whole static map.
    With a fixed 0.1 m threshold (matches up to 0.3 m) the ATE is lower, without
    removal and with it, on every sequence, so it is the default
    (`fixed_threshold = 0.1`). `kiss-icp` keeps its adaptive threshold: with a fixed
    0.1 m its ATE rose on `experiment-1` (0.036 → 0.061 m) and it lost track on
    `long` with removal.
- **Point-to-point matching is fragile in a corridor.** Point-to-point `simple-icp`
  loses 9 m on `long` (6.4 m with removal), and VGICP's ATE is 1.5 m. Neither is a
  default any more. `kiss-icp` is point to point too. It holds with its keyframed
  local map, at 0.13–0.14 m on `long`, and the height band (`kiss-icp z-band`)
  roughly halves that.
- **The ground-robot settings are most of the accuracy.** Measured without `planar`
  and with every-scan targets, the ATE without removal on `long` was 2.75 m for
  `kiss-icp` (now 0.14), 0.036 m for `open3d` (now 0.007) and 0.049 m for GICP (now
  0.017). On `experiment-1` it was 0.085 m for `kiss-icp` (now 0.038) and 0.152 m
  for `genz-icp` (0.014 with `planar`, 0.013 with the fixed threshold too). Most of
  that 3-D ATE was vertical drift.
- **Loop closure** (`open3d +loops`) has nothing to close in these runs. A keyframe
  becomes a loop candidate only once the robot has left it farther behind than the
  25 m local map reaches; until then the front end tracks the revisit against the
  local map itself. Driven out and back (`--frames 1300`: `long` to the far end and
  back; `bench_results/backends_long_out_and_back`), it closes 14 loops (15 with
  removal), and its ATE is that of `open3d` without loops: 0.0063 → **0.0053** m
  (0.0044), against 0.0062 → **0.0052** (0.0043). The front end is already within
  5 mm there, so loops have nothing to correct. When revisits inside the local map
  were closed as well, 77 loop edges (81 with perfect removal), most within 1 cm but
  up to 4.5 cm off along the corridor, took that ATE to 0.88 m (0.37).
- **Speed** (ms per frame of `register`, with removal):
{{backend_speed}}

**Long runs** (`long_run.py`):
{{long_runs}}

## Figures quoted from earlier runs

These were measured once, for a design decision, and are not re-measured by a
benchmark script; the other pages link here.

### The simulator

YOLOX-Nano finds 0.78 (`experiment-1`) and 0.82 (`experiment-2`) of the rendered
people (IoU 0.5), 0.85 / 0.88 of those not cut by the image border.
`render_images = false` gives LiDAR-only frames: 27 ms per frame instead of ~90 ms CPU.

### Target updates

`target_update_distance` / `target_update_angle_deg` (0.5 m / 10°, on by default):
on the first 150 frames of `long`, `kiss-icp`'s ATE went from 1.47 m to 0.08 m, and
point-to-point `simple-icp`'s from 2.9 m (strictly scan to scan) to 0.11 m.
"""


if __name__ == "__main__":
    raise SystemExit(main())
