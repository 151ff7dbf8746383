"""overview.png and gt.tum after a run, checked with software we did not write (evo, matplotlib)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dynfilter.outputs import METRICS_FILE, TRAJECTORY_FILE, read_trajectory
from dynfilter.overview import GT_TRAJECTORY_FILE, OVERVIEW_FILE
from dynfilter.pipeline import run_pipeline

CORRIDOR = {
    "sensor": {"name": "simulated-corridor", "preset": "experiment-2"},
    "detector": {"name": "ground-truth"},
    "removal": {"name": "rgbd-cluster-nn"},
    "backend": {"name": "simple-icp"},
    "rerun": {"enabled": False},
}


def evo_ape_rmse(folder: Path) -> float:
    """``evo_ape tum gt.tum trajectory.tum`` run in the run folder, as a user would; its RMSE."""
    evo_ape = shutil.which("evo_ape")
    assert evo_ape, "evo is not installed (pip install evo; it is in the test extra)"
    printed = subprocess.run(
        [evo_ape, "tum", GT_TRAJECTORY_FILE, TRAJECTORY_FILE],
        cwd=folder,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    ).stdout
    return float(re.search(r"^\s*rmse\s+([\d.eE+-]+)", printed, re.M).group(1))


@pytest.fixture(scope="module")
def corridor_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("corridor")
    run_pipeline(CORRIDOR, output_dir=folder, max_frames=12)
    return folder


def test_evo_ape_on_gt_tum_gives_the_ate_in_metrics(corridor_run):
    ate = json.loads((corridor_run / METRICS_FILE).read_text())["trajectory"]["ate_rmse_m"]
    assert ate > 0.001  # a real error, not two copies of one trajectory
    assert evo_ape_rmse(corridor_run) == pytest.approx(ate, rel=1e-4, abs=1e-6)


def test_gt_tum_has_the_trajectory_timestamps(corridor_run):
    times, _ = read_trajectory(corridor_run / TRAJECTORY_FILE)
    gt_times, gt_poses = read_trajectory(corridor_run / GT_TRAJECTORY_FILE)
    assert len(times) == len(gt_poses) >= 5 and np.array_equal(times, gt_times)


def test_overview_shows_map_trajectory_and_removed_points_in_colour(corridor_run):
    from matplotlib.image import imread

    image = imread(corridor_run / OVERVIEW_FILE)[..., :3]
    assert image.shape[0] > 300 and image.shape[1] > 1000
    # red-dominant pixels: removed points that are truly static, or colour per true object (tab colours)
    saturated = (image.max(axis=2) - image.min(axis=2)) > 0.3
    assert saturated.mean() > 0.001
    grey = np.abs(image - 0.6).max(axis=2) < 0.05  # the map's points
    assert grey.mean() > 0.005


def test_overview_can_be_switched_off_and_gt_tum_stays(tmp_path):
    config = {**CORRIDOR, "output": {"overview": False}}
    run_pipeline(config, output_dir=tmp_path, max_frames=3)
    assert not (tmp_path / OVERVIEW_FILE).exists()
    assert (tmp_path / GT_TRAJECTORY_FILE).is_file()


def test_no_gt_tum_without_ground_truth(tmp_path, shared_dir):
    config = {
        "sensor": {"name": "kitti", "path": str(shared_dir / "data" / "kitti_raw_traffic"), "images": False},
        "rerun": {"enabled": False},
    }
    run_pipeline(config, output_dir=tmp_path, max_frames=2)
    assert (tmp_path / OVERVIEW_FILE).is_file()
    assert not (tmp_path / GT_TRAJECTORY_FILE).exists()


@pytest.mark.parametrize(
    "map_points",
    [
        np.empty((0, 3)),
        np.array([[1.0, 2.0, 0.0]]),
        np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 0.0], [0.0, 0.0, 0.0], [3.0, 1.0, 0.0]]),
        np.array([[-1e30, 0.0, 0.0], [1e30, 5.0, 0.0]], dtype=np.float32),
        np.array([[-1e308, 0.0, 0.0], [1e308, 1.0, 0.0], [2.0, 2.0, 0.0]]),
        np.array([[1.0, 2.0, 0.0, 100.0], [2.0, 1.0, 0.0, 100.0]]),  # x y z intensity
    ],
    ids=["empty", "one point", "not finite", "far apart", "at the float64 limit", "with intensity"],
)
def test_overview_of_a_garbage_map_is_still_a_picture(tmp_path, map_points):
    """A backend's map may hold anything: the overview stays a bounded picture of what is finite."""
    from matplotlib.image import imread

    from dynfilter.overview import draw_overview

    path = tmp_path / OVERVIEW_FILE
    estimated = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0]])
    draw_overview(path, map_points, estimated, np.empty((0, 3)), np.empty((0, 3)), np.empty(0, np.int64))
    image = imread(path)
    assert 300 < image.shape[0] <= 1200 and image.shape[1] == 1200
    green = (image[..., 1] > 0.5) & (image[..., 0] < 0.3) & (image[..., 2] < 0.3)  # the estimated trajectory
    assert green.sum() > 20


@pytest.mark.parametrize(
    "arguments, message",
    [
        ({"map_points": np.zeros((10, 2))}, r"map_points: expected N x 3 points .* shape \(10, 2\)"),
        ({"estimated": np.zeros(3)}, r"estimated: expected N x 3 points .* shape \(3,\)"),
        ({"removed": np.zeros((3, 3)), "removed_ids": np.zeros(2, np.int64)}, "removed_ids: 2 ids for 3 removed"),
    ],
)
def test_overview_of_arrays_of_the_wrong_shape_is_an_error_naming_them(tmp_path, arguments, message):
    """An N x 2 map was reshaped into rows of three (a picture of nothing real), without a word."""
    from dynfilter.overview import draw_overview

    given = {
        "map_points": np.zeros((10, 3)),
        "estimated": np.zeros((2, 3)),
        "truth": np.empty((0, 3)),
        "removed": np.empty((0, 3)),
        "removed_ids": np.empty(0, np.int64),
        **arguments,
    }
    with pytest.raises(ValueError, match=message):
        draw_overview(tmp_path / OVERVIEW_FILE, **given)
    assert not (tmp_path / OVERVIEW_FILE).exists()
