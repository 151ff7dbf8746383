"""Plugin discovery through entry points, with the example third-party package installed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dynfilter.errors import UserError
from dynfilter.plugins import load_registry, plugin_manager, Registry

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "third_party_plugin"


def pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args], check=True)


@pytest.fixture(scope="module")
def example_installed():
    """Install examples/third_party_plugin into this environment, as a user would."""
    pip("install", "--no-deps", "--no-build-isolation", str(EXAMPLE))
    load_registry.cache_clear()
    yield
    load_registry.cache_clear()


def test_builtins_come_from_the_dynfilter_distribution():
    registry = load_registry()
    for kind, name in [("sensor", "simulated-corridor"), ("detector", "ground-truth"), ("detector", "yolo"),
                       ("removal", "frustum"), ("backend", "simple-icp"), ("backend", "kiss-icp")]:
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
    listing = subprocess.run([sys.executable, "-m", "dynfilter.cli", "plugins", "--json"],
                             capture_output=True, text=True, check=True)
    names = {(p["kind"], p["name"], p["distribution"]) for p in json.loads(listing.stdout)}
    assert ("detector", "hi-vis", "dynfilter-example-plugins") in names
    assert ("backend", "point-to-plane", "dynfilter-example-plugins") in names
    assert ("backend", "simple-icp", "dynfilter") in names


def test_pipeline_runs_through_the_external_plugins(example_installed, tmp_path):
    from dynfilter.pipeline import run_pipeline

    summary = run_pipeline({
        "sensor": {"name": "simulated-corridor", "preset": "experiment-1", "frames": 3},
        "detector": {"name": "hi-vis"},
        "removal": {"name": "frustum"},
        "backend": {"name": "point-to-plane"},
        "rerun": {"enabled": False},
    }, output_dir=tmp_path / "run")
    assert summary["frames"] == 3 and summary["complete"]
    assert summary["plugins"]["backend"] == {"name": "point-to-plane", "distribution": "dynfilter-example-plugins",
                                             "version": "0.1.0"}
    assert summary["metrics"]["trajectory"]["ate_rmse_m"] < 0.5


def test_two_providers_with_one_name_is_an_error_naming_both(example_installed, tmp_path):
    clash = tmp_path / "clash"
    (clash / "dynfilter_clash").mkdir(parents=True)
    (clash / "dynfilter_clash" / "__init__.py").write_text(
        "from dynfilter import hookimpl, Provider\n"
        "class Nothing:\n    def detect(self, frame):\n        return []\n"
        "@hookimpl\ndef dynfilter_providers():\n"
        "    return [Provider('detector', 'hi-vis', Nothing, 'a clash')]\n")
    (clash / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools"]\nbuild-backend = "setuptools.build_meta"\n'
        '[project]\nname = "dynfilter-clash"\nversion = "9.9"\n'
        '[project.entry-points.dynfilter]\nclash = "dynfilter_clash"\n')
    pip("install", "--no-deps", "--no-build-isolation", str(clash))
    try:
        with pytest.raises(UserError) as error:
            Registry(plugin_manager())
        message = str(error.value)
        assert "two detector providers are named 'hi-vis'" in message
        assert "dynfilter-example-plugins" in message and "dynfilter-clash" in message
    finally:
        pip("uninstall", "-y", "dynfilter-clash")
