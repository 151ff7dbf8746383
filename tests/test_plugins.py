"""Plugin discovery through entry points, with the example third-party package installed.

The example is installed as a user would (pip), but into a throwaway folder under the
test's temporary directory, built from a copy of its sources there: the environment
the tests run in is left as it was (no distribution added, no ``build/`` or
``egg-info`` in ``examples/``). Where the example is already installed, it is used
as it is.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pytest

from dynfilter.errors import UserError
from dynfilter.plugins import Registry, load_registry, plugin_manager
from dynfilter.providers import Provider, option, options_of

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "third_party_plugin"


def pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args], check=True)


def install_into(source: Path, scratch: Path) -> Path:
    """``pip install`` a copy of ``source`` into ``scratch/site`` (built in ``scratch``); returns that folder."""
    copy = scratch / source.name
    shutil.copytree(source, copy, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    target = scratch / "site"
    pip("install", "--no-deps", "--no-build-isolation", "--target", str(target), str(copy))
    return target


class _OnPath:
    """A folder on this process's sys.path and on PYTHONPATH (for subprocesses), until undone."""

    def __init__(self, folder: Path):
        self.folder = str(folder)
        self.previous = os.environ.get("PYTHONPATH")
        sys.path.insert(0, self.folder)
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [self.folder, self.previous]))
        importlib.invalidate_caches()
        load_registry.cache_clear()

    def undo(self) -> None:
        sys.path.remove(self.folder)
        if self.previous is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = self.previous
        importlib.invalidate_caches()
        load_registry.cache_clear()


@pytest.fixture(scope="module")
def example_installed(tmp_path_factory):
    """examples/third_party_plugin installed with pip into a throwaway folder (or already installed)."""
    try:
        importlib.metadata.distribution("dynfilter-example-plugins")
        on_path = None  # installed in this environment already: discovered as it is
    except importlib.metadata.PackageNotFoundError:
        on_path = _OnPath(install_into(EXAMPLE, tmp_path_factory.mktemp("example-plugin")))
    load_registry.cache_clear()
    yield
    if on_path is not None:
        on_path.undo()
    load_registry.cache_clear()


def test_builtins_come_from_the_dynfilter_distribution():
    registry = load_registry()
    for kind, name in [
        ("sensor", "simulated-corridor"),
        ("detector", "ground-truth"),
        ("detector", "yolo"),
        ("removal", "frustum"),
        ("backend", "simple-icp"),
        ("backend", "kiss-icp"),
    ]:
        entry = registry.get(kind, name)
        assert entry.distribution == "dynfilter"
        assert entry.provider.description


def test_unknown_provider_suggests():
    with pytest.raises(UserError, match=r"unknown backend 'kiss_icp' \(did you mean 'kiss-icp'\?\)"):
        load_registry().get("backend", "kiss_icp")


def test_external_package_is_discovered(example_installed):
    registry = Registry(plugin_manager())
    hivis = registry.get("detector", "hi-vis")
    plane = registry.get("backend", "point-to-plane")
    assert hivis.distribution == plane.distribution == "dynfilter-example-plugins"
    assert hivis.version == "0.1.0"
    listing = subprocess.run(
        [sys.executable, "-m", "dynfilter.cli", "plugins", "--json"], capture_output=True, text=True, check=True
    )
    names = {(p["kind"], p["name"], p["distribution"]) for p in json.loads(listing.stdout)}
    assert ("detector", "hi-vis", "dynfilter-example-plugins") in names
    assert ("backend", "point-to-plane", "dynfilter-example-plugins") in names
    assert ("backend", "simple-icp", "dynfilter") in names


def test_pipeline_runs_through_the_external_plugins(example_installed, tmp_path):
    from dynfilter.pipeline import run_pipeline

    summary = run_pipeline(
        {
            "sensor": {"name": "simulated-corridor", "preset": "experiment-1", "frames": 3},
            "detector": {"name": "hi-vis"},
            "removal": {"name": "frustum"},
            "backend": {"name": "point-to-plane"},
            "rerun": {"enabled": False},
        },
        output_dir=tmp_path / "run",
    )
    assert summary["frames"] == 3 and summary["complete"]
    assert summary["plugins"]["backend"] == {
        "name": "point-to-plane",
        "distribution": "dynfilter-example-plugins",
        "version": "0.1.0",
    }
    assert summary["metrics"]["trajectory"]["ate_rmse_m"] < 0.5


