"""LiDAR verification of detections (removal/person_verification.py) on raycast frames and point sets."""

from __future__ import annotations

import re

import numpy as np
import pytest
from removal_scenes import SceneSpec, make_frame, registry_factory, scores, truth_detections

from dynfilter.config import validate_config
from dynfilter.errors import ConfigError
from dynfilter.pipeline import RemovalStage
from dynfilter.removal.class_sizes import ObjectSize
from dynfilter.removal.person_verification import (
    ObjectCluster,
    PersonVerifier,
    VerifyParams,
    object_cluster,
    shape_problem,
)
from dynfilter.types import Detection, Rejection, RemovalResult

PERSON = ObjectSize(0.8, 0.8, 2.0)


def _frustum():
    return registry_factory("removal", "frustum")


def test_a_person_is_verified_and_a_box_on_the_wall_is_rejected_with_the_reason():
    frame = make_frame(SceneSpec(people=[(3.0, 0.0)], wall_x=6.0), with_depth=False)
    person = truth_detections(frame)
    # A false "person" on the 3 m tall wall, left of the real one (what YOLO did to a truck's side).
    wall = Detection("front", "person", 0.6, (60.0, 150.0, 140.0, 330.0))
    detections = person + [wall]
    strategy = _frustum()
    plain = strategy.remove(frame, detections)
    assert len(plain.per_detection[1]) > 20  # the strategy alone takes the wall's points
    stage = RemovalStage(strategy, verifier=PersonVerifier(sizes=strategy.sizes))
    result = stage.remove(frame, detections)
    assert [r.index for r in result.rejected] == [1]
    rejection = result.rejected[0]
    assert isinstance(rejection, Rejection) and rejection.detection is wall
    assert "taller than 2.40" in rejection.reason and rejection.points == len(plain.per_detection[1])
    ids = frame.ground_truth.point_instance_ids
    assert (ids[result.removed] != 0).all()  # nothing of the wall is removed
    recall, _ = scores(frame, result.removed)
    recall_plain, _ = scores(frame, np.setdiff1d(plain.removed, plain.per_detection[1]))
    assert recall == pytest.approx(recall_plain)  # the person loses nothing


def test_detections_that_matched_no_lidar_point_pass_the_verification_empty():
    """Every box over empty space (random scans, images of elsewhere): the verification raised
    "zero-size array to reduction operation minimum", exit 1."""
    frame = make_frame(SceneSpec(people=[(3.0, 0.0)], wall_x=6.0), with_depth=False)
    detections = [Detection("front", "person", 0.9, (0.0, 0.0, 8.0, 8.0))]  # a corner of the sky
    empty = RemovalResult(np.empty(0, np.int64), {0: np.empty(0, np.int64)})
    result = PersonVerifier(sizes=_frustum().sizes).apply(frame, detections, empty)
    assert len(result.removed) == 0 and len(result.per_detection[0]) == 0


def test_two_people_side_by_side_are_split_and_both_verified():
    frame = make_frame(SceneSpec(people=[(3.0, -0.35), (3.0, 0.35)], wall_x=6.0), with_depth=False)
    detections = truth_detections(frame)
    strategy = _frustum()
    result = RemovalStage(strategy, verifier=PersonVerifier(sizes=strategy.sizes)).remove(frame, detections)
    assert result.rejected == []
    recall, kept = scores(frame, result.removed)
    assert recall >= 0.9 and kept >= 0.995


def test_object_cluster_measures_a_person_cylinder_on_a_sloping_floor():
    rng = np.random.default_rng(3)
    floor_xy = rng.uniform(-3.0, 3.0, (4000, 2))
    floor = np.column_stack([floor_xy + [20.0, 0.0], 0.05 * floor_xy[:, 0] - 1.7])
    angle = rng.uniform(0, 2 * np.pi, 600)
    height = rng.uniform(0.0, 1.75, 600)
    person = np.column_stack([20.0 + 0.2 * np.cos(angle), 0.2 * np.sin(angle), -1.7 + height])
    points = np.vstack([floor, person]).astype(np.float32)
    seeds = np.arange(len(floor), len(points))[height > 0.8]  # the camera saw the upper body only
    cluster = object_cluster(points, seeds, PERSON, VerifyParams())
    assert cluster.floor == pytest.approx(-1.7, abs=0.1)
    assert cluster.top == pytest.approx(1.75, abs=0.12)
    assert 0.3 <= cluster.footprint <= 0.5 and cluster.spread < 0.25
    assert shape_problem(cluster, PERSON, VerifyParams()) is None
    # The whole person above the ground band is in the cluster, not only the seeds.
    assert len(cluster.indices) >= 0.85 * len(person)


