"""Pipeline configs: ``pipeline.toml`` loading, ``--set`` overrides and validation.

A config has one table per stage. The plugin tables (``[sensor]``, ``[detector]``,
``[removal]``, ``[backend]``) name their provider with ``name = "..."`` and hold
that provider's declared options; ``[output]``, ``[rerun]``, ``[pipeline]`` and ``[relay]``
hold the core's own options, declared below the same way. Every error names the
file, the table, the key, what was expected and what is allowed.
"""

from __future__ import annotations

import copy
import math
import os
import tomllib
import typing
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError, ConfigErrors, UserError, did_you_mean
from .plugins import Registered, Registry
from .providers import Option
from .relay import RELAY_OPTIONS

__all__ = [
    "PLUGIN_TABLES",
    "CORE_TABLES",
    "StageConfig",
    "PipelineConfig",
    "load_config",
    "parse_override",
    "apply_overrides",
    "validate_config",
    "validate_options",
    "load_detector_config",
    "build_provider",
    "resolve_planar",
    "removal_stage_tables",
    "apply_defaults",
    "PROFILES",
    "RECOMMENDED_REMOVALS",
]

#: Plugin tables: table name -> (provider kind, default provider name or None if required).
PLUGIN_TABLES: dict[str, tuple[str, str | None]] = {
    "sensor": ("sensor", None),
    "detector": ("detector", "none"),
    "removal": ("removal", "none"),
    "backend": ("backend", "simple-icp"),
}

OUTPUT_OPTIONS = (
    Option("dir", Path, None, "output folder (default: runs/<timestamp>/ in the working directory)"),
    Option(
        "flush_every", int, 10, "rewrite map, trajectory and removed indices every N frames (0: only at the end)", min=0
    ),
    Option("map_format", str, "ply", "file format of the map", choices=("ply", "pcd")),
    Option("evaluate", bool, True, "write metrics.json when the sensor has ground truth"),
    Option(
        "overview",
        bool,
        True,
        "draw overview.png (the map from above with the trajectories and the removed points) in the output folder",
    ),
)
RERUN_OPTIONS = (
    Option("enabled", bool, True, "log the run to recording.rrd in the output folder"),
    Option("spawn", bool, False, "also open the rerun viewer and stream to it live"),
    Option("viewer_bind", str, "127.0.0.1", "address the spawned viewer listens on (0.0.0.0: every interface)"),
    Option("viewer_port", int, 9876, "gRPC port of the spawned viewer", min=1, max=65535),
    Option("map_every", int, 10, "log the growing map every N frames (it is the costliest entity)", min=1),
    Option(
        "map_mode",
        str,
        "delta",
        "log the map's new voxels only (delta: the recording holds the mapped area "
        "once) or the whole map each time (full: shows points the backend dropped as gone)",
        choices=("delta", "full"),
    ),
    Option(
        "map_voxel_size",
        float,
        0.1,
        "thin the logged map (and true static map) to one point per voxel of this size, m (0: every point)",
        min=0.0,
    ),
    Option(
        "scan_voxel_size",
        float,
        0.05,
        "thin the logged kept points to one per voxel of this size, m "
        "(0: every point; removed points are always all logged)",
        min=0.0,
    ),
    Option("images", bool, True, "log camera and depth images"),
    Option("image_format", str, "jpeg", "how colour images are logged", choices=("jpeg", "raw")),
    Option("jpeg_quality", int, 75, "JPEG quality of the logged colour images", min=1, max=100),
    Option(
        "depth",
        str,
        "png",
        "how depth images are logged: 16-bit PNG, raw float32, or not at all",
        choices=("png", "raw", "off"),
    ),
    Option("depth_stride", int, 2, "log every N-th depth pixel in each direction (1: full resolution)", min=1, max=16),
    Option("depth_step_mm", int, 10, "depth resolution of the PNG depth images, mm", min=1, max=1000),
)
#: ``[pipeline] profile``: the defaults where one value cannot suit an indoor robot and a street
#: car (table -> key -> value; only given to a provider that declares the key, never over a key
#: the config sets). Street: YOLO on 2x1 tiles, which found 0.88 of KITTI tracking 0016's
#: pedestrians against 0.50 untiled (bench_results/detector.json); indoors, people are near
#: and large in a 640 x 480 camera, and tiling would cost 2.2x the detector's time.
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "indoor-robot": {"detector": {"tiles": "none"}},
    "street": {"detector": {"tiles": "2x1"}},
}

