"""Pipeline configs: ``pipeline.toml`` loading, ``--set`` overrides and validation.

A config has one table per stage. The plugin tables (``[sensor]``, ``[detector]``,
``[removal]``, ``[backend]``) name their provider with ``name = "..."`` and hold
that provider's declared options; ``[output]``, ``[rerun]``, ``[pipeline]`` and ``[relay]``
hold the core's own options (:mod:`.config_tables`), declared the same way; values are
checked by :mod:`.option_values`. Every error names the
file, the table, the key, what was expected and what is allowed.
"""

from __future__ import annotations

import copy
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config_tables import (
    _FILE_OR_NAME_OPTIONS,
    CORE_TABLES,
    MOVED_SENSOR_KEY,
    MOVED_SENSOR_MESSAGE,
    PLUGIN_TABLES,
    PROFILES,
    RECOMMENDED_REMOVAL_STAGES,
    RECOMMENDED_REMOVALS,
    removal_stage_tables,
)
from .errors import ConfigError, ConfigErrors, UserError, did_you_mean
from .option_values import CollectedErrors, describe_value, validate_options
from .plugins import Registered, Registry
from .relay import RELAY_OPTIONS

__all__ = [
    "StageConfig",
    "PipelineConfig",
    "load_config",
    "parse_override",
    "apply_overrides",
    "validate_config",
    "load_detector_config",
    "build_provider",
    "resolve_planar",
    "apply_defaults",
]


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
        raw = tomllib.loads(path.read_text(encoding="utf-8-sig"))  # (a BOM: Windows editors)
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
    found = CollectedErrors()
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
                raise ConfigError(
                    f"{table!r} must be a table ([{table}]), got {describe_value(raw[table])}", file=source
                )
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
            from .scans_out.options import validate_scans_table

            with found.collect():
                core[table]["scans"] = validate_scans_table(scans, source=source, base_dir=base_dir)
    if "sensor" in stages and core.get("output", {}).get("scans"):
        with found.collect():
            from .scans_out.options import check_scans_apart_from_input

            check_scans_apart_from_input(core["output"]["scans"], stages["sensor"], source)
    if "sensor" in stages and "relay" in core:
        from .relay import relay_problems, relay_sensor_options

        for problem in relay_problems(core["relay"], relay_sensor_options(stages["sensor"], registry)):
            found.errors.append(ConfigError(problem.detail, file=source, table=problem.table, key=problem.key))
    found.raise_any()
    return PipelineConfig(
        str(source), stages, core["output"], core["rerun"], core["pipeline"], registry, relay=core["relay"]
    )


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
            f"expected a string (the {kind}'s name), got {describe_value(name)}", file=source, table=table, key="name"
        )
    entry = _provider_entry(registry, kind, name, source=source, table=table)
    declared = {option.name for option in entry.provider.options}
    if kind == "sensor" and MOVED_SENSOR_KEY in values and MOVED_SENSOR_KEY not in declared:
        raise ConfigError(MOVED_SENSOR_MESSAGE, file=source, table=table, key=MOVED_SENSOR_KEY)
    extra_tables = removal_stage_tables() if table == "removal" else {}
    found = CollectedErrors()
    subtables: dict[str, dict[str, Any]] = {}
    for sub, sub_options in extra_tables.items():
        sub_values = values.pop(sub, {})
        with found.collect():
            if not isinstance(sub_values, dict):
                raise ConfigError(
                    f"expected a table [{table}.{sub}], got {describe_value(sub_values)}",
                    file=source,
                    table=table,
                    key=sub,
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
    if table == "removal" and not found.errors:
        from .removal.stage import check_size_priors

        with found.collect():
            check_size_priors(entry.name, options, subtables.get("verify"), source)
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

    * a ``[detector]`` other than ``none`` without a ``[removal]`` name gets the recommended
      removal (:data:`RECOMMENDED_REMOVALS`): naming a detector means "remove what it finds";
      the table's other keys still apply; ``[removal] name = "none"`` stays the explicit baseline;
    * ``[pipeline] profile`` (:data:`PROFILES`) fills its group of option defaults.

    Anything malformed is left as it is, for validation to report.
    """
    raw = copy.deepcopy(raw)
    detector = raw.get("detector")
    # A [removal] table that only tunes (``--set removal.verify.x=...``, no name) keeps the
    # recommended removal too: without it, the run silently removed nothing.
    removal = raw.get("removal", {})
    unnamed = isinstance(removal, dict) and "name" not in removal
    if isinstance(detector, dict) and detector.get("name", "none") != "none" and unnamed:
        available = registry.names("removal")
        name = next((n for n in RECOMMENDED_REMOVALS if n in available), None)
        if name is not None:
            stages = copy.deepcopy(RECOMMENDED_REMOVAL_STAGES)
            for key, value in removal.items():
                stages[key] = {**stages[key], **value} if key in stages and isinstance(value, dict) else value
            raw["removal"] = {"name": name, **stages}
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
        subtables = removal_stage_tables() if table == "removal" else {}
        for key, value in values.items():
            if key in subtables and isinstance(current.get(key, {}), dict):  # e.g. [removal.verify]
                raw.setdefault(table, {})[key] = {**value, **current.get(key, {})}
            elif key in declared and key not in current:
                raw.setdefault(table, {})[key] = value
    return raw


def _provider_entry(registry: Registry, kind: str, name: str, *, source, table: str) -> Registered:
    """The registered provider, or a ConfigError at ``[table] name`` listing the alternatives."""
    try:
        return registry.get(kind, name)
    except UserError as error:
        raise ConfigError(str(error), file=source, table=table, key="name") from None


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
            table = tomllib.loads(path.read_text(encoding="utf-8-sig")).get("detector", table)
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