def test_two_providers_with_one_name_is_an_error_naming_both(example_installed, tmp_path):
    clash = tmp_path / "clash"
    (clash / "dynfilter_clash").mkdir(parents=True)
    (clash / "dynfilter_clash" / "__init__.py").write_text(
        "from dynfilter import hookimpl, Provider\n"
        "class Nothing:\n    def detect(self, frame):\n        return []\n"
        "@hookimpl\ndef dynfilter_providers():\n"
        "    return [Provider('detector', 'hi-vis', Nothing, 'a clash')]\n"
    )
    (clash / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools"]\nbuild-backend = "setuptools.build_meta"\n'
        '[project]\nname = "dynfilter-clash"\nversion = "9.9"\n'
        '[project.entry-points.dynfilter]\nclash = "dynfilter_clash"\n'
    )
    on_path = _OnPath(install_into(clash, tmp_path / "clash-install"))
    try:
        with pytest.raises(UserError) as error:
            Registry(plugin_manager())
        message = str(error.value)
        assert "two detector providers are named 'hi-vis'" in message
        assert "dynfilter-example-plugins" in message and "dynfilter-clash" in message
    finally:
        on_path.undo()


def test_a_factory_that_cannot_take_its_params_is_refused_at_registration(tmp_path):
    """A plugin whose factory still takes keyword options (the pre-params way) fails when it
    loads, with an error naming the provider, the plugin and the distribution, not mid-run."""
    package = tmp_path / "kwargs-plugin"
    (package / "dynfilter_kwargs").mkdir(parents=True)
    (package / "dynfilter_kwargs" / "__init__.py").write_text(
        "from dataclasses import dataclass\n"
        "from dynfilter import hookimpl\n"
        "from dynfilter.providers import Provider, option\n"
        "@dataclass(frozen=True)\n"
        "class BlobParams:\n"
        "    min_pixels: int = option(80, 'least blob area, pixels', min=1)\n"
        "class BlobDetector:\n"
        "    def __init__(self, *, min_pixels: int = 80):\n"
        "        self.min_pixels = min_pixels\n"
        "    def detect(self, frame):\n"
        "        return []\n"
        "@hookimpl\ndef dynfilter_providers():\n"
        "    return [Provider('detector', 'blobs', BlobDetector, 'blobs', BlobParams)]\n"
    )
    (package / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools"]\nbuild-backend = "setuptools.build_meta"\n'
        '[project]\nname = "dynfilter-kwargs-plugin"\nversion = "0.3"\n'
        '[project.entry-points.dynfilter]\nblobs = "dynfilter_kwargs"\n'
    )
    on_path = _OnPath(install_into(package, tmp_path / "install"))
    try:
        with pytest.raises(UserError) as error:
            Registry(plugin_manager())
        message = str(error.value)
        assert "detector 'blobs'" in message and "plugin 'blobs'" in message
        assert "distribution 'dynfilter-kwargs-plugin' 0.3" in message
        assert "cannot be called with one BlobParams instance" in message
    finally:
        on_path.undo()


def _odd_check(value) -> str | None:
    return None if len(value) % 2 == 0 else "expected pairs"


@dataclass(frozen=True)
class _ExampleParams:
    mode: Literal["fast", "exact"] = option("fast", "what to favour")
    calibration: Path | None = option(None, "calibration file", must_exist=True)
    band: list[float] = option([-0.5, 1.3], "height band, m", check=_odd_check)
    voxel_size: float = option(0.25, "voxel size, m", min=0.01, max=2.0)
    not_an_option: int = 7  # a plain field: no option() metadata, so not declared


def test_options_of_derives_types_choices_and_defaults_from_the_dataclass():
    mode, calibration, band, voxel = options_of(_ExampleParams)
    assert (mode.name, mode.type, mode.default, mode.choices) == ("mode", str, "fast", ("fast", "exact"))
    assert (calibration.type, calibration.default, calibration.must_exist) == (Path, None, True)
    assert calibration.type_name == "path" and calibration.choices is None
    assert (band.type, band.default, band.type_name) == (list[float], [-0.5, 1.3], "list of number")
    assert band.check([1.0]) == "expected pairs" and band.check([1.0, 2.0]) is None
    assert (voxel.type, voxel.default, voxel.min, voxel.max, voxel.help) == (float, 0.25, 0.01, 2.0, "voxel size, m")
    # A list default is a fresh copy for every instance (a frozen dataclass's list is still mutable).
    first, second = _ExampleParams(), _ExampleParams()
    first.band.append(9.0)
    assert second.band == [-0.5, 1.3] and options_of(_ExampleParams)[2].default == [-0.5, 1.3]


def test_the_factory_gets_one_params_instance_built_from_the_validated_values():
    made = []
    provider = Provider("detector", "example", lambda params: made.append(params) or params, "x", _ExampleParams)
    provider.create({"mode": "exact", "band": [0.0, 1.0]})
    assert made == [_ExampleParams(mode="exact", band=[0.0, 1.0])]
    assert provider.signature_problem() is None
    assert (
        "cannot be called with one _ExampleParams instance"
        in Provider("detector", "example", lambda: None, "x", _ExampleParams).signature_problem()
    )
