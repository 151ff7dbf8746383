"""The docs stay true: generated pages are fresh, links resolve, the README stays short.

``docs/options.md`` is ``dynfilter plugins --markdown`` (as datasette checks its
generated CLI reference) and ``docs/benchmarks.md`` is what
``examples/make_benchmarks_doc.py`` writes from ``bench_results/``: a changed
option or a re-run benchmark without the page regenerated fails here, with the
command that regenerates it.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from dynfilter.cli import OPTIONS_REFERENCE_HEADER, main

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
sys.path.insert(0, str(REPO / "examples"))

import bench_io  # noqa: E402  (examples/ is not a package)
import make_benchmarks_doc  # noqa: E402

LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def markdown_pages() -> list[Path]:
    return [REPO / "README.md", *sorted(DOCS.glob("*.md"))]


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    return {slug(line.lstrip("#")) for line in text.splitlines() if line.startswith("#")}


def test_options_reference_is_the_generated_one():
    result = CliRunner().invoke(main, ["plugins", "--markdown", "--distribution", "dynfilter"])
    assert result.exit_code == 0, result.output
    committed = (DOCS / "options.md").read_text(encoding="utf-8")
    assert committed == OPTIONS_REFERENCE_HEADER + result.output, (
        "docs/options.md is stale: run dynfilter plugins --markdown --distribution dynfilter --write docs/options.md"
    )


def test_write_puts_the_header_above_the_reference(tmp_path):
    target = tmp_path / "options.md"
    runner = CliRunner()
    written = runner.invoke(main, ["plugins", "--markdown", "--kind", "backend", "--write", str(target)])
    printed = runner.invoke(main, ["plugins", "--markdown", "--kind", "backend"])
    assert written.exit_code == printed.exit_code == 0
    assert target.read_text(encoding="utf-8") == OPTIONS_REFERENCE_HEADER + printed.output
    assert "## backend `kiss-icp` (dynfilter)" in printed.output
    assert "0.1.0" not in printed.output.split("|")[0]  # no version in the headings
    refused = runner.invoke(main, ["plugins", "--write", str(tmp_path / "other.md")])
    assert refused.exit_code == 2 and "only with --markdown" in refused.output


def test_benchmarks_page_is_generated_from_bench_results():
    committed = (DOCS / "benchmarks.md").read_text(encoding="utf-8")
    assert committed == make_benchmarks_doc.render(), (
        "docs/benchmarks.md is stale: run python examples/make_benchmarks_doc.py"
    )


def test_readme_headline_table_is_generated_from_the_paper_run():
    table = make_benchmarks_doc.headline_table(bench_io.read_summary(REPO / "bench_results/paper/paper_tables.json"))
    assert table in (REPO / "README.md").read_text(encoding="utf-8"), (
        "README.md's headline table differs from make_benchmarks_doc.headline_table(): paste its output"
    )


def test_readme_is_short_and_keeps_the_ci_test_command():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) < 250
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    test_command = 'pip install -e ".[test]" && python -m pytest -q'
    assert test_command in ci and test_command in readme


@pytest.mark.parametrize("page", markdown_pages(), ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    broken = []
    for match in LINK.finditer(text):
        target = match.group(1) or match.group(2)
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.exists():
            broken.append(f"{target}: no such file")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            broken.append(f"{target}: no heading with anchor #{anchor}")
    assert not broken, f"{page.relative_to(REPO)}: " + "; ".join(broken)


@pytest.mark.parametrize("path", sorted((REPO / "bench_results").rglob("*.json")), ids=lambda p: p.name)
def test_bench_results_are_summaries(path):
    summary = bench_io.read_summary(path)
    bench_io.check_summary(summary)
    assert len(path.read_text(encoding="utf-8").splitlines()) <= 3000, f"{path.name}: not a summary"


def test_summary_writer_refuses_per_frame_lists_and_keeps_arrays_apart(tmp_path):
    report = {"runs": [{"backend": "kiss-icp", "ate_m": np.float64(0.5), "xy": np.zeros((1500, 2)).tolist()}]}
    with pytest.raises(ValueError, match=r"runs/0/xy: a list of 1500 items"):
        bench_io.write_summary(tmp_path / "raw.json", report)
    summary, arrays = bench_io.split_arrays(report, {"xy"})
    path = bench_io.write_summary(tmp_path / "compact.json", summary, arrays=arrays)
    assert bench_io.read_summary(path) == {"runs": [{"backend": "kiss-icp", "ate_m": 0.5}]}
    assert path.read_text(encoding="utf-8").splitlines()[2] == '  {"backend": "kiss-icp", "ate_m": 0.5}'  # a row a line
    arrays = bench_io.read_arrays(path)
    assert arrays["runs/0/xy"].shape == (1500, 2) and arrays["runs/0/xy"].dtype == np.float32
    assert bench_io.join_arrays(bench_io.read_summary(path), arrays) == report


def test_compact_backend_results_still_hold_the_plotted_trajectories():
    path = REPO / "bench_results" / "backends_long.json"
    results = bench_io.join_arrays(bench_io.read_summary(path), bench_io.read_arrays(path))
    seed0 = results["presets"]["long"]["seed_runs"][0]
    truth = np.array(seed0["truth_xy"])
    assert truth.shape == (results["presets"]["long"]["frames"], 2)
    # the odometry run's x-y ATE, recomputed from the kept trajectory, is the figure the summary holds
    odometry = next(r for r in seed0["runs"] if r["backend"] == "odometry" and r["mode"] == "none")
    error = np.linalg.norm(np.array(odometry["xy"]) - truth, axis=1)
    assert np.sqrt(np.mean(error**2)) == pytest.approx(odometry["trajectory"]["ate_xy_rmse_m"], rel=1e-3)


def test_compact_rewrites_an_old_style_result_in_place(tmp_path):
    """What the lead runs on a result written before bench_io: same figures, arrays of seed 0 apart."""
    path = tmp_path / "backends.json"
    old = {
        "presets": {
            "long": {
                "frames": 1200,
                "summary": [{"backend": "odometry", "mode": "none", "ate_rmse_m_mean": 0.54}],
                "seed_runs": [
                    {
                        "truth_xy": [[0.1 * i, 0.0] for i in range(1200)],
                        "runs": [{"ate": 0.54, "xy": [[0.0, 0.0]] * 1200}],
                    }
                    for _ in range(2)
                ],
            }
        }
    }
    path.write_text(json.dumps(old, indent=2), encoding="utf-8")
    assert bench_io.main([str(path)]) == 0
    summary = bench_io.read_summary(path)
    assert summary["presets"]["long"]["summary"] == old["presets"]["long"]["summary"]
    assert summary["presets"]["long"]["seed_runs"][1] == {"runs": [{"ate": 0.54}]}
    assert sorted(bench_io.read_arrays(path)) == [
        "presets/long/seed_runs/0/runs/0/xy",
        "presets/long/seed_runs/0/truth_xy",
    ]


def test_the_index_maps_every_page():
    index = (DOCS / "index.md").read_text(encoding="utf-8")
    linked = {m.group(1) for m in re.finditer(r"\]\(([\w.-]+\.md)\)", index)}
    pages = {p.name for p in DOCS.glob("*.md")} - {"index.md"}
    assert pages <= linked, f"docs/index.md does not link {sorted(pages - linked)}"