def _cluster(top=1.7, footprint=0.5, spread=0.2, thickness=0.05):
    return ObjectCluster(np.arange(10), 0.0, np.zeros(2), top, footprint, spread, np.arange(10), thickness)


@pytest.mark.parametrize(
    "cluster, kind",
    [
        (_cluster(top=3.5), "tall"),
        (_cluster(top=0.3), "low"),
        (_cluster(footprint=2.5), "wide"),
        (_cluster(spread=0.8), "spread"),
        (_cluster(footprint=1.2, thickness=0.2), "thick"),
        (None, "empty"),
    ],
)
def test_each_shape_problem_is_named(cluster, kind):
    street = VerifyParams(thickness_tolerance=0.3)  # the street profile's: the thickness test is off by default
    assert shape_problem(cluster, PERSON, street)[0] == kind
    assert shape_problem(_cluster(), PERSON, street) is None
    assert shape_problem(_cluster(thickness=0.2), PERSON, street) is None  # one person seen all round
    assert shape_problem(_cluster(footprint=1.2, thickness=0.2), PERSON, VerifyParams()) is None


def test_verify_table_is_on_by_default_and_can_be_switched_off():
    config = validate_config({"sensor": {"name": "simulated-corridor"}, "removal": {"name": "frustum"}})
    assert config.stages["removal"].subtables["verify"]["enabled"] is True
    assert RemovalStage.from_config(config).verifier is not None
    off = validate_config(
        {"sensor": {"name": "simulated-corridor"}, "removal": {"name": "frustum", "verify": {"enabled": False}}}
    )
    assert RemovalStage.from_config(off).verifier is None
    with pytest.raises(ConfigError, match="footprint_tolerance"):
        validate_config(
            {
                "sensor": {"name": "simulated-corridor"},
                "removal": {"name": "frustum", "verify": {"footprint_tolerance": 0.1}},
            }
        )


def test_a_detection_without_points_comes_first_and_nothing_breaks():
    frame = make_frame(SceneSpec(people=[(3.0, 0.0)], wall_x=6.0), with_depth=False)
    sky = Detection("front", "person", 0.9, (0.0, 0.0, 20.0, 10.0))  # above everything: no LiDAR points
    detections = [sky] + truth_detections(frame)
    strategy = _frustum()
    result = RemovalStage(strategy, verifier=PersonVerifier(sizes=strategy.sizes)).remove(frame, detections)
    assert len(result.per_detection[0]) == 0 and result.rejected == []
    recall, _ = scores(frame, result.removed)
    assert recall >= 0.9


def test_the_corner_of_a_car_seen_through_the_box_of_a_hidden_person_is_too_thick():
    """A person hidden behind a parked car (Argoverse frames 1-2): the box's LiDAR points are the car's
    rear corner -- person-sized in height, footprint and spread, but an L, not the thin arc of one side
    of a person (0.13-0.18 m across against 0.04-0.08 m for the people there)."""
    rng = np.random.default_rng(4)
    floor_xy = rng.uniform(-3.0, 3.0, (3000, 2))
    floor = np.column_stack([floor_xy + [20.0, 0.0], np.full(len(floor_xy), -0.45)])
    rear = np.column_stack([np.full(250, 20.0), rng.uniform(-0.5, 0.5, 250), rng.uniform(-0.2, 1.2, 250)])
    side = np.column_stack([rng.uniform(20.0, 20.5, 250), np.full(250, 0.5), rng.uniform(-0.2, 1.2, 250)])
    car = np.vstack([rear, side])
    points = np.vstack([floor, car]).astype(np.float32)
    seeds = np.arange(len(floor), len(points))[(np.abs(car[:, 1]) < 0.2) & (car[:, 2] > 0.3)]
    street = VerifyParams(thickness_tolerance=0.3)  # the street profile's (off by default)
    cluster = object_cluster(points, seeds, PERSON, street)
    assert cluster.thickness > 0.12
    assert shape_problem(cluster, PERSON, street)[0] == "thick"
    assert shape_problem(cluster, PERSON, VerifyParams()) is None
    # Three people side by side, one side of each seen (arcs of 0.2 m radius): as wide, but a thin row.
    angle = rng.uniform(-np.pi / 2, np.pi / 2, 600)
    centre = np.repeat([-0.45, 0.0, 0.45], 200)
    people = np.column_stack([20.0 - 0.2 * np.cos(angle), centre + 0.2 * np.sin(angle), rng.uniform(-0.4, 1.3, 600)])
    points = np.vstack([floor, people]).astype(np.float32)
    seeds = np.arange(len(floor), len(points))[np.abs(people[:, 1]) < 0.2]
    cluster = object_cluster(points, seeds, PERSON, street)
    assert cluster.footprint > 0.8 and cluster.thickness < 0.12
    assert shape_problem(cluster, PERSON, street) is None


