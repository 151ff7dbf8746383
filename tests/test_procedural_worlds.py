"""The held-out procedural worlds (sensor ``simulated-world``): variety, free space, people, determinism, glass."""

from __future__ import annotations

import numpy as np
import pytest

from dynfilter.config import validate_config
from dynfilter.pipeline import run_pipeline
from dynfilter.plugins import load_registry
from dynfilter_sensors.simulator.glass import GlassVlp16, crosses_panes
from dynfilter_sensors.simulator.people import snapshot
from dynfilter_sensors.simulator.procedural import KINDS, procedural_preset
from dynfilter_sensors.simulator.raycast import DynamicScene

SEEDS = range(12)


def make_world(**options):
    entry = load_registry().get("sensor", "simulated-world")
    defaults = {option.name: option.default for option in entry.provider.options}
    return entry.provider.create({**defaults, **options})


@pytest.fixture(scope="module")
def presets():
    return {seed: procedural_preset(seed) for seed in SEEDS}


def _ring(xy, radius, heights):
    angles = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    return np.array([[xy[0] + radius * np.cos(a), xy[1] + radius * np.sin(a), z] for a in angles for z in heights])


def test_the_sensor_has_no_preset_and_declares_its_options():
    entry = load_registry().get("sensor", "simulated-world")
    names = {option.name for option in entry.provider.options}
    assert "preset" not in names and {"seed", "frames", "cameras", "render_images"} <= names
    assert all(option.help for option in entry.provider.options)


def test_every_layout_kind_appears_and_seeds_give_different_layouts(presets):
    assert {preset.spec.kind for preset in presets.values()} == set(KINDS)
    layouts = [repr(preset.layout().walls) + repr(preset.extra_solids) for preset in presets.values()]
    assert len(set(layouts)) == len(layouts)
    widths = [preset.spec.width_m for preset in presets.values()]
    speeds = [preset.spec.speed_mps for preset in presets.values()]
    assert max(widths) - min(widths) > 1.5 and max(speeds) - min(speeds) > 0.3
    assert sum(preset.spec.glass_panes > 0 for preset in presets.values()) >= 3
    assert sum(preset.spec.featureless_m >= 8.0 for preset in presets.values()) >= 6


def test_a_seed_gives_the_same_world_and_the_same_frames():
    assert procedural_preset(5).spec == procedural_preset(5).spec
    assert repr(procedural_preset(5).layout().walls) == repr(procedural_preset(5).layout().walls)
    first = list(make_world(seed=5, frames=3, render_images=False).frames())
    second = list(make_world(seed=5, frames=3, render_images=False).frames())
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.odometry, b.odometry)
    other = list(make_world(seed=9, frames=1, render_images=False).frames())
    assert len(other[0].points) != len(first[0].points) or not np.array_equal(other[0].points, first[0].points)


def test_robot_and_people_stay_in_free_space(presets):
    for seed, preset in presets.items():
        scene = preset.scene()
        times = np.arange(0.0, preset.robot.duration, 0.1)
        poses = preset.robot.pose(times)
        for x, y, _ in poses[::5]:
            body = _ring((x, y), 0.3, (0.2, 0.95, 1.5))
            assert np.all(scene.is_free(body)), f"seed {seed}: the robot leaves free space at ({x:.2f}, {y:.2f})"
        for person in preset.people:
            if person.path is None:
                assert np.all(scene.is_free(_ring(person.pose[:2], 0.25, (0.3, 1.0, 1.6)))), f"seed {seed}"
            else:
                for time in np.arange(0.0, preset.robot.duration, 1.0):
                    xy = person.path.state(time).xy
                    assert np.all(scene.is_free(_ring(xy, 0.2, (0.3, 1.0)))), (
                        f"seed {seed}: a walker leaves free space at {xy} (t = {time})"
                    )


def test_people_counts_and_lengths(presets):
    for seed, preset in presets.items():
        walkers = sum(person.path is not None for person in preset.people)
        standers = sum(person.path is None for person in preset.people)
        assert walkers >= 2 and standers >= 3, f"seed {seed}: {walkers} walkers, {standers} standers"
        assert preset.default_frames >= 350, f"seed {seed}: {preset.default_frames} frames"


def test_people_are_seen_and_labelled():
    sensor = make_world(seed=2, frames=40)
    dynamic_points = visible_pixels = 0
    for frame in list(sensor.frames())[::8]:
        ids = frame.ground_truth.point_instance_ids
        dynamic_points += int((ids > 0).sum())
        visible_pixels += int((frame.cameras[0].gt_instance_ids > 0).sum())
        assert set(np.unique(ids)) <= {0} | set(frame.ground_truth.instance_classes)
    assert dynamic_points > 500 and visible_pixels > 1000
    assert set(sensor.instance_classes.values()) == {"person"}


def test_glass_drops_the_returns_through_it(presets):
    seed, preset = next((s, p) for s, p in presets.items() if p.spec.glass_panes)
    scene = preset.scene()
    pane = preset.panes[0]
    # Stand the robot in front of the pane, looking at it, and count the returns through it.
    centre = np.array([0.0, 0.0])
    centre[1 - pane.normal_axis] = np.mean(pane.along)
    robot = preset.robot.pose(np.arange(0.0, preset.robot.duration, 0.1))
    nearest = robot[np.argmin(np.abs(robot[:, 1 - pane.normal_axis] - centre[1 - pane.normal_axis]))]
    column_poses = np.repeat(nearest[None], 1800, axis=0)
    empty = DynamicScene(snapshot([], 0.0))

    def through(lidar):
        scan = lidar.scan(scene, empty, column_poses, 0.95, np.random.default_rng(0))
        yaw = nearest[2]
        c, s = np.cos(yaw), np.sin(yaw)
        local = scan.points.astype(np.float64)
        ends = np.stack(
            [
                nearest[0] + c * local[:, 0] - s * local[:, 1],
                nearest[1] + s * local[:, 0] + c * local[:, 1],
                0.95 + local[:, 2],
            ],
            axis=1,
        )
        origins = np.tile([nearest[0], nearest[1], 0.95], (len(ends), 1))
        return int(crosses_panes(origins, ends, preset.panes).sum())

    clear = through(GlassVlp16(preset.panes, 0.0))
    glazed = through(GlassVlp16(preset.panes, preset.spec.glass_dropout))
    assert clear > 200, f"seed {seed}: only {clear} returns through the pane"
    assert glazed / clear == pytest.approx(1.0 - preset.spec.glass_dropout, abs=0.08)


def test_selectable_from_a_config_and_runs_through_the_pipeline(tmp_path):
    config = {
        "sensor": {"name": "simulated-world", "seed": 3, "frames": 4, "render_images": False},
        "backend": {"name": "odometry"},
        "rerun": {"enabled": False},
    }
    assert validate_config(config).stages["sensor"].entry.name == "simulated-world"
    summary = run_pipeline(config, tmp_path / "run")
    assert summary["complete"] and summary["frames"] == 4
    assert summary["metrics"]["trajectory"]["ate_rmse_m"] < 0.05