PIPELINE_OPTIONS = (
    Option(
        "overlap",
        bool,
        True,
        "read and detect frame k+1 while the backend registers frame k when the machine "
        "has 2 or more cores (same results, less wall time; the detector then gets the cores the backend "
        "leaves, unless its intra_op_threads is set); false: one stage after another",
    ),
    # 0.5: a recording that loses more frames than it keeps is not a usable run, while a few
    # corrupt scans (a dropped USB frame, a truncated last file) are normal and only reported.
    Option(
        "max_skipped_share",
        float,
        0.5,
        "a run that skipped more than this share of its frames ends with exit code 3 (its outputs are written)",
        min=0.0,
        max=1.0,
    ),
    Option(
        "on_corrupt_frame",
        str,
        "skip",
        "a recorded frame that exists but cannot be read (a truncated scan, an undecodable image): "
        "skip it (logged, counted in summary.json) or stop the run with its error",
        choices=("skip", "error"),
    ),
    Option(
        "profile",
        str,
        "indoor-robot",
        "a group of defaults for the platform: indoor-robot or street "
        "(street: the detector runs on 2x1 tiles); keys the config sets win",
        choices=tuple(PROFILES),
    ),
)

#: String options that name a file or a known name: a relative file path in them resolves from
#: the config's folder like every Path option (the detector's model: "yolox-nano" or "models/x.onnx").
_FILE_OR_NAME_OPTIONS = {("detector", "model")}

#: What naming a detector without a ``[removal]`` table gives: the first registered of these
#: strategies, with these sub-stages. Tracking and moving clusters on: on held-out tuning
#: world 0 (odometry backend, ground-truth detections) they took the map error from 0.207 to
#: 0.158 m and the in-view recall from 0.944 to 0.966 (docs/benchmarks-heldout.md).
RECOMMENDED_REMOVALS = ("rgbd-cluster-nn", "frustum")
RECOMMENDED_REMOVAL_STAGES: dict[str, dict[str, Any]] = {"tracking": {"enabled": True}, "moving": {"enabled": True}}


def removal_stage_tables() -> dict[str, tuple[Option, ...]]:
    """The removal stage's own sub-tables ([removal.verify], [removal.tracking], [removal.moving]),
    as the removal package declares them."""
    from .removal import substage_options

    return substage_options()


CORE_TABLES: dict[str, tuple[Option, ...]] = {
    "output": OUTPUT_OPTIONS,
    "rerun": RERUN_OPTIONS,
    "pipeline": PIPELINE_OPTIONS,
    "relay": RELAY_OPTIONS,  # the live relay's (dynfilter.relay)
}


@dataclass
class StageConfig:
    """One plugin table, validated: the provider and its complete options."""

    entry: Registered
    options: dict[str, Any]
    subtables: dict[str, dict[str, Any]]

    def build(self):
        """Instantiate the provider with its validated options.

        The factory's signature was checked when the plugin registered
        (:meth:`Provider.signature_problem`), so an error raised here is the
        factory's own: a user error it raised, or a bug reported as one.
        """
        return self.entry.provider.create(self.options)


@dataclass
class PipelineConfig:
    """A validated pipeline config."""

    source: str  # the file it came from, or "<dict>"
    stages: dict[str, StageConfig]
    output: dict[str, Any]
    rerun: dict[str, Any]
    pipeline: dict[str, Any]
    registry: Registry
    relay: dict[str, Any] = field(default_factory=lambda: {option.name: option.default for option in RELAY_OPTIONS})

    def resolved(self) -> dict:
        """The complete config (every default filled in) as plain TOML-able data."""
        tables: dict[str, dict] = {}
        for table, stage in self.stages.items():
            tables[table] = {"name": stage.entry.name, **stage.options, **stage.subtables}
        tables["output"] = dict(self.output)
        tables["rerun"] = dict(self.rerun)
        tables["pipeline"] = dict(self.pipeline)
        tables["relay"] = dict(self.relay)
        return _plain(tables)


def _plain(value):
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items() if item is not None}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, Path):
        return str(value)
    return value


