"""The layout's rules, checked: small modules, the core never imports a plugin, plugins use dynfilter.api."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CORE = REPO / "src" / "dynfilter"
PLUGINS = REPO / "plugins"
PLUGIN_PACKAGES = ("dynfilter_sensors", "dynfilter_detectors", "dynfilter_backends")
MAX_LINES = 500


def python_files(root: Path) -> list[Path]:
    return sorted(path for path in root.rglob("*.py") if "__pycache__" not in path.parts)


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """Absolute module names a file imports (``from . import x`` inside dynfilter resolves to dynfilter...)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append((node.lineno, node.module))
    return names


@pytest.mark.parametrize("root", [CORE, PLUGINS], ids=["src", "plugins"])
def test_no_module_is_over_500_lines(root):
    lengths = {str(path.relative_to(REPO)): len(path.read_text().splitlines()) for path in python_files(root)}
    long = {name: count for name, count in lengths.items() if count > MAX_LINES}
    assert not long, f"split these into one-job modules: {long}"


def test_the_core_never_imports_a_plugin():
    offenders = [
        f"{path.relative_to(REPO)}:{line} imports {module}"
        for path in python_files(CORE)
        for line, module in imported_modules(path)
        if module.split(".")[0] in PLUGIN_PACKAGES
    ]
    assert not offenders, offenders


def test_plugins_use_only_the_public_api_of_the_core():
    """A built-in plugin is written as a third party's would be: everything from ``dynfilter.api``."""
    offenders = [
        f"{path.relative_to(REPO)}:{line} imports {module}"
        for root in (PLUGINS, REPO / "examples" / "third_party_plugin")
        for path in python_files(root)
        for line, module in imported_modules(path)
        if module.split(".")[0] == "dynfilter" and module != "dynfilter.api"
    ]
    assert not offenders, offenders
