"""The demo as a new user meets it: a wheel installed outside the repository, ``dynfilter demo``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from test_overview import evo_ape_rmse

REPO = Path(__file__).resolve().parents[1]


def test_demo_config_mirrors_examples_corridor():
    packaged = tomllib.loads((REPO / "src" / "dynfilter" / "demo.toml").read_text())
    example = tomllib.loads((REPO / "examples" / "corridor.toml").read_text())
    assert packaged == example


def test_run_without_config_or_input_points_to_the_demo(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "dynfilter.cli", "run"], capture_output=True, text=True, cwd=tmp_path
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "dynfilter demo" in result.stderr and "--input" in result.stderr


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory):
    """A wheel of this checkout installed into a throwaway venv (dependencies from the system's)."""
    root = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "-q",  # isolated, as a user builds it
            "-w",
            str(root / "dist"),
            str(REPO),
        ],
        check=True,
        capture_output=True,
        timeout=600,
    )
    (wheel,) = (root / "dist").glob("dynfilter-*.whl")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    subprocess.run(
        [str(python), "-m", "pip", "install", "--no-deps", "-q", str(wheel)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    return wheel, venv


def test_wheel_holds_the_plugins_and_the_demo_config(installed_wheel):
    wheel, _ = installed_wheel
    names = zipfile.ZipFile(wheel).namelist()
    assert "dynfilter/demo.toml" in names
    for module in (
        "dynfilter_sensors/simulated_corridor.py",
        "dynfilter_sensors/simulator/__init__.py",
        "dynfilter_detectors/ground_truth.py",
        "dynfilter_backends/simple_icp.py",
        "dynfilter/removal/__init__.py",
        "dynfilter/overview.py",
    ):
        assert module in names, module
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "simulated-corridor = dynfilter_sensors.simulated_corridor" in text


def test_demo_from_the_installed_wheel_outside_the_repository(installed_wheel, tmp_path):
    _, venv = installed_wheel
    elsewhere = tmp_path / "somewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DISPLAY", "WAYLAND_DISPLAY")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import dynfilter; print(dynfilter.__file__)"],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        env=env,
        check=True,
    ).stdout
    assert Path(where.strip()).is_relative_to(venv), where  # the wheel's copy, not a checkout's
    result = subprocess.run(
        [str(venv / "bin" / "dynfilter"), "demo", "--max-frames", "5", "--output", "X", "--no-progress"],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        env=env,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr
    run = elsewhere / "X"
    for name in ("overview.png", "gt.tum", "metrics.json", "trajectory.tum", "map.ply", "recording.rrd"):
        assert (run / name).is_file(), name
    ate = json.loads((run / "metrics.json").read_text())["trajectory"]["ate_rmse_m"]
    assert evo_ape_rmse(run) == pytest.approx(ate, rel=1e-4, abs=1e-6)
