"""The one way a benchmark writes its results: a compact summary JSON, arrays apart.

A benchmark's JSON in ``bench_results/`` is a summary that fits in git and in a
reviewer's head: the figures the docs quote (``examples/make_benchmarks_doc.py``
reads them) and per-run scalars, never per-frame or per-pose arrays. Such arrays
(trajectories for a plot, say) are taken out by key with :func:`split_arrays` and
either dropped or written beside the JSON as a compressed ``.npz`` of float32.

The JSON is laid out one row a line (an object of scalars, or of scalars and small
objects and lists of scalars), so a summary of a hundred rows is a few hundred lines, and a re-run changes
the lines whose figures changed. A list longer than :data:`MAX_LIST_ITEMS` is
refused, naming where it is: that is a per-frame dump creeping back in.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

#: The longest list a summary may hold; longer ones are per-frame data (see :func:`split_arrays`).
MAX_LIST_ITEMS = 1000


def split_arrays(summary, keys: set[str] | frozenset[str]) -> tuple[object, dict[str, np.ndarray]]:
    """``summary`` without the entries named ``keys`` (at any depth), and those entries as arrays.

    An array's name is its path in the summary, ``/``-separated (``presets/long/seed_runs/0/runs/3/xy``),
    so it can be put back beside the run it came from.
    """
    arrays: dict[str, np.ndarray] = {}

    def walk(node, path: str):
        if isinstance(node, dict):
            kept = {}
            for key, value in node.items():
                where = f"{path}/{key}" if path else str(key)
                if key in keys:
                    arrays[where] = np.asarray(value, dtype=np.float32)
                else:
                    kept[key] = walk(value, where)
            return kept
        if isinstance(node, list):
            return [walk(value, f"{path}/{index}" if path else str(index)) for index, value in enumerate(node)]
        return node

    return walk(summary, ""), arrays


def join_arrays(summary, arrays: dict[str, np.ndarray]):
    """The inverse of :func:`split_arrays`: ``summary`` with each array put back (as a list) at its path.

    ``join_arrays(read_summary(p), read_arrays(p))`` gives a benchmark's plot what it drew from.
    """
    for name, array in arrays.items():
        *parents, last = name.split("/")
        node = summary
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node[part]
        node[last] = array.tolist()
    return summary


def check_summary(node, path: str = "") -> None:
    """Raise ``ValueError`` naming the first list longer than :data:`MAX_LIST_ITEMS` in ``node``."""
    if isinstance(node, dict):
        for key, value in node.items():
            check_summary(value, f"{path}/{key}" if path else str(key))
    elif isinstance(node, (list, tuple)):
        if len(node) > MAX_LIST_ITEMS:
            raise ValueError(
                f"{path or 'the summary'}: a list of {len(node)} items (at most {MAX_LIST_ITEMS} in "
                f"a summary); take per-frame arrays out with bench_io.split_arrays"
            )
        for index, value in enumerate(node):
            check_summary(value, f"{path}/{index}" if path else str(index))


def _plain(value):
    """numpy scalars and arrays, paths and non-finite floats as JSON can hold them."""
    if isinstance(value, dict):
        return {str(key): _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _is_scalar(node) -> bool:
    return not isinstance(node, (dict, list)) or not node


def _is_leaf(node) -> bool:
    """What goes on one line: a list of scalars, or an object (a row) of scalars and such lists or objects.

    A list of objects is a table: one object a line.
    """
    if isinstance(node, list):
        return all(_is_scalar(item) for item in node)
    return all(
        _is_scalar(value)
        or (isinstance(value, list) and _is_leaf(value))
        or (isinstance(value, dict) and all(_is_scalar(v) for v in value.values()))
        for value in node.values()
    )


def compact_json(node, indent: int = 0) -> str:
    """JSON with one leaf object or list a line; containers of containers are indented by one space a level."""
    if not isinstance(node, (dict, list)) or not node or _is_leaf(node):
        return json.dumps(node, ensure_ascii=False)
    inner = " " * (indent + 1)
    if isinstance(node, dict):
        parts = [
            f"{inner}{json.dumps(key, ensure_ascii=False)}: {compact_json(value, indent + 1)}"
            for key, value in node.items()
        ]
        return "{\n" + ",\n".join(parts) + "\n" + " " * indent + "}"
    parts = [f"{inner}{compact_json(value, indent + 1)}" for value in node]
    return "[\n" + ",\n".join(parts) + "\n" + " " * indent + "]"


def _replace(path: Path, write) -> None:
    """Write through a temporary file and rename it into place, so a killed benchmark leaves no half file."""
    temporary = path.with_name(path.name + ".part")
    write(temporary)
    os.replace(temporary, path)


def write_summary(path: str | Path, summary: dict, *, arrays: dict[str, np.ndarray] | None = None) -> Path:
    """Write ``summary`` as compact JSON to ``path`` (checked by :func:`check_summary`); return the path.

    ``arrays`` (from :func:`split_arrays`), when given and not empty, go to ``path`` with the suffix
    ``.npz`` (compressed, float32).
    """
    path = Path(path)
    summary = _plain(summary)
    check_summary(summary)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = compact_json(summary) + "\n"
    _replace(path, lambda temporary: temporary.write_text(text, encoding="utf-8"))
    if arrays:

        def save(temporary: Path) -> None:
            with temporary.open("wb") as stream:
                np.savez_compressed(stream, **{name: np.asarray(a, dtype=np.float32) for name, a in arrays.items()})

        _replace(path.with_suffix(".npz"), save)
    return path


def read_summary(path: str | Path) -> dict:
    """A summary written by :func:`write_summary` (or any JSON benchmark result)."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def read_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays :func:`write_summary` put beside the summary at ``path`` (empty when there are none)."""
    arrays_path = Path(path).with_suffix(".npz")
    if not arrays_path.is_file():
        return {}
    with np.load(arrays_path) as archive:
        return {name: archive[name] for name in archive.files}


def compact(path: str | Path, array_keys: set[str], keep_arrays_under: str | None = None) -> Path:
    """Rewrite the result JSON at ``path`` as a summary: ``array_keys`` taken out, and kept in the ``.npz``
    only where their path contains ``keep_arrays_under`` (all of them when it is None)."""
    summary, arrays = split_arrays(read_summary(path), array_keys)
    if keep_arrays_under is not None:
        arrays = {name: a for name, a in arrays.items() if f"/{keep_arrays_under}/" in f"/{name}/"}
    return write_summary(path, summary, arrays=arrays)


def main(argv=None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        description="Rewrite benchmark JSONs written another way as compact summaries (in place)."
    )
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument(
        "--arrays",
        nargs="*",
        default=["xy", "truth_xy"],
        help="keys of per-frame arrays to take out (default: %(default)s)",
    )
    parser.add_argument(
        "--keep-arrays-under",
        default="seed_runs/0",
        help="keep the taken-out arrays in the .npz only under this path ('' keeps all; default: %(default)s, "
        "the seed bench_backends.py plots)",
    )
    args = parser.parse_args(argv)
    for path in args.files:
        before = len(path.read_text(encoding="utf-8").splitlines())
        compact(path, set(args.arrays), args.keep_arrays_under or None)
        print(f"{path}: {before} -> {len(path.read_text(encoding='utf-8').splitlines())} lines")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