def load_config(
    path: str | Path, overrides: typing.Sequence[str] = (), *, registry: Registry | None = None
) -> PipelineConfig:
    """Read, override and validate a ``pipeline.toml``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found (expected a pipeline TOML file at {path.resolve()})", file=path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"not valid TOML: {error}", file=path) from None
    raw = apply_overrides(raw, overrides, source=path)
    return validate_config(raw, source=path, base_dir=path.absolute().parent, registry=registry, overrides=overrides)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``table.key=value`` -> (["table", "key"], value); the value is read as TOML, else as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected table.key=value (e.g. --set backend.voxel_size=0.2)")
    dotted, _, value_text = text.partition("=")
    keys = [part.strip() for part in dotted.strip().split(".")]
    if len(keys) < 2 or not all(keys):
        raise ConfigError(f"--set {text!r}: expected table.key=value (e.g. --set backend.voxel_size=0.2)")
    try:
        value = tomllib.loads(f"value = {value_text.strip()}")["value"]
    except tomllib.TOMLDecodeError:
        value = value_text.strip()
    return keys, value


def apply_overrides(raw: dict, overrides: typing.Sequence[str], *, source: str | Path = "<dict>") -> dict:
    """A copy of ``raw`` with each ``table.key=value`` override applied."""
    raw = copy.deepcopy(raw)
    for text in overrides:
        keys, value = parse_override(text)
        table = raw
        for key in keys[:-1]:
            table = table.setdefault(key, {})
            if not isinstance(table, dict):
                raise ConfigError(f"--set {text!r}: {key!r} is a value, not a table", file=source)
        table[keys[-1]] = value
    return raw


class _Collected:
    """The ConfigErrors of one config, gathered so that all of them are reported at once."""

    def __init__(self):
        self.errors: list[ConfigError] = []

    @contextmanager
    def collect(self):
        try:
            yield
        except ConfigErrors as error:
            self.errors.extend(error.errors)
        except ConfigError as error:
            self.errors.append(error)

    def raise_any(self) -> None:
        if self.errors:
            raise ConfigErrors(self.errors)


def _override_sources(overrides: typing.Sequence[str]) -> dict[tuple[str, str], str]:
    """(table, key) -> the ``--set`` text that set it (``removal.tracking.x`` -> ("removal.tracking", "x"))."""
    sources = {}
    for text in overrides:
        keys, _ = parse_override(text)
        sources[(".".join(keys[:-1]), keys[-1])] = text
    return sources


def _blame_overrides(errors: list[ConfigError], overrides: typing.Sequence[str]) -> list[ConfigError]:
    """Errors in a value given by ``--set`` name that ``--set``, not the config file."""
    sources = _override_sources(overrides)
    blamed = []
    for error in errors:
        text = sources.get((error.table, error.key))
        blamed.append(
            error if text is None else ConfigError(error.detail, file=f"--set {text}", table=error.table, key=error.key)
        )
    return blamed


def validate_config(
    raw: dict,
    *,
    source: str | Path = "<dict>",
    base_dir: Path | None = None,
    registry: Registry | None = None,
    overrides: typing.Sequence[str] = (),
) -> PipelineConfig:
    """Validate a config given as a dict of tables; every error found is reported at once.

    ``overrides`` are the ``--set`` texts already applied to ``raw``: an error in a value
    they set names them instead of ``source``.
    """
    try:
        return _validate_config(raw, source=source, base_dir=base_dir, registry=registry)
    except ConfigErrors as error:
        if not overrides:
            raise
        raise ConfigErrors(_blame_overrides(error.errors, overrides)) from None


def _validate_config(raw: dict, *, source, base_dir, registry) -> PipelineConfig:
    if registry is None:
        from .plugins import load_registry

        registry = load_registry()
    raw = apply_defaults(raw, registry)
    base_dir = Path.cwd() if base_dir is None else Path(base_dir).absolute()
    known_tables = list(PLUGIN_TABLES) + list(CORE_TABLES)
    found = _Collected()
    usable: set[str] = set()
    for table in raw:
        with found.collect():
            if table not in known_tables:
                raise ConfigError(
                    f"unknown table [{table}]{did_you_mean(table, known_tables)}; "
                    f"allowed tables: {', '.join(f'[{t}]' for t in known_tables)}",
                    file=source,
                )
            if not isinstance(raw[table], dict):
                raise ConfigError(f"{table!r} must be a table ([{table}]), got {_describe(raw[table])}", file=source)
            usable.add(table)

    stages: dict[str, StageConfig] = {}
    for table, (kind, default_name) in PLUGIN_TABLES.items():
        with found.collect():
            stages[table] = _stage(
                raw.get(table, {}) if table in usable else {},
                table,
                kind,
                default_name,
                registry=registry,
                source=source,
                base_dir=base_dir,
            )
    core = {}
    for table, options in CORE_TABLES.items():
        values = dict(raw.get(table, {})) if table in usable else {}
        scans = values.pop("scans", None) if table == "output" else None
        with found.collect():
            core[table] = validate_options(
                options,
                values,
                source=source,
                table=table,
                base_dir=base_dir,
                extra_keys=["scans"] if table == "output" else (),
            )
        if table == "output" and table in core:
            with found.collect():
                core[table]["scans"] = _scans_table(scans, source=source, base_dir=base_dir)
    found.raise_any()
    return PipelineConfig(
        str(source), stages, core["output"], core["rerun"], core["pipeline"], registry, relay=core["relay"]
    )


#: A sensor option that moved: what a corrupt frame does is the core's policy, for every sensor.
MOVED_SENSOR_KEY = "on_corrupt_frame"
MOVED_SENSOR_MESSAGE = (
    "on_corrupt_frame moved to the [pipeline] table (one policy for every sensor): "
    'write [pipeline] on_corrupt_frame = "skip" or "error"'
)


def _scans_table(values, *, source, base_dir: Path) -> dict[str, Any] | None:
    """``[output.scans]`` validated (None: no filtered scans are written)."""
    from .scans_out.options import SCANS_OPTIONS, SCANS_TABLE

    if values is None:
        return None
    if not isinstance(values, dict):
        raise ConfigError(
            f"expected a table [{SCANS_TABLE}], got {_describe(values)}", file=source, table="output", key="scans"
        )
    return validate_options(SCANS_OPTIONS, values, source=source, table=SCANS_TABLE, base_dir=base_dir)


def _stage(
    raw_table: dict, table: str, kind: str, default_name: str | None, *, registry, source, base_dir: Path
) -> StageConfig:
    values = dict(raw_table)
    name = values.pop("name", default_name)
    if name is None:
        raise ConfigError(
            f"missing key 'name' (which {kind} to use); available: {', '.join(registry.names(kind))}",
            file=source,
            table=table,
            key="name",
        )
    if not isinstance(name, str):
        raise ConfigError(
            f"expected a string (the {kind}'s name), got {_describe(name)}", file=source, table=table, key="name"
        )
    entry = _provider_entry(registry, kind, name, source=source, table=table)
    declared = {option.name for option in entry.provider.options}
    if kind == "sensor" and MOVED_SENSOR_KEY in values and MOVED_SENSOR_KEY not in declared:
        raise ConfigError(MOVED_SENSOR_MESSAGE, file=source, table=table, key=MOVED_SENSOR_KEY)
    extra_tables = removal_stage_tables() if table == "removal" else {}
    found = _Collected()
    subtables: dict[str, dict[str, Any]] = {}
    for sub, sub_options in extra_tables.items():
        sub_values = values.pop(sub, {})
        with found.collect():
            if not isinstance(sub_values, dict):
                raise ConfigError(
                    f"expected a table [{table}.{sub}], got {_describe(sub_values)}", file=source, table=table, key=sub
                )
            subtables[sub] = validate_options(
                sub_options, sub_values, source=source, table=f"{table}.{sub}", base_dir=base_dir
            )
    allowed_extra = ["name", *extra_tables]
    with found.collect():
        options = validate_options(
            entry.provider.options,
            values,
            source=source,
            table=table,
            base_dir=base_dir,
            owner=f"{kind} {name!r}",
            extra_keys=allowed_extra,
        )
        for key in [k for t, k in _FILE_OR_NAME_OPTIONS if t == table and k in values]:
            options[key] = _file_or_name(options[key], base_dir)
    found.raise_any()
    return StageConfig(entry, options, subtables)


def _file_or_name(value, base_dir: Path):
    """A relative file path resolved from ``base_dir``; a bare name (no folder, no suffix) unchanged."""
    if not isinstance(value, str):
        return value
    path = Path(value).expanduser()
    if path.is_absolute() or (os.sep not in value and "/" not in value and not path.suffix):
        return value
    return str(base_dir / path)


def apply_defaults(raw: dict, registry: Registry) -> dict:
    """``raw`` with the defaults that depend on other tables filled in (a new dict; keys it sets win).

    * a ``[detector]`` other than ``none`` without a ``[removal]`` table gets the recommended
      removal (:data:`RECOMMENDED_REMOVALS`): naming a detector means "remove what it finds";
      ``[removal] name = "none"`` stays the explicit baseline;
    * ``[pipeline] profile`` (:data:`PROFILES`) fills its group of option defaults.

    Anything malformed is left as it is, for validation to report.
    """
    raw = copy.deepcopy(raw)
    detector = raw.get("detector")
    if isinstance(detector, dict) and detector.get("name", "none") != "none" and "removal" not in raw:
        available = registry.names("removal")
        name = next((n for n in RECOMMENDED_REMOVALS if n in available), None)
        if name is not None:
            raw["removal"] = {"name": name, **copy.deepcopy(RECOMMENDED_REMOVAL_STAGES)}
    pipeline = raw.get("pipeline", {})
    profile = pipeline.get("profile", "indoor-robot") if isinstance(pipeline, dict) else None
    for table, values in PROFILES.get(profile, {}).items():
        current = raw.get(table, {})
        kind, default_name = PLUGIN_TABLES[table]
        if not isinstance(current, dict):
            continue
        try:
            declared = {
                option.name for option in registry.get(kind, current.get("name", default_name)).provider.options
            }
        except (UserError, TypeError):
            continue
        for key, value in values.items():
            if key in declared and key not in current:
                raw.setdefault(table, {})[key] = value
    return raw


def _provider_entry(registry: Registry, kind: str, name: str, *, source, table: str) -> Registered:
    """The registered provider, or a ConfigError at ``[table] name`` listing the alternatives."""
    try:
        return registry.get(kind, name)
    except UserError as error:
        raise ConfigError(str(error), file=source, table=table, key="name") from None


def validate_options(
    declared: typing.Sequence[Option],
    values: dict,
    *,
    source: str | Path,
    table: str,
    base_dir: Path,
    owner: str | None = None,
    extra_keys: typing.Sequence[str] = (),
) -> dict[str, Any]:
    """Check ``values`` against ``declared`` options; return every option with defaults filled in."""
    by_name = {option.name: option for option in declared}
    found = _Collected()
    for key in values:
        if key not in by_name:
            allowed = [*extra_keys, *by_name]
            whose = f" for {owner}" if owner else ""
            found.errors.append(
                ConfigError(
                    f"unknown key{whose}{did_you_mean(key, allowed)}; allowed keys: {', '.join(allowed) or '(none)'}",
                    file=source,
                    table=table,
                    key=key,
                )
            )
    result: dict[str, Any] = {}
    for option in declared:
        with found.collect():
            if option.name in values:
                result[option.name] = _check_value(
                    option, values[option.name], source=source, table=table, base_dir=base_dir
                )
            elif option.required:
                raise ConfigError(
                    f"missing key (expected a {option.type_name}: {option.help})",
                    file=source,
                    table=table,
                    key=option.name,
                )
            else:
                result[option.name] = copy.deepcopy(option.default)
    found.raise_any()
    return result


def _describe(value) -> str:
    kind = {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a table",
    }.get(type(value), type(value).__name__)
    return f"{kind} ({value!r})" if not isinstance(value, (dict, list)) else kind


def _check_value(option: Option, value, *, source, table: str, base_dir: Path):
    def fail(expected: str):
        raise ConfigError(f"expected {expected}, got {_describe(value)}", file=source, table=table, key=option.name)

    origin = typing.get_origin(option.type)
    if origin is list:
        (inner,) = typing.get_args(option.type)
        if not isinstance(value, list):
            fail(f"a list of {Option('', inner, None, '').type_name}")
        item_option = Option(
            option.name,
            inner,
            None,
            option.help,
            option.choices,
            must_exist=option.must_exist,
            min=option.min,
            max=option.max,
        )
        items = [_check_value(item_option, item, source=source, table=table, base_dir=base_dir) for item in value]
        return _checked(option, items, source=source, table=table)
    if option.type is bool:
        if not isinstance(value, bool):
            fail("a boolean (true or false)")
    elif option.type is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail("an integer")
    elif option.type is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail("a number")
        value = float(value)
        if not math.isfinite(value):
            fail("a finite number")
    elif option.type is str:
        if not isinstance(value, str):
            fail("a string")
    elif option.type is Path:
        if not isinstance(value, (str, os.PathLike)):
            fail("a path (a string)")
        path = Path(value).expanduser()
        value = path if path.is_absolute() else (base_dir / path)
        if option.must_exist and not value.exists():
            raise ConfigError(
                f"path does not exist: {value} (expected {option.help})", file=source, table=table, key=option.name
            )
    elif option.type is dict:
        if not isinstance(value, dict):
            fail("a table")
    else:
        raise TypeError(f"option {option.name!r} has an unsupported type {option.type!r}")
    if option.choices is not None and value not in option.choices:
        raise ConfigError(
            f"expected one of {', '.join(map(repr, option.choices))}, got {value!r}"
            f"{did_you_mean(str(value), map(str, option.choices))}",
            file=source,
            table=table,
            key=option.name,
        )
    if option.min is not None and value < option.min:
        raise ConfigError(f"expected a value >= {option.min}, got {value!r}", file=source, table=table, key=option.name)
    if option.max is not None and value > option.max:
        raise ConfigError(f"expected a value <= {option.max}, got {value!r}", file=source, table=table, key=option.name)
    return _checked(option, value, source=source, table=table)


def _checked(option: Option, value, *, source, table: str):
    """``value`` once the option's own ``check`` (if any) accepts it."""
    problem = option.check(value) if option.check is not None else None
    if problem:
        raise ConfigError(f"{problem}, got {value!r}", file=source, table=table, key=option.name)
    return value


