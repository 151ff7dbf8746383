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


def test_grid_neighbourhoods_and_boxes_equal_a_pass_over_a_large_scan():
    """Scans of GRID_MIN_POINTS or more are searched through the per-frame x/y grid: the same indices."""
    from removal_scenes import registry_factory

    from dynfilter.removal import detection_removal as dr
    from dynfilter.types import Frame

    rng = np.random.default_rng(5)
    points = rng.uniform([-30, -30, -2], [30, 30, 3], (dr.GRID_MIN_POINTS + 90_000, 3)).astype(np.float32)
    points[:5000, :2] = np.round(points[:5000, :2])  # points on cell edges
    strategy = registry_factory("removal", "rgbd-cluster-nn")
    strategy.frame, strategy._columns, strategy._grid = Frame(0, 0.0, points, []), None, None
    x, y = points[:, 0], points[:, 1]
    for cx, cy, radius in [(0.0, 0.0, 2.0), (3.0, -1.0, 5.0), (29.5, 29.5, 2.0), (-45.0, 0.0, 2.0), (7.3, 2.2, 0.4)]:
        c = np.float32([cx, cy])
        band = np.flatnonzero(np.abs(x - c[0]) <= np.float32(radius))
        dx, dy = x[band] - c[0], y[band] - c[1]
        expected = band[dx * dx + dy * dy <= np.float32(radius * radius)]
        found = strategy.neighbourhood((cx, cy), radius)
        np.testing.assert_array_equal(found, expected)
        low, high = np.float32([cx - 1, cy - 0.5, -1]), np.float32([cx + 0.7, cy + 1, 1])
        inside = np.flatnonzero(np.all((points >= low) & (points <= high), axis=1))
        np.testing.assert_array_equal(strategy.points_in_box(low, high), inside)
    assert len(expected) > 0 and len(inside) > 0


@pytest.mark.parametrize("max_cells", [None, 10])
def test_one_labelling_pass_gives_each_set_its_own_labels(monkeypatch, max_cells):
    """Clustering and region growing label all boxes of a frame at once: the labels of each box alone."""
    from dynfilter.removal import region_growing
    from dynfilter.removal.rgbd_cluster import batched_voxel_grid_clusters, voxel_grid_clusters

    if max_cells is not None:  # sets too large to stack: labelled one by one, the same labels
        monkeypatch.setattr(region_growing, "MAX_SLAB_CELLS", max_cells)
    rng = np.random.default_rng(11)
    sets = [
        (rng.normal(size=(n, 3)).astype(np.float32) * scale, voxel)
        for n, scale, voxel in [(300, 0.5, 0.06), (40, 2.0, 0.2), (1, 1.0, 0.06), (800, 0.3, 0.03)]
    ]
    batched = batched_voxel_grid_clusters(sets, 4)
    for (points, voxel), labels in zip(sets, batched):
        alone = voxel_grid_clusters(points, voxel, 4)
        np.testing.assert_array_equal(labels, alone)
    assert sum(int(labels.max(initial=-1)) + 1 for labels in batched) > 3  # several clusters, some noise
    grids = region_growing.batched_grid_components([(p, np.array([v, v, 2 * v])) for p, v in sets])
    for (points, voxel), labels in zip(sets, grids):
        np.testing.assert_array_equal(
            labels, region_growing.grid_components(points, np.array([voxel, voxel, 2 * voxel]))
        )
