"""Planning a batch: which recordings, under which names, with which validated config and resources.

Everything here runs on the driver before any task starts, so a bad config, a glob that
matches nothing or a file no sensor recognises stops the batch before any work is done.
"""

from __future__ import annotations

import glob
import logging
import tomllib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from ..config import apply_overrides, validate_config
from ..errors import ConfigError, InputError, UserError
from ..outputs import SUMMARY_FILE
from ..run_folder import read_summary
from ..sensor_guess import config_for_input

__all__ = [
    "Recording",
    "plan_batch",
    "expand_inputs",
    "unique_names",
    "task_resources",
    "pinned_threads",
    "BASE_MEMORY_MB",
]

log = logging.getLogger("dynfilter.batch")

#: Memory a run needs whatever its stages (the interpreter, NumPy, Open3D, a frame or two), MB.
BASE_MEMORY_MB = 600
#: What a detector adds: an ONNX model and its arena (YOLOX-Nano at 640 px); rule-based ones add nothing.
MODEL_DETECTOR_MEMORY_MB = 400
RULE_DETECTORS = frozenset({"none", "ground-truth"})
#: What a backend's map adds for a 10-minute recording (voxel maps of a building floor), MB.
BACKEND_MEMORY_MB = {"simple-icp": 200, "odometry": 50}
DEFAULT_BACKEND_MEMORY_MB = 800


@dataclass(frozen=True)
class Recording:
    """One recording of the batch: where it is, what its run is called and how it is run."""

    name: str  # the folder under OUT
    input: Path  # absolute; read by the worker from a path every node sees
    table: dict  # the pipeline's tables with this recording's [sensor], as validated on the driver
    source: Path  # the pipeline file: relative paths in it are from its folder, on every node
    num_cpus: float
    memory_mb: int

    @property
    def sensor(self) -> str:
        return self.table["sensor"]["name"]

    def output_dir(self, out: Path) -> Path:
        return out / self.name

    def previous_summary(self, out: Path) -> dict | None:
        """The summary an earlier batch left in this recording's folder, or None."""
        path = self.output_dir(out) / SUMMARY_FILE
        return read_summary(path) if path.is_file() else None


def expand_inputs(inputs) -> list[Path]:
    """Each INPUT a path or a glob (``**`` recursive), made absolute, in sorted order, each once."""
    found: list[Path] = []
    for text in map(str, inputs):
        if glob.has_magic(text):
            matches = sorted(glob.glob(text, recursive=True))
            if not matches:
                raise InputError(f"INPUT {text!r}: the pattern matches no file or folder")
            found += [Path(match) for match in matches]
        else:
            path = Path(text)
            if not path.exists():
                raise InputError(f"INPUT {text}: no such file or folder")
            found.append(path)
    unique: dict[Path, None] = {}
    for path in found:
        unique.setdefault(path.absolute(), None)
    if not unique:
        raise UserError("no INPUT given: name the recordings to run (paths or globs)")
    return sorted(unique)


def unique_names(paths: list[Path]) -> list[str]:
    """Each recording's folder name: its file (without suffix) or folder name; ``parent-name`` when
    two collide, then ``-2``, ``-3`` ... in input order. The same inputs always give the same names,
    which is what lets a re-run find its earlier runs."""
    bases = [path.stem if path.is_file() else path.name for path in paths]
    counts = Counter(bases)
    names = [f"{path.parent.name}-{base}" if counts[base] > 1 else base for path, base in zip(paths, bases)]
    seen: Counter = Counter()
    result = []
    for name in names:
        seen[name] += 1
        result.append(name if seen[name] == 1 else f"{name}-{seen[name]}")
    return result


