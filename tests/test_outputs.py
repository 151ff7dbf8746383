"""Output formats: re-read with Open3D and numpy, atomic writes, appendable removed.npz."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from dynfilter.errors import InputError, UserError
from dynfilter.geometry import yaw_transform
from dynfilter.outputs import RemovedWriter, atomic_path, read_removed, read_trajectory, write_map, write_trajectory


def test_trajectory_is_tum_and_round_trips(tmp_path):
    poses = [yaw_transform(0.5 * k, 0.1 * k, 0.05 * k) for k in range(5)]
    path = tmp_path / "trajectory.tum"
    write_trajectory(path, [0.1 * k for k in range(5)], poses)
    table = np.loadtxt(path)
    assert table.shape == (5, 8)
    assert np.allclose(table[:, 1:4], [p[:3, 3] for p in poses])
    assert np.allclose(np.linalg.norm(table[:, 4:], axis=1), 1.0)
    stamps, read = read_trajectory(path)
    assert np.allclose(stamps, [0.1 * k for k in range(5)])
    assert all(np.allclose(a, b, atol=1e-8) for a, b in zip(read, poses))


def test_bad_trajectory_line_is_named(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text("0 1 2 3 0 0 0 1\n1 2 3\n")
    with pytest.raises(InputError, match=r"bad.tum:2: expected 8 values"):
        read_trajectory(path)


@pytest.mark.parametrize("suffix", ["ply", "pcd"])
def test_map_is_readable_by_open3d(tmp_path, suffix):
    points = np.random.default_rng(0).uniform(-1, 1, (100, 3)).astype(np.float32)
    path = tmp_path / f"map.{suffix}"
    write_map(path, points)
    cloud = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(cloud.points), points, atol=1e-6)


def test_removed_npz_appends_and_stays_valid(tmp_path):
    path = tmp_path / "removed.npz"
    writer = RemovedWriter(path)
    writer.add(0, np.array([3, 1]))
    writer.add(1, np.array([], dtype=np.int64))
    writer.flush()
    assert set(np.load(path).files) == {"000000", "000001"}
    writer.add(12, np.array([7, 8, 9]))
    writer.flush()
    removed = read_removed(path)
    assert sorted(removed) == [0, 1, 12]
    assert removed[12].dtype == np.int64 and removed[12].tolist() == [7, 8, 9]
    resumed = RemovedWriter(path)  # a resumed run keeps what is there
    resumed.add(13, np.array([1]))
    resumed.flush()
    assert sorted(read_removed(path)) == [0, 1, 12, 13]


def test_atomic_write_leaves_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as temporary:
            temporary.write_text("half")
            raise RuntimeError("the writer failed midway")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_unwritable_folder_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="could not write"):
        with atomic_path(tmp_path / "missing-folder" / "x.json") as temporary:
            temporary.write_text("x")