@pytest.mark.parametrize(
    "verify, message",
    [
        ({"class_sizes": ["person=axb"]}, r"\[removal.verify\] class_sizes: size 'axb' is not WIDTHxLENGTHxHEIGHT"),
        ({"default_size": "garbage"}, r"\[removal.verify\] default_size: size 'garbage'"),
        ({"class_sizes": ["person=0.7x0.7x1.9"]}, r"\[removal.verify\] class_sizes: not used: removal 'frustum'"),
        (
            {"default_size": "2x2x2"},
            r"\[removal.verify\] default_size: not used: .* set \[removal\] default_size instead",
        ),
    ],
)
def test_verify_size_priors_are_checked_and_never_silently_ignored(verify, message):
    """With a strategy that has size priors (all built-in ones) the verification uses those: its own
    table's were parsed by nobody, so garbage or a changed value did nothing without a word."""
    from dynfilter.config import validate_config
    from dynfilter.errors import ConfigError
    from dynfilter.removal.stage import RemovalStage

    with pytest.raises(ConfigError, match=r"^pipeline.toml: " + message):  # at validation: before a batch starts
        validate_config(
            {"sensor": {"name": "simulated-corridor"}, "removal": {"name": "frustum", "verify": verify}},
            source="pipeline.toml",
        )
    defaults = {"class_sizes": ["person=0.8x0.8x2.0", "cart=1.2x0.8x1.2"], "default_size": "1.0x1.0x2.0"}
    stage = RemovalStage.from_config(
        validate_config({"sensor": {"name": "simulated-corridor"}, "removal": {"name": "frustum", "verify": defaults}})
    )
    assert stage.verifier.sizes is stage.strategy.sizes


@pytest.mark.parametrize(
    "override, message",
    [
        ('removal.class_sizes=["person=bad"]', r"\[removal\] class_sizes: size 'bad' is not WIDTHxLENGTHxHEIGHT"),
        ('removal.class_sizes=["nothing"]', r"\[removal\] class_sizes: entry 'nothing' is not CLASS="),
        ('removal.default_size="1x2"', r"\[removal\] default_size: size '1x2'"),
        # NaN passed "min(values) <= 0" and removed nothing; inf divided by zero
        ('removal.class_sizes=["person=nanxnanxnan"]', r"\[removal\] class_sizes: size 'nanxnanxnan' .* finite"),
        ('removal.default_size="infx1x1"', r"\[removal\] default_size: size 'infx1x1' .* finite"),
    ],
)
def test_strategy_size_priors_are_checked_at_validation_naming_their_origin(tmp_path, override, message):
    """The strategy's sizes were parsed only when it was built: the error named neither the file nor the
    ``--set`` that gave the value, and came after the run had been set up."""
    from dynfilter.config import load_config
    from dynfilter.errors import ConfigError

    config = tmp_path / "pipeline.toml"
    config.write_text('[sensor]\nname = "simulated-corridor"\n[removal]\nname = "rgbd-cluster-nn"\n')
    with pytest.raises(ConfigError, match=r"^--set " + re.escape(override) + ": " + message):
        load_config(config, [override])
    key, value = override.removeprefix("removal.").split("=", 1)
    config.write_text(f'[sensor]\nname = "simulated-corridor"\n[removal]\nname = "rgbd-cluster-nn"\n{key} = {value}\n')
    with pytest.raises(ConfigError, match=r"^" + re.escape(str(config)) + ": " + message):
        load_config(config)