def task_resources(config: dict, cluster_cpus: float | None = None) -> tuple[float, int]:
    """CPUs and memory (MB) one run declares to Ray, from its resolved config (threads pinned).

    CPUs: 1 for the loop (read, remove, register) + the detector's threads when it runs a model
    (``intra_op_threads``) + the backend's threads beyond one (``num_threads``);
    at most the cluster's CPUs, so a run is never unschedulable. Memory: see the constants above.
    """
    detector = config.get("detector", {})
    backend = config.get("backend", {})
    cpus = 1.0
    memory = BASE_MEMORY_MB
    if detector.get("name", "none") not in RULE_DETECTORS:
        cpus += max(1, int(detector.get("intra_op_threads", 0) or 0))
        memory += MODEL_DETECTOR_MEMORY_MB
    cpus += max(0, int(backend.get("num_threads", 1) or 1) - 1)
    memory += BACKEND_MEMORY_MB.get(backend.get("name", ""), DEFAULT_BACKEND_MEMORY_MB)
    if cluster_cpus:
        cpus = min(cpus, float(cluster_cpus))
    return cpus, memory


#: The thread-count options whose 0 means "as many as the machine has": (table, key).
AUTOMATIC_THREADS = (("detector", "intra_op_threads"), ("backend", "num_threads"))


def pinned_threads(table: dict, resolved: dict) -> dict:
    """``table`` with every automatic thread count (0) set to 1, the count :func:`task_resources` declares.

    On a node of many cores an automatic count would take them all while Ray packs other runs
    beside it; a run that should have more threads says how many, and declares them.
    """
    pinned = None
    for table_name, key in AUTOMATIC_THREADS:
        if resolved.get(table_name, {}).get(key) == 0:
            pinned = pinned or {
                name: dict(values) if isinstance(values, dict) else values for name, values in table.items()
            }
            pinned.setdefault(table_name, {})[key] = 1
    return table if pinned is None else pinned


def plan_batch(config_path: Path, inputs, *, overrides=(), cluster_cpus: float | None = None) -> list[Recording]:
    """The batch's recordings, every config validated before any work starts.

    The pipeline file's tables are used for every recording; its ``[sensor]`` table, if any,
    gives options to the recordings of that sensor (``path`` comes from each INPUT), and is
    ignored for the others; ``[output] dir`` is the batch's (``OUT/<name>``).
    """
    config_path = Path(config_path)
    raw = _read_toml(config_path)
    raw = apply_overrides(raw, overrides, source=config_path)
    sensor_defaults = raw.pop("sensor", None) or {}
    raw.get("output", {}).pop("dir", None)
    paths = expand_inputs(inputs)
    unrecognised, recordings = [], []
    for path, name in zip(paths, unique_names(paths)):
        try:
            sensor = config_for_input(path)["sensor"]
        except InputError as error:
            unrecognised.append(str(error))
            continue
        if sensor_defaults.get("name", sensor["name"]) == sensor["name"]:
            sensor = {**sensor_defaults, **sensor}
        table = {**raw, "sensor": sensor}
        base_dir = config_path.absolute().parent
        resolved = validate_config(table, source=config_path, base_dir=base_dir, overrides=overrides).resolved()
        pinned = pinned_threads(table, resolved)
        if pinned is not table:
            table = pinned
            resolved = validate_config(table, source=config_path, base_dir=base_dir, overrides=overrides).resolved()
        cpus, memory = task_resources(resolved, cluster_cpus)
        recordings.append(Recording(name, path, table, config_path.absolute(), cpus, memory))
    if unrecognised:
        raise InputError(
            f"{len(unrecognised)} of {len(paths)} INPUTs are not recordings; nothing was run:\n  "
            + "\n  ".join(unrecognised)
        )
    if sensor_defaults and not any(r.sensor == sensor_defaults.get("name") for r in recordings):
        log.warning(
            "%s: [sensor] %r matches none of the recordings; its options are unused",
            config_path,
            sensor_defaults.get("name"),
        )
    return recordings


def _read_toml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file not found (expected a pipeline TOML file at {path.absolute()})", file=path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"not valid TOML: {error}", file=path) from None
