"""Config validation: every error names the file, the table, the key and what is allowed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dynfilter.config import apply_overrides, load_config, parse_override, validate_config
from dynfilter.errors import ConfigError


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "pipeline.toml"
    path.write_text(text)
    return path


def config_error(path: Path) -> str:
    """The message of the ConfigError that loading ``path`` must raise."""
    with pytest.raises(ConfigError) as error:
        load_config(path)
    return str(error.value)


BASE = '[sensor]\nname = "simulated-corridor"\n'


def test_defaults_fill_every_table(tmp_path):
    config = load_config(write(tmp_path, BASE))
    resolved = config.resolved()
    assert resolved["sensor"]["name"] == "simulated-corridor"
    assert resolved["detector"]["name"] == "none"
    assert resolved["removal"]["name"] == "none"
    assert resolved["backend"]["name"] == "simple-icp"
    assert resolved["output"]["flush_every"] == 10
    assert resolved["rerun"]["enabled"] is True


def test_unknown_key_names_file_table_key_and_suggestion(tmp_path):
    path = write(tmp_path, BASE + '[backend]\nname = "simple-icp"\nvoxel_sise = 0.2\n')
    message = config_error(path)
    assert str(path) in message and "[backend] voxel_sise" in message
    assert "did you mean 'voxel_size'" in message and "allowed keys:" in message


def test_wrong_type(tmp_path):
    path = write(tmp_path, BASE + '[backend]\nname = "simple-icp"\nvoxel_size = "big"\n')
    with pytest.raises(ConfigError, match=r"\[backend\] voxel_size: expected a number, got a string \('big'\)"):
        load_config(path)


def test_an_option_check_names_the_file_table_and_key(tmp_path):
    path = write(tmp_path, BASE + '[backend]\nname = "kiss-icp"\nregistration_z_range = [1.5, -0.8]\n')
    message = config_error(path)
    assert str(path) in message and "[backend] registration_z_range: expected [low, high] with low < high" in message
    assert "got [1.5, -0.8]" in message


def test_bool_is_not_an_int(tmp_path):
    path = write(tmp_path, BASE + "[output]\nflush_every = true\n")
    with pytest.raises(ConfigError, match=r"\[output\] flush_every: expected an integer"):
        load_config(path)


def test_unknown_plugin_lists_alternatives(tmp_path):
    path = write(tmp_path, BASE + '[backend]\nname = "simple-icpp"\n')
    message = config_error(path)
    assert "[backend] name" in message and "did you mean 'simple-icp'" in message and "odometry" in message


def test_unknown_table(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown table \[detecter\] \(did you mean 'detector'\?\)"):
        load_config(write(tmp_path, BASE + '[detecter]\nname = "none"\n'))


def test_missing_sensor_name(tmp_path):
    with pytest.raises(ConfigError, match=r"\[sensor\] name: missing key"):
        load_config(write(tmp_path, '[sensor]\npreset = "experiment-1"\n'))


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.toml")


def test_invalid_toml(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[sensor\nname=1"))


def test_choices_are_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"\[output\] map_format: expected one of 'ply', 'pcd', got 'plyy'"):
        load_config(write(tmp_path, BASE + '[output]\nmap_format = "plyy"\n'))


def test_minimum_is_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"\[rerun\] map_every: expected a value >= 1"):
        load_config(write(tmp_path, BASE + "[rerun]\nmap_every = 0\n"))


def test_paths_resolve_against_the_config_folder(tmp_path):
    config = load_config(write(tmp_path, BASE + '[output]\ndir = "out/run1"\n'))
    assert config.output["dir"] == tmp_path / "out" / "run1"


@pytest.mark.parametrize("table", ['[output]\ndir = ""\n', '[sensor]\nname = "kitti"\npath = " "\n'])
def test_an_empty_path_is_refused_not_taken_as_the_config_folder(tmp_path, table):
    """``dir = ""`` wrote a run's outputs among the config's own files; ``path = ""`` read that folder."""
    with pytest.raises(ConfigError, match=r"(dir|path): expected a path \(a non-empty string\)"):
        load_config(write(tmp_path, (BASE if "output" in table else "") + table))


def test_a_config_saved_with_a_byte_order_mark_reads(tmp_path):
    """Windows editors save UTF-8 with a BOM, which TOML parsers refuse at line 1, column 1."""
    path = write(tmp_path, BASE + "[rerun]\nmap_every = 3\n")
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert load_config(path).rerun["map_every"] == 3


def test_missing_input_path_is_named(tmp_path):
    path = write(tmp_path, '[sensor]\nname = "kitti"\npath = "no/such/folder"\n')
    message = config_error(path)
    assert "[sensor] path" in message and "no/such/folder" in message


@pytest.mark.parametrize(
    "text, keys, value",
    [
        ("backend.voxel_size=0.2", ["backend", "voxel_size"], 0.2),
        ("sensor.preset=experiment-2", ["sensor", "preset"], "experiment-2"),
        ('sensor.preset="experiment-2"', ["sensor", "preset"], "experiment-2"),
        ("rerun.enabled=false", ["rerun", "enabled"], False),
        ("detector.classes=['person', 'cart']", ["detector", "classes"], ["person", "cart"]),
        ("removal.tracking.enabled=true", ["removal", "tracking", "enabled"], True),
    ],
)
def test_overrides_parse_toml_values(text, keys, value):
    assert parse_override(text) == (keys, value)


@pytest.mark.parametrize("bad", ["backend", "backend.=1", "voxel_size=0.2"])
def test_bad_override(bad):
    with pytest.raises(ConfigError, match="expected table.key=value"):
        parse_override(bad)


def test_overrides_apply_and_validate(tmp_path):
    config = load_config(write(tmp_path, BASE), ["backend.name=odometry", "output.flush_every=3"])
    assert config.stages["backend"].entry.name == "odometry"
    assert config.output["flush_every"] == 3
    raw = {"sensor": {"name": "simulated-corridor"}}
    assert apply_overrides(raw, ["sensor.frames=3"]) == {"sensor": {"name": "simulated-corridor", "frames": 3}}
    assert raw == {"sensor": {"name": "simulated-corridor"}}  # not modified


def test_dict_config_validates_like_a_file():
    with pytest.raises(ConfigError, match=r"<dict>: \[sensor\] name"):
        validate_config({"sensor": {}})


def test_build_provider_validates_options_like_a_table():
    from dynfilter.config import build_provider

    backend = build_provider("backend", "odometry", map_voxel_size=0.2)
    assert backend.register(np.zeros((10, 3), np.float32)).shape == (4, 4)
    with pytest.raises(ConfigError, match=r"\[backend\] map_voxel_sise: unknown key .*did you mean 'map_voxel_size'"):
        build_provider("backend", "odometry", map_voxel_sise=0.2)


# -- defaults that depend on other tables (config.apply_defaults) ---------------------------------


def test_naming_a_detector_without_removal_gives_the_recommended_removal():
    from dynfilter.config_tables import RECOMMENDED_REMOVAL_STAGES

    resolved = validate_config(
        {"sensor": {"name": "simulated-corridor"}, "detector": {"name": "ground-truth"}}
    ).resolved()
    assert resolved["removal"]["name"] == "rgbd-cluster-nn"
    for stage in ("tracking", "moving"):
        expected = RECOMMENDED_REMOVAL_STAGES.get(stage, {}).get("enabled", False)
        assert resolved["removal"][stage]["enabled"] is expected


@pytest.mark.parametrize("removal", [{"verify": {"confident_score": 0.6}}, {"tracking": {"enabled": False}}])
def test_a_removal_table_that_only_tunes_keeps_the_recommended_removal(removal):
    """``--set removal.verify.confident_score=0.6`` made a [removal] table without a name: the run
    took removal 'none' and removed nothing, exit 0."""
    resolved = validate_config(
        {"sensor": {"name": "simulated-corridor"}, "detector": {"name": "ground-truth"}, "removal": removal}
    ).resolved()
    assert resolved["removal"]["name"] == "rgbd-cluster-nn"
    ((table, values),) = removal.items()
    assert all(resolved["removal"][table][key] == value for key, value in values.items())
    assert resolved["removal"]["moving"]["enabled"] is True  # the recommended stages, where not tuned


def test_explicit_removal_none_stays_the_baseline_and_no_detector_removes_nothing():
    explicit = validate_config(
        {"sensor": {"name": "simulated-corridor"}, "detector": {"name": "ground-truth"}, "removal": {"name": "none"}}
    ).resolved()
    assert explicit["removal"]["name"] == "none"
    assert validate_config({"sensor": {"name": "simulated-corridor"}}).resolved()["removal"]["name"] == "none"
    explicit_stage = validate_config(
        {"sensor": {"name": "simulated-corridor"}, "detector": {"name": "ground-truth"}, "removal": {"name": "frustum"}}
    ).resolved()
    assert explicit_stage["removal"]["name"] == "frustum"


def test_detector_without_removal_removes_people_on_walkers(tmp_path):
    from dynfilter.pipeline import run_pipeline

    summary = run_pipeline(
        {
            "sensor": {"name": "simulated-corridor", "preset": "walkers", "frames": 60},
            "detector": {"name": "ground-truth"},
            "backend": {"name": "odometry"},
            "rerun": {"enabled": False},
        },
        tmp_path / "run",
    )
    assert summary["config"]["removal"]["name"] == "rgbd-cluster-nn"
    assert summary["metrics"]["removal"]["in_view"]["recall"] >= 0.95


def test_profile_sets_its_group_and_explicit_keys_win():
    yolo = {"sensor": {"name": "simulated-corridor"}, "detector": {"name": "yolo"}}
    indoor = validate_config(yolo).resolved()
    assert indoor["pipeline"]["profile"] == "indoor-robot" and indoor["detector"]["tiles"] == "none"
    street = validate_config({**yolo, "pipeline": {"profile": "street"}}).resolved()
    assert street["pipeline"]["profile"] == "street" and street["detector"]["tiles"] == "2x1"
    # A removal sub-table's keys too, beside what the config sets in it; indoors the option keeps its default.
    assert street["removal"]["verify"]["thickness_tolerance"] == 0.3
    assert indoor["removal"]["verify"]["thickness_tolerance"] == 0.0
    mixed = {**yolo, "pipeline": {"profile": "street"}, "removal": {"name": "frustum", "verify": {"ground_band": 0.2}}}
    verify = validate_config(mixed).resolved()["removal"]["verify"]
    assert verify["thickness_tolerance"] == 0.3 and verify["ground_band"] == 0.2
    mixed["removal"]["verify"]["thickness_tolerance"] = 0.5
    assert validate_config(mixed).resolved()["removal"]["verify"]["thickness_tolerance"] == 0.5
    explicit = validate_config(
        {
            "sensor": {"name": "simulated-corridor"},
            "detector": {"name": "yolo", "tiles": "3x2"},
            "pipeline": {"profile": "street"},
        }
    ).resolved()
    assert explicit["detector"]["tiles"] == "3x2"
    # A detector without the option is left alone.
    assert (
        "tiles"
        not in validate_config(
            {
                "sensor": {"name": "simulated-corridor"},
                "detector": {"name": "ground-truth"},
                "pipeline": {"profile": "street"},
            }
        ).resolved()["detector"]
    )


def test_unknown_profile_names_the_key_and_the_choices(tmp_path):
    with pytest.raises(ConfigError) as error:
        load_config(write(tmp_path, BASE + '[pipeline]\nprofile = "outdoor"\n'))
    message = str(error.value)
    assert "profile" in message and "indoor-robot" in message and "street" in message