def load_detector_config(
    path: str | Path | None, overrides: typing.Sequence[str] = (), *, registry: Registry | None = None
) -> StageConfig:
    """The ``[detector]`` table alone (of a pipeline.toml, or ``yolo`` by default), validated.

    For tools that only detect (``dynfilter detect``); ``overrides`` are ``detector.key=value``.
    """
    if registry is None:
        from .plugins import load_registry

        registry = load_registry()
    source: str | Path = "<command line>"
    base_dir = Path.cwd()
    table: dict = {"name": "yolo"}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file not found (expected a pipeline TOML file at {path.resolve()})", file=path)
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8")).get("detector", table)
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"not valid TOML: {error}", file=path) from None
        source, base_dir = path, path.parent
    for text in overrides:
        keys, _ = parse_override(text)
        if keys[0] != "detector":
            raise ConfigError(f"--set {text!r}: only detector.* keys apply here")
    raw = apply_overrides({"detector": table}, overrides, source=source)["detector"]
    name = raw.pop("name", "yolo")
    entry = _provider_entry(registry, "detector", name, source=source, table="detector")
    options = validate_options(
        entry.provider.options,
        raw,
        source=source,
        table="detector",
        base_dir=base_dir,
        owner=f"detector {name!r}",
        extra_keys=["name"],
    )
    if "model" in raw and path is not None:
        options["model"] = _file_or_name(options["model"], Path(path).absolute().parent)
    return StageConfig(entry, options, {})


