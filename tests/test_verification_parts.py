"""Parts of the verification's object finding that replaced a library call or an eager computation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from dynfilter.removal import verification_clusters as vc
from dynfilter.removal.class_sizes import ClassSizes
from dynfilter.removal.person_shape import thickness
from dynfilter.removal.person_verification import VerifyParams


@pytest.mark.parametrize("reach", [1, 2, 3, 5])
def test_square_dilation_is_ndimage_binary_dilation(reach):
    rng = np.random.default_rng(reach)
    for _ in range(100):
        grid = rng.random(tuple(rng.integers(1, 60, 2))) < rng.uniform(0.0, 0.3)
        structure = np.ones((2 * reach + 1, 2 * reach + 1), dtype=bool)
        np.testing.assert_array_equal(vc._square_dilation(grid, reach), ndimage.binary_dilation(grid, structure))


def test_a_clusters_thickness_is_measured_on_its_points_when_asked():
    rng = np.random.default_rng(5)
    person = np.column_stack([rng.normal(3.0, 0.12, 400), rng.normal(0.0, 0.2, 400), rng.uniform(-0.8, 0.8, 400)])
    floor = np.column_stack([rng.uniform(0.5, 5.5, 3000), rng.uniform(-2.5, 2.5, 3000), rng.normal(-0.95, 0.005, 3000)])
    points = np.concatenate([person, floor]).astype(np.float32)
    seeds = np.arange(0, 400, 2)
    params = VerifyParams()
    size = ClassSizes(list(params.class_sizes), params.default_size)["person"]
    (cluster,) = vc.object_clusters(points, [seeds], [size], params)
    assert cluster.measured_thickness is None  # not measured until asked
    xy = cluster.thickness_xy
    assert cluster.thickness == thickness(xy) > 0.05
    assert cluster.measured_thickness == cluster.thickness and cluster.thickness_xy is None
