"""Checking one table's values against its declared options: types, ranges, choices, paths.

Every error names the file, the table and the key, and says what was expected.
"""

from __future__ import annotations

import copy
import math
import os
import typing
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .errors import ConfigError, ConfigErrors, did_you_mean
from .providers import Option

__all__ = ["validate_options", "describe_value", "CollectedErrors"]


class CollectedErrors:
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
    found = CollectedErrors()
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


def describe_value(value) -> str:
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
        raise ConfigError(
            f"expected {expected}, got {describe_value(value)}", file=source, table=table, key=option.name
        )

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
        if not str(value).strip():  # "" would be the config's own folder
            fail("a path (a non-empty string)")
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
