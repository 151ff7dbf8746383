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


def _cluster_of_seeds_alone(xy, is_seed, voxel, tolerance):
    """The per-detection clustering the batched one replaced (one grid per set, as it was)."""
    from scipy import ndimage

    cells = np.floor((xy - xy.min(axis=0)) / voxel).astype(np.int64)
    grid = np.zeros(tuple(cells.max(axis=0) + 3), dtype=bool)
    grid[cells[:, 0] + 1, cells[:, 1] + 1] = True
    reach = max(1, int(round(0.5 * tolerance / voxel)))
    structure = np.ones((2 * reach + 1, 2 * reach + 1), dtype=bool)
    labels, _ = ndimage.label(ndimage.binary_dilation(grid, structure), structure=np.ones((3, 3), dtype=bool))
    labels = labels[cells[:, 0] + 1, cells[:, 1] + 1]
    return labels == int(np.argmax(np.bincount(labels[is_seed])))


@pytest.mark.parametrize("tolerance", [0.25, 0.5, 0.9])  # dilation reach 1, 2 (cut at each grid), 4
@pytest.mark.parametrize("max_cells", [None, 10])  # stacked; too large to stack: one by one
def test_one_labelling_pass_chooses_each_sets_own_cluster(monkeypatch, tolerance, max_cells):
    from dynfilter.removal import verification_clusters

    if max_cells is not None:
        monkeypatch.setattr(verification_clusters, "MAX_STACKED_CELLS", max_cells)
    rng = np.random.default_rng(3)
    sets = []
    for n, scale in [(400, 1.5), (1, 1.0), (2, 0.3), (60, 3.0), (900, 0.6), (30, 0.05)]:
        # clumps, so that sets have several clusters and seeds in more than one (ties included)
        centres = rng.uniform(-scale, scale, (4, 2))
        xy = centres[rng.integers(0, 4, n)] + rng.normal(0, 0.1 * scale, (n, 2)) + rng.uniform(-20, 20, 2)
        is_seed = rng.random(n) < 0.3
        is_seed[rng.integers(0, n)] = True
        sets.append((xy.astype(np.float32), is_seed))
    every = np.concatenate([xy for xy, _ in sets])
    chosen = verification_clusters.cluster_of_seeds(
        every[:, 0].copy(),
        every[:, 1].copy(),
        np.concatenate([s for _, s in sets]),
        np.array([len(xy) for xy, _ in sets]),
        0.1,
        tolerance,
    )
    expected = np.concatenate([_cluster_of_seeds_alone(xy, s, 0.1, tolerance) for xy, s in sets])
    np.testing.assert_array_equal(chosen, expected)


def _shape_alone(points):
    """The per-object shape the segment reductions replaced: centre, footprint, spread."""
    xy = points[:, :2].astype(np.float64)
    centre = xy.mean(axis=0)
    offset = xy - centre
    spread = float(np.sqrt(np.mean(np.einsum("ij,ij->i", offset, offset))))
    if len(xy) < 3:
        return centre, float(np.ptp(xy, axis=0).max()), spread
    _, vectors = np.linalg.eigh(offset.T @ offset)
    return centre, float(np.ptp(offset @ vectors, axis=0).max()), spread


def test_segment_shapes_are_the_per_object_numbers_bit_for_bit():
    from dynfilter.removal import verification_clusters as vc
    from dynfilter.removal.person_shape import thickness

    rng = np.random.default_rng(7)
    for _ in range(60):
        sizes = rng.integers(1, 900, size=int(rng.integers(1, 9)))
        sets = [
            (rng.normal(size=(n, 3)) * rng.uniform(0.05, 2, 3) + rng.uniform(-30, 30, 3)).astype(np.float32)
            for n in sizes
        ]
        stacked = np.concatenate(sets)
        centres, footprints, spreads, thicknesses = vc._shapes(stacked, sizes)
        seeds_centres = np.array([np.median(p[:, :2], axis=0) for p in sets], dtype=np.float32)
        radii = rng.uniform(0.3, 0.8, len(sets)).tolist()
        tops = vc._column_tops(stacked, sizes, seeds_centres, radii)
        for k, points in enumerate(sets):
            centre, footprint, spread = _shape_alone(points)
            np.testing.assert_array_equal(centres[k], centre)
            assert (footprints[k], spreads[k], thicknesses[k]) == (footprint, spread, thickness(points[:, :2]))
            offset = points[:, :2] - seeds_centres[k]
            above = np.einsum("ij,ij->i", offset, offset) <= (0.5 * radii[k]) * (0.5 * radii[k])
            assert float(tops[k]) == float(points[above, 2].max() if above.any() else points[:, 2].max())
            for limit in (0.5 * footprint, footprint, footprint + 1e-12, 2 * footprint + 0.01):
                assert vc._wider_than(points, limit) == (footprint > limit)
