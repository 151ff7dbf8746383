"""The LiDAR verification (``PersonVerifier.apply``) keeps and rejects exactly what the per-detection code did.

The reference (tests/data/verification_reference.npz, written by tests/data/make_verification_reference.py
from the per-detection verification before it was batched per frame) holds every frame's removed indices,
every detection's kept indices and every rejection (detection, points, reason): the 8-person scene with
0..8 boxes, 30 frames of the simulated ``walkers`` run and the 3 Argoverse frames (shared data), each with
the default options, ``thickness_tolerance = 0.3`` and ``whole_object = true``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "data"))

from make_verification_reference import KEYS, SCENES, all_outputs, unpack  # noqa: E402

REFERENCE = Path(__file__).resolve().parent / "data" / "verification_reference.npz"


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as data:
        return unpack({key: data[key] for key in data.files})


def test_the_reference_holds_removals_and_rejections(reference):
    assert len(reference["eight_people_8"]["removed"]) > 3000
    assert len(reference["walkers"]["rejected"]) > 0  # some detections fail their shape test
    assert len(reference["walkers@whole"]["removed"]) > len(reference["walkers"]["removed"])  # grown whole


@pytest.mark.parametrize("name", SCENES)
def test_same_points_kept_and_same_rejections_as_per_detection_code(reference, name):
    outputs = all_outputs((name,))
    if not outputs:
        pytest.skip(f"{name}: data missing (DYNFILTER_SHARED)")
    for case, case_outputs in outputs.items():
        expected = reference[case]
        for key in KEYS:
            np.testing.assert_array_equal(case_outputs[key], expected[key], err_msg=f"{case}: {key}")
