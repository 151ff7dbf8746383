"""The simulated corridor sensor: determinism, sensor models, ground truth, odometry, static map."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dynfilter.geometry import invert, transform_points
from dynfilter.plugins import load_registry
from dynfilter.projection import depth_to_points, in_view_mask, project_points
from dynfilter.types import STATIC_ID


def make_sensor(**options):
    entry = load_registry().get("sensor", "simulated-corridor")
    defaults = {option.name: option.default for option in entry.provider.options}
    return entry.provider.create({**defaults, **options})


@pytest.fixture(scope="module")
def experiment_1():
    sensor = make_sensor(preset="experiment-1")
    return sensor, list(sensor.frames())


@pytest.fixture(scope="module")
def experiment_2():
    sensor = make_sensor(preset="experiment-2")
    return sensor, list(sensor.frames())


def world_of(sensor, frame_time):
    """T_world_lidar of the simulator at a time (for checks against the actors' meshes)."""
    return sensor._world_lidar(frame_time)


def actor_bounds(sensor, instance, time, margin):
    vertices = next(a for a in sensor.actors if a.instance_id == instance).mesh_at(time)[0]
    return vertices.min(axis=0) - margin, vertices.max(axis=0) + margin


def test_options_are_declared_with_help():
    entry = load_registry().get("sensor", "simulated-corridor")
    names = {option.name for option in entry.provider.options}
    assert {
        "preset",
        "frames",
        "cameras",
        "camera_time_offset_ms",
        "carts",
        "seed",
        "lidar_noise_m",
        "depth_noise",
        "odometry_drift",
        "render_images",
    } <= names
    assert all(option.help for option in entry.provider.options)
    assert set(entry.provider.option("preset").choices) == {
        "experiment-1",
        "experiment-2",
        "continuous",
        "walkers",
        "l-corridor",
        "long",
    }


def test_lengths_of_presets():
    assert len(make_sensor(preset="experiment-1")) == 7
    assert len(make_sensor(preset="experiment-2")) == 7
    assert len(make_sensor(preset="walkers")) >= 300
    assert len(make_sensor(preset="long")) >= 600
    assert len(make_sensor(preset="long", frames=10000)) == 10000
    assert len(make_sensor(preset="continuous", frames=5)) == 5


def test_frames_shapes_and_dtypes(experiment_1):
    sensor, frames = experiment_1
    assert [f.index for f in frames] == list(range(7))
    assert np.all(np.diff([f.timestamp for f in frames]) > 10.0)  # one frame per stop
    for frame in frames:
        n = len(frame.points)
        assert frame.points.dtype == np.float32 and frame.points.shape == (n, 3) and n > 20000
        assert frame.intensity.dtype == np.float32 and frame.intensity.shape == (n,)
        assert frame.ring.dtype == np.uint16 and frame.ring.shape == (n,)
        assert frame.point_times.shape == (n,) and np.all(np.abs(frame.point_times) <= 0.05)
        assert frame.odometry.shape == (4, 4) and frame.odometry.dtype == np.float64
        truth = frame.ground_truth
        assert truth.pose.shape == (4, 4) and truth.point_instance_ids.dtype == np.int32
        assert truth.point_instance_ids.shape == (n,)
        assert truth.instance_classes == {1: "person", 2: "person", 3: "person", 4: "person"}
        (view,) = frame.cameras
        assert view.name == "front"
        assert view.image.shape == (480, 640, 3) and view.image.dtype == np.uint8
        assert view.depth.shape == (480, 640) and view.depth.dtype == np.float32
        assert view.gt_instance_ids.shape == (480, 640) and view.gt_instance_ids.dtype == np.int32
        valid = view.depth > 0
        assert np.all((view.depth[valid] > 0.2) & (view.depth[valid] < 9.5))
        assert view.image.std() > 20  # textured and shaded, not flat
    np.testing.assert_allclose(frames[0].ground_truth.pose, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(frames[0].odometry, np.eye(4), atol=1e-12)


def test_same_options_give_identical_frames():
    a = make_sensor(preset="experiment-2", frames=2)
    b = make_sensor(preset="experiment-2", frames=2)
    for fa, fb in zip(a.frames(), b.frames()):
        np.testing.assert_array_equal(fa.points, fb.points)
        np.testing.assert_array_equal(fa.intensity, fb.intensity)
        np.testing.assert_array_equal(fa.odometry, fb.odometry)
        np.testing.assert_array_equal(fa.cameras[0].image, fb.cameras[0].image)
        np.testing.assert_array_equal(fa.cameras[0].depth, fb.cameras[0].depth)
        np.testing.assert_array_equal(fa.ground_truth.point_instance_ids, fb.ground_truth.point_instance_ids)
    other = next(make_sensor(preset="experiment-2", frames=1, seed=1).frames())
    first = next(a.frames())
    assert not np.array_equal(other.points, first.points)


def test_a_single_frame_equals_the_same_frame_of_the_sequence(experiment_1):
    sensor, frames = experiment_1
    alone = sensor.read(5)
    np.testing.assert_array_equal(alone.points, frames[5].points)
    np.testing.assert_array_equal(alone.odometry, frames[5].odometry)
    np.testing.assert_array_equal(alone.cameras[0].image, frames[5].cameras[0].image)


def test_vlp16_ring_geometry(experiment_1):
    _, frames = experiment_1
    frame = frames[0]
    elevation = np.degrees(np.arctan2(frame.points[:, 2], np.linalg.norm(frame.points[:, :2], axis=1)))
    assert set(np.unique(frame.ring)) == set(range(16))
    for ring in range(16):
        measured = np.median(elevation[frame.ring == ring])
        assert abs(measured - (-15.0 + 2.0 * ring)) < 0.1
    azimuth = np.degrees(np.arctan2(frame.points[:, 1], frame.points[:, 0]))
    steps = np.unique(np.round(np.mod(azimuth[frame.ring == 8], 360.0) / 0.2).astype(int))
    assert len(steps) > 1700  # 1800 columns of 0.2 degrees, nearly all with a return indoors
    ranges = np.linalg.norm(frame.points, axis=1)
    assert ranges.max() <= 100.0 and ranges.min() >= 0.3
    # Range noise of ~1.5 cm: points on the floor (z ~ -0.95) scatter by about that much.
    floor = (frame.ring <= 3) & (np.abs(frame.points[:, 2] + 0.95) < 0.1)
    assert 0.005 < np.std(frame.points[floor, 2]) < 0.03


def test_lidar_person_points_lie_on_the_people(experiment_1):
    sensor, frames = experiment_1
    counts = []
    for frame in frames:
        ids = frame.ground_truth.point_instance_ids
        world = transform_points(world_of(sensor, frame.timestamp), frame.points)
        for instance in np.unique(ids[ids != STATIC_ID]):
            lo, hi = actor_bounds(sensor, instance, frame.timestamp, margin=0.08)
            inside = np.all((world[ids == instance] >= lo) & (world[ids == instance] <= hi), axis=1)
            assert inside.all()
        # And no static point lies inside a person's body volume (the people are really hit).
        for actor in sensor.actors:
            lo, hi = actor_bounds(sensor, actor.instance_id, frame.timestamp, margin=-0.03)
            static_inside = np.all((world[ids == STATIC_ID] > lo) & (world[ids == STATIC_ID] < hi), axis=1)
            assert static_inside.sum() <= 2
        counts.append(int(np.sum(ids != STATIC_ID)))
    assert min(counts) > 50 and np.mean(counts) > 300


def test_depth_person_pixels_lie_on_the_people(experiment_1):
    sensor, frames = experiment_1
    seen = 0
    for frame in frames:
        view = frame.cameras[0]
        T_world_camera = world_of(sensor, view.timestamp) @ invert(view.T_camera_lidar)
        for instance in np.unique(view.gt_instance_ids[view.gt_instance_ids != STATIC_ID]):
            points, _ = depth_to_points(view.depth, view.intrinsics, view.gt_instance_ids == instance)
            if len(points) == 0:
                continue
            world = transform_points(T_world_camera, points)
            lo, hi = actor_bounds(sensor, instance, view.timestamp, margin=0.10)
            inside = np.all((world >= lo) & (world <= hi), axis=1)
            assert inside.mean() > 0.99
            seen += 1
    assert seen >= 8  # several people in view over the run


def test_lidar_and_camera_agree_on_people(experiment_1):
    """LiDAR person points project onto the person's pixels in the camera (a consistent extrinsic)."""
    _, frames = experiment_1
    agree = total = 0
    for frame in frames:
        view = frame.cameras[0]
        ids = frame.ground_truth.point_instance_ids
        projection = project_points(frame.points, view.T_camera_lidar, view.intrinsics)
        person = (ids != STATIC_ID) & projection.in_image
        pixels = projection.pixels[person]
        agree += int(np.sum(view.gt_instance_ids[pixels[:, 1], pixels[:, 0]] == ids[person]))
        total += int(person.sum())
    assert total > 500 and agree / total > 0.9


def test_static_map_is_close_to_static_lidar_points(experiment_1):
    sensor, frames = experiment_1
    static_map = sensor.static_map()
    assert static_map.dtype == np.float32 and static_map.shape[1] == 3 and len(static_map) > 100000
    assert sensor.static_map() is static_map  # cached
    tree = cKDTree(static_map)
    for frame in frames[::3]:
        static = frame.ground_truth.point_instance_ids == STATIC_ID
        in_map = transform_points(frame.ground_truth.pose, frame.points[static])
        distance, _ = tree.query(in_map)
        assert distance.mean() < 0.03
        assert np.percentile(distance, 99) < 0.08


def test_odometry_drifts_but_stays_close(experiment_1):
    _, frames = experiment_1
    errors = [np.linalg.norm(f.odometry[:3, 3] - f.ground_truth.pose[:3, 3]) for f in frames]
    travelled = np.linalg.norm(frames[-1].ground_truth.pose[:3, 3])
    assert 20.0 < travelled < 35.0
    assert errors[-1] > 0.05  # it drifts
    assert errors[-1] < 0.1 * travelled  # but stays close
    assert np.all(np.diff(errors) > -0.05)  # and grows with distance
    perfect = make_sensor(preset="experiment-1", odometry_drift=0.0, frames=3)
    for frame in perfect.frames():
        np.testing.assert_allclose(frame.odometry, frame.ground_truth.pose, atol=1e-6)


def test_experiment_2_has_a_walker_in_view(experiment_2):
    sensor, frames = experiment_2
    walker = next(a for a in sensor.actors if a.path is not None)
    visible = [np.sum(f.cameras[0].gt_instance_ids == walker.instance_id) for f in frames]
    assert sum(v > 500 for v in visible) >= 6
    positions = [walker.placement(f.timestamp)[0][0] for f in frames]
    assert np.all(np.diff(positions) > 1.0)  # it walks along the corridor


def test_rig_of_four_cameras_covers_360_degrees():
    sensor = make_sensor(preset="walkers", frames=1, cameras=4, image_width=160, image_height=120)
    frame = next(sensor.frames())
    assert [v.name for v in frame.cameras] == ["front", "left", "back", "right"]
    covered = in_view_mask(frame.points, frame.cameras)
    assert covered.mean() > 0.99
    # Each camera looks its own way: its optical axis in the LiDAR frame.
    expected = {"front": (1, 0), "left": (0, 1), "back": (-1, 0), "right": (0, -1)}
    for view in frame.cameras:
        axis = invert(view.T_camera_lidar)[:3, 2]
        assert np.dot(axis[:2], expected[view.name]) > 0.99


def test_camera_time_offset_renders_the_walker_at_the_camera_time():
    offset_ms = 500.0
    sensor = make_sensor(preset="walkers", frames=60, camera_time_offset_ms=offset_ms)
    walker = sensor.actors[3]  # overtakes the robot, then walks ahead in view
    frame = sensor.read(55)
    view = frame.cameras[0]
    assert view.timestamp == pytest.approx(frame.timestamp - offset_ms / 1000.0)
    pixels = view.gt_instance_ids == walker.instance_id
    assert pixels.sum() > 300
    points, _ = depth_to_points(view.depth, view.intrinsics, pixels)
    world = transform_points(world_of(sensor, view.timestamp) @ invert(view.T_camera_lidar), points)
    centre = np.median(world[:, :2], axis=0)
    at_camera_time = walker.placement(view.timestamp)[0]
    at_lidar_time = walker.placement(frame.timestamp)[0]
    assert np.linalg.norm(centre - at_camera_time) < 0.25
    assert np.linalg.norm(centre - at_lidar_time) > 0.4


def test_walkers_puts_people_outside_the_front_view():
    sensor = make_sensor(preset="walkers", frames=300, image_width=64, image_height=48, camera_fov_deg=70.0)
    # Intrinsics scale with the image: the field of view stays 70 degrees.
    person = in_view = 0
    for index in range(0, len(sensor), 10):
        frame = sensor.read(index)
        ids = frame.ground_truth.point_instance_ids
        mask = ids != STATIC_ID
        person += int(mask.sum())
        in_view += int(in_view_mask(frame.points[mask], frame.cameras).sum())
    assert person > 5000
    assert in_view / person < 0.4


def test_carts_are_dynamic_objects_of_their_own_class():
    sensor = make_sensor(preset="experiment-1", frames=2, carts=2)
    assert sorted(sensor.instance_classes.values()).count("cart") == 2
    frame = next(sensor.frames())
    ids = frame.ground_truth.point_instance_ids
    carts = [i for i, c in frame.ground_truth.instance_classes.items() if c == "cart"]
    assert np.isin(ids, carts).sum() > 20


def test_empty_corridor_has_no_dynamic_ground_truth():
    sensor = make_sensor(preset="experiment-1", frames=2, people=False)
    for frame in sensor.frames():
        assert frame.ground_truth.instance_classes == {}
        assert np.all(frame.ground_truth.point_instance_ids == STATIC_ID)
        assert np.all(frame.cameras[0].gt_instance_ids == STATIC_ID)


@pytest.mark.parametrize("preset", ["continuous", "l-corridor", "long"])
def test_other_presets_generate_frames(preset):
    sensor = make_sensor(preset=preset, frames=3, image_width=64, image_height=48)
    frames = list(sensor.frames())
    assert all(f.cameras[0].image.shape == (48, 64, 3) for f in frames)
    assert len(frames) == 3 and all(len(f.points) > 10000 for f in frames)
    assert np.allclose(np.diff([f.timestamp for f in frames]), 0.1)


def test_l_corridor_turns_the_robot_by_90_degrees():
    sensor = make_sensor(preset="l-corridor")
    end = sensor.pose_at(sensor.preset.frame_time(len(sensor) - 1))
    yaw = np.degrees(np.arctan2(end[1, 0], end[0, 0]))
    assert abs(yaw - 90.0) < 1.0


def test_long_runs_far_beyond_its_schedule():
    sensor = make_sensor(preset="long", frames=10000, render_images=False)
    frame = sensor.read(9999)
    assert frame.index == 9999 and len(frame.points) > 10000 and frame.cameras == []
    assert frame.timestamp == pytest.approx(sensor.preset.frame_time(9999))


def test_bad_options_are_user_errors():
    from dynfilter.errors import UserError

    with pytest.raises(UserError):
        make_sensor(preset="experiment-1", frames=8)
    with pytest.raises(UserError):
        make_sensor(preset="nowhere")
