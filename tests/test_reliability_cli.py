"""Issue 15, items 18-20: the test suite leaves the environment alone; config errors; Open3D
missing its system library."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from reliability_helpers import REPO, dynfilter, invoke, kitti_config, write_kitti_folder
from test_bad_input import assert_user_error

# -- 18. the plugin tests install nothing into the environment ------------------------------------

LIST_DISTRIBUTIONS = (
    "import importlib.metadata as m, json; print(json.dumps(sorted("
    "(d.metadata['Name'], str(d._path)) for d in m.distributions())))"
)


def _distributions() -> list:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [sys.executable, "-c", LIST_DISTRIBUTIONS], capture_output=True, text=True, check=True, env=env
    )
    return json.loads(result.stdout)


def _build_leftovers() -> list[str]:
    example = REPO / "examples" / "third_party_plugin"
    return sorted(
        str(p.relative_to(example)) for p in example.rglob("*") if p.name == "build" or p.name.endswith(".egg-info")
    )


def test_the_plugin_tests_leave_the_environment_and_examples_as_they_were(tmp_path):
    before, leftovers_before = _distributions(), _build_leftovers()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "--basetemp",
            str(tmp_path / "basetemp"),
            "tests/test_plugins.py::test_external_package_is_discovered",
            "tests/test_plugins.py::test_two_providers_with_one_name_is_an_error_naming_both",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert _distributions() == before, "the plugin tests installed or removed a distribution"
    assert _build_leftovers() == leftovers_before == [], "build/ or egg-info left in examples/"


# -- 19. config errors ----------------------------------------------------------------------------


@pytest.fixture
def kitti(tmp_path) -> Path:
    return write_kitti_folder(tmp_path / "kitti", 3)


def test_every_error_of_a_config_is_reported_at_once(tmp_path, kitti):
    config = kitti_config(
        kitti,
        tmp_path / "pipeline.toml",
        backend={"voxel_sise": 0.2},
        output={"flush_every": "often", "map_format": "obj"},
        rerun={"map_every": 0},
    )
    result = invoke("run", config, "--output", tmp_path / "run", "--no-progress")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "4 errors in the config:" in result.stderr
    for text in (
        "[backend] voxel_sise: unknown key",
        "[output] flush_every: expected an integer",
        "[output] map_format: expected one of 'ply', 'pcd'",
        "[rerun] map_every: expected a value >= 1",
    ):
        assert f"{config}: {text}" in result.stderr, (text, result.stderr)


def test_an_error_from_set_names_set_not_the_file(tmp_path, kitti):
    config = kitti_config(kitti, tmp_path / "pipeline.toml")
    result = invoke(
        "run",
        config,
        "--output",
        tmp_path / "run",
        "--no-progress",
        "--set",
        "backend.voxel_size=-1",
        "--set",
        "removal.tracking.max_missed=often",
    )
    assert result.returncode == 2, result.stderr
    assert "--set backend.voxel_size=-1: [backend] voxel_size: expected a value" in result.stderr
    assert (
        "--set removal.tracking.max_missed=often: [removal.tracking] max_missed: expected an integer" in result.stderr
    )
    assert f"{config}: [backend]" not in result.stderr


def test_debug_shows_the_traceback_and_still_exits_2(tmp_path, kitti):
    config = kitti_config(kitti, tmp_path / "pipeline.toml", backend={"voxel_sise": 0.2})
    result = dynfilter("--debug", "run", config, "--output", tmp_path / "run")
    assert result.returncode == 2, result.stderr
    assert "Traceback" in result.stderr and "[backend] voxel_sise" in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("error: ")


def test_the_detector_model_path_resolves_from_the_config_folder(tmp_path, kitti, shared_dir):
    folder = tmp_path / "configs"
    (folder / "models").mkdir(parents=True)
    (folder / "models" / "nano.onnx").symlink_to(shared_dir / "models" / "yolox_nano.onnx")
    config = kitti_config(kitti, folder / "pipeline.toml", detector={"name": "yolo", "model": "models/nano.onnx"})
    result = invoke("run", config, "--output", tmp_path / "run", "--max-frames", "1", "--no-progress")
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["config"]["detector"]["model"] == str(folder / "models" / "nano.onnx")
    assert not Path(REPO / "models" / "nano.onnx").exists()  # not looked up from the working directory


# -- 20. Open3D without libusb --------------------------------------------------------------------

NO_LIBUSB = textwrap.dedent('''
    """sitecustomize: ``import open3d`` fails as it does on a machine without libusb-1.0.so.0."""
    import importlib.metadata
    import sys


    class _NoLibusb:
        def find_spec(self, name, path=None, target=None):
            if name == "open3d" or name.startswith("open3d."):
                raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
            return None


    sys.meta_path.insert(0, _NoLibusb())

    # Third-party dynfilter plugins installed in this environment (e.g. the example, by an older
    # test suite) import Open3D themselves; they are not what is tested here.
    _distributions = importlib.metadata.distributions


    def _without_third_party_plugins(**kwargs):
        for dist in _distributions(**kwargs):
            name = dist.metadata["Name"] or ""
            if name != "dynfilter" and any(ep.group == "dynfilter" for ep in dist.entry_points):
                continue
            yield dist


    importlib.metadata.distributions = _without_third_party_plugins
''')


def test_without_libusb_the_cli_works_and_says_what_to_install(tmp_path, kitti):
    (tmp_path / "hook").mkdir()
    (tmp_path / "hook" / "sitecustomize.py").write_text(NO_LIBUSB)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path / "hook"), os.environ.get("PYTHONPATH")])),
    }
    check = subprocess.run([sys.executable, "-c", "import open3d"], env=env, capture_output=True, text=True)
    assert check.returncode == 1 and "libusb-1.0.so.0" in check.stderr  # the hook works
    helped = dynfilter("--help", env=env)
    assert helped.returncode == 0 and "Commands:" in helped.stdout, helped.stderr
    listed = dynfilter("plugins", env=env)
    assert listed.returncode == 0, listed.stderr
    for name in ("kitti", "simulated-corridor", "open3d", "rgbd-cluster-nn", "simple-icp"):
        assert name in listed.stdout
    # A pipeline that needs no Open3D runs (its map is written by dynfilter's own PLY writer) ...
    run = dynfilter(
        "run", kitti_config(kitti, tmp_path / "pipeline.toml"), "--output", tmp_path / "run", "--no-progress", env=env
    )
    assert run.returncode == 0 and (tmp_path / "run" / "map.ply").is_file(), run.stderr
    # ... and one that does (an Open3D backend) says what to install.
    needs_open3d = kitti_config(kitti, tmp_path / "open3d.toml", backend={"name": "open3d"})
    run = dynfilter("run", needs_open3d, "--output", tmp_path / "run-open3d", "--no-progress", env=env)
    assert_user_error(run, "Open3D could not be loaded", "libusb-1.0.so.0", "apt-get install libusb-1.0-0")
