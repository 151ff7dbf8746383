"""Whole-object growth of a verified detection (removal/person_extent.py)."""

from __future__ import annotations

import numpy as np

from dynfilter.removal.class_sizes import ObjectSize
from dynfilter.removal.person_extent import whole_object
from dynfilter.removal.person_verification import VerifyParams, object_cluster

PERSON = ObjectSize(0.8, 0.8, 2.0)


def _scene(seed=0):
    """A flat floor at z = -1.7, a person at (12, 0) with an arm out, and a wall 1.5 m behind."""
    rng = np.random.default_rng(seed)
    floor_xy = rng.uniform(-3.0, 3.0, (5000, 2)) + [12.0, 0.0]
    floor = np.column_stack([floor_xy, np.full(len(floor_xy), -1.7)])
    angle = rng.uniform(0, 2 * np.pi, 500)
    height = rng.uniform(0.06, 1.75, 500)
    body = np.column_stack([12.0 + 0.18 * np.cos(angle), 0.18 * np.sin(angle), -1.7 + height])
    arm = np.column_stack([np.full(40, 12.0), np.linspace(0.2, 0.5, 40), np.full(40, -0.5)])
    wall = np.column_stack([np.full(800, 13.5), rng.uniform(-2, 2, 800), rng.uniform(-1.7, 1.0, 800)])
    points = np.vstack([floor, body, arm, wall]).astype(np.float32)
    start = len(floor)
    person = np.arange(start, start + len(body) + len(arm))
    return points, person, height


def test_the_whole_person_is_taken_from_seeds_on_the_torso_alone():
    points, person, height = _scene()
    body = person[: len(height)]
    seeds = body[(height > 0.9) & (height < 1.4)]  # a box on the torso, arms and feet outside it
    cluster = object_cluster(points, seeds, PERSON, VerifyParams())
    grown = whole_object(points, seeds, cluster, PERSON, floor_clearance=0.04, ground_band=0.15)
    taken = np.isin(person, grown)
    assert taken.mean() >= 0.97  # feet (0.06 m up) and the arm beyond the box included
    assert np.isin(grown, person).all()  # neither floor nor wall
    assert len(seeds) < 0.35 * len(person)


def test_nothing_below_the_floor_clearance_is_taken():
    points, person, height = _scene(1)
    seeds = person[: len(height)][height > 1.0]
    cluster = object_cluster(points, seeds, PERSON, VerifyParams())
    grown = whole_object(points, seeds, cluster, PERSON, floor_clearance=0.2, ground_band=0.25)
    assert (points[grown, 2] > -1.7 + 0.2).all()
