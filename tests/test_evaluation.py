"""The metrics on trajectories and maps whose errors are known by construction."""

import numpy as np
import pytest

from dynfilter.evaluation import map_errors, trajectory_errors
from dynfilter.geometry import make_transform, yaw_transform


def test_trajectory_errors_split_into_the_floor_plane_and_height():
    truth = [yaw_transform(0.5 * k, 0.1 * k, 0.05 * k) for k in range(20)]
    offset = make_transform(np.eye(3), (0.3, 0.4, 1.2))  # the same error in the map frame at every frame
    errors = trajectory_errors([offset @ pose for pose in truth], truth)
    assert errors["ate_rmse_m"] == pytest.approx(1.3)
    assert errors["ate_xy_rmse_m"] == pytest.approx(0.5)
    assert errors["ate_z_rmse_m"] == pytest.approx(1.2)
    assert errors["rpe_translation_rmse_m"] == pytest.approx(0.0, abs=1e-9)  # a constant offset moves no step


def test_trajectory_errors_need_matching_poses():
    with pytest.raises(ValueError, match="matching"):
        trajectory_errors([np.eye(4)], [np.eye(4), np.eye(4)])


def test_map_error_is_the_mean_distance_to_the_static_map():
    grid = np.stack(np.meshgrid(np.arange(0, 5, 0.01), np.arange(0, 5, 0.01), indexing="ij"), -1).reshape(-1, 2)
    static = np.column_stack([grid, np.zeros(len(grid))])  # a floor
    near = np.array([[1.0, 1.0, 0.05], [2.0, 2.0, 0.05], [3.0, 3.0, 0.05]])
    far = np.array([[4.0, 4.0, 1.05]])  # a person's point left in the map
    result = map_errors(np.vstack([near, far]), static)
    assert result["map_error_mean_m"] == pytest.approx((3 * 0.05 + 1.05) / 4)
    assert result["map_outlier_fraction"] == pytest.approx(0.25)