def resolve_planar(config: PipelineConfig, platform: str | None) -> bool | None:
    """Resolve the backend's ``planar = "auto"`` (its default) from the sensor's platform, in place.

    On when the sensor declares a ground robot (:data:`dynfilter.providers.GROUND_ROBOT`),
    off otherwise. Returns the value the backend gets (None: it has no ``planar``), which
    the resolved config and ``summary.json`` then record.
    """
    from .providers import GROUND_ROBOT

    options = config.stages["backend"].options
    if "planar" not in options:
        return None
    if options["planar"] == "auto":
        options["planar"] = platform == GROUND_ROBOT
    return bool(options["planar"])


def build_provider(kind: str, name: str, *, registry: Registry | None = None, **options):
    """Build one provider from code, its options validated as a config table would be.

    ``build_provider("backend", "kiss-icp", voxel_size=0.5)``: declared defaults fill
    what is not given; an unknown option or a wrong type is a :class:`ConfigError`.
    """
    if registry is None:
        from .plugins import load_registry

        registry = load_registry()
    entry = _provider_entry(registry, kind, name, source="<code>", table=kind)
    values = validate_options(
        entry.provider.options, options, source="<code>", table=kind, base_dir=Path.cwd(), owner=f"{kind} {name!r}"
    )
    return StageConfig(entry, values, {}).build()
