"""The default ``rgbd-cluster-nn`` removes exactly what the per-detection code removed.

The reference (tests/data/removal_reference.npz, written by tests/data/make_removal_reference.py
from the per-detection code before the removal was batched per frame) holds the removed indices of
every frame and of every detection: the 8-person scene with boxes and with masks, and 30 frames of
the simulated ``walkers`` run with ground-truth detections.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "data"))

from make_removal_reference import CASES, case, removal_outputs  # noqa: E402

REFERENCE = Path(__file__).resolve().parent / "data" / "removal_reference.npz"


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("name", CASES)
def test_same_points_removed_as_per_detection_code(reference, name):
    sequence = case(name)
    outputs = removal_outputs(sequence)
    assert len(reference[f"{name}/removed"]) > 1000  # the scenes do have people to remove
    for key in ("removed_offsets", "removed", "detection_offsets", "per_detection"):
        np.testing.assert_array_equal(outputs[key], reference[f"{name}/{key}"], err_msg=f"{name}: {key}")
