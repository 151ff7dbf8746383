import numpy as np

from dynfilter.pointcloud import VoxelMap, voxel_downsample_indices, voxel_keys


def test_downsample_indices_refer_to_the_input():
    rng = np.random.default_rng(0)
    points = rng.uniform(-5, 5, (5000, 3)).astype(np.float32)
    indices = voxel_downsample_indices(points, 1.0)
    assert np.all(np.diff(indices) > 0) and indices.max() < len(points)
    keys = voxel_keys(points, 1.0)
    assert len(np.unique(keys[indices])) == len(indices) == len(np.unique(keys))


def test_voxel_map_is_bounded_by_the_volume():
    rng = np.random.default_rng(1)
    voxel_map = VoxelMap(0.5)
    for _ in range(20):  # the same 4 m cube seen again and again
        voxel_map.insert(rng.uniform(0, 4, (2000, 3)).astype(np.float32))
    assert len(voxel_map) <= 8**3
    assert len(voxel_map.points()) == len(voxel_map)


def test_voxel_map_cap_keeps_the_nearest():
    voxel_map = VoxelMap(1.0, max_points=10)
    line = np.stack([np.arange(100.0), np.zeros(100), np.zeros(100)], axis=1).astype(np.float32)
    voxel_map.insert(line, origin=np.zeros(3))
    assert len(voxel_map) == 10 and voxel_map.points()[:, 0].max() < 10


def test_the_voxel_map_in_runs_equals_one_sorted_insertion():
    """Inserting batch by batch (recent and main runs) gives exactly the points of a map built by
    sorting everything at once: the first point of each voxel, in voxel-key order."""
    from dynfilter.pointcloud import VoxelMap, unique_keys_first, voxel_keys

    rng = np.random.default_rng(3)
    batches = [rng.uniform(-5, 5, (4000, 3)).astype(np.float32) + np.float32(0.7 * k) for k in range(30)]
    voxel_map = VoxelMap(0.2)
    for batch in batches:
        voxel_map.insert(batch)
    everything = np.concatenate(batches)
    keys, first = np.unique(voxel_keys(everything, 0.2), return_index=True)
    assert np.array_equal(voxel_map.points(), everything[first])
    assert len(voxel_map) == len(keys)
    # The fast first-occurrence search agrees with np.unique's, repeated keys and all.
    repeated = rng.integers(0, 50, 2000)
    assert all(
        np.array_equal(a, b) for a, b in zip(unique_keys_first(repeated), np.unique(repeated, return_index=True))
    )
    # ... and with the key bound given (the index packed beside each key), and with one too large to pack.
    for bound in (50, 1 << 60):
        assert all(
            np.array_equal(a, b)
            for a, b in zip(unique_keys_first(repeated, bound=bound), np.unique(repeated, return_index=True))
        )
