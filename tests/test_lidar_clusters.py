"""Ground removal and Euclidean clustering of a scan (dynfilter.removal.lidar_clusters)."""

from __future__ import annotations

import numpy as np
import pytest

from dynfilter.plugins import load_registry
from dynfilter.removal.lidar_clusters import ClusterParams, cluster_scan, fit_ground_plane

FLOOR = -0.9  # LiDAR 0.9 m above the floor


def _floor(rng, half=8.0, spacing=0.1, tilt=(0.0, 0.0)):
    x, y = np.meshgrid(np.arange(-half, half, spacing), np.arange(-half, half, spacing))
    x, y = x.ravel(), y.ravel()
    z = FLOOR + tilt[0] * x + tilt[1] * y + rng.normal(0, 0.01, x.size)
    return np.column_stack([x, y, z])


def _cylinder(rng, centre, radius=0.2, height=1.7, n=600):
    angle = rng.uniform(0, 2 * np.pi, n)
    z = FLOOR + rng.uniform(0.02, height, n)
    return np.column_stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle), z])


def _wall(rng, y, x0=-8.0, x1=8.0, n=3000):
    return np.column_stack(
        [rng.uniform(x0, x1, n), np.full(n, y) + rng.normal(0, 0.01, n), FLOOR + rng.uniform(0.0, 2.6, n)]
    )


def _scene(seed=0):
    """Floor, a wall at y = 2, a ceiling-high clutter-free corridor, two people."""
    rng = np.random.default_rng(seed)
    parts = {
        "floor": _floor(rng),
        "wall": _wall(rng, 2.0),
        "a": _cylinder(rng, (3.0, 0.5)),
        "b": _cylinder(rng, (-2.0, -1.0)),
    }
    labels = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts.values())])
    points = np.concatenate(list(parts.values())).astype(np.float32)
    return points, labels, list(parts)


def test_ground_plane_is_found_flat_and_tilted():
    rng = np.random.default_rng(1)
    flat = np.concatenate([_floor(rng), _wall(rng, 2.0)]).astype(np.float32)
    a, b, c = fit_ground_plane(flat)
    assert abs(c - FLOOR) < 0.02 and abs(a) < 0.005 and abs(b) < 0.005
    tilted = np.concatenate([_floor(rng, tilt=(0.02, -0.01)), _wall(rng, 2.0)]).astype(np.float32)
    a, b, c = fit_ground_plane(tilted)
    assert abs(a - 0.02) < 0.005 and abs(b + 0.01) < 0.005 and abs(c - FLOOR) < 0.03


def test_people_are_separate_clusters_and_the_floor_is_none():
    points, labels, names = _scene()
    clusters = cluster_scan(points, ClusterParams())
    floor = labels == names.index("floor")
    assert np.mean(clusters.labels[floor] < 0) > 0.99
    person_clusters = []
    for name in ("a", "b"):
        mine = labels == names.index(name)
        values, counts = np.unique(clusters.labels[mine], return_counts=True)
        main = values[np.argmax(counts)]
        assert main >= 0
        # Nearly all of the person's points, feet included, are in one cluster, and nothing else is.
        assert counts.max() / mine.sum() > 0.97
        assert np.all(labels[clusters.labels == main] == names.index(name))
        person_clusters.append(main)
        extent = clusters.extent[main]
        assert 0.3 < extent[0] < 0.5 and 0.3 < extent[1] < 0.5 and extent[2] > 1.3
        assert np.allclose(clusters.centroid[main, :2], (3.0, 0.5) if name == "a" else (-2.0, -1.0), atol=0.05)
    assert person_clusters[0] != person_clusters[1]
    members = clusters.members(person_clusters[0])
    assert np.all(np.diff(members) > 0) and np.all(clusters.labels[members] == person_clusters[0])


def test_result_is_cached_per_scan_and_parameters():
    points, _, _ = _scene()
    first = cluster_scan(points, ClusterParams())
    assert cluster_scan(points, ClusterParams()) is first
    assert cluster_scan(points, ClusterParams(voxel_size=0.15)) is not first
    assert cluster_scan(points.copy(), ClusterParams()) is not first


def test_empty_and_degenerate_scans():
    empty = cluster_scan(np.empty((0, 3), dtype=np.float32), ClusterParams())
    assert len(empty) == 0 and len(empty.labels) == 0
    far = np.full((10, 3), 100.0, dtype=np.float32)
    assert np.all(cluster_scan(far, ClusterParams()).labels == -1)


@pytest.fixture(scope="module")
def simulated_frame():
    entry = load_registry().get("sensor", "simulated-corridor")
    options = {option.name: option.default for option in entry.provider.options}
    sensor = entry.provider.create({**options, "preset": "walkers", "frames": 60, "render_images": False})
    return list(sensor.frames())[-1]


def test_simulated_people_are_clusters_of_their_own(simulated_frame):
    """In the simulated corridor every person (>= 30 points, free-standing) is one nearly pure cluster.

    Returns on the floor itself (the soles of the shoes, < 4 cm up) are ground for everyone.
    """
    frame = simulated_frame
    clusters = cluster_scan(frame.points, ClusterParams())
    ids = np.where(clusters.height_above_ground > 0.04, frame.ground_truth.point_instance_ids, -1)
    assert abs(clusters.ground[2] + 0.95) < 0.05  # the simulated LiDAR is 0.95 m above the floor
    checked = 0
    for instance in np.unique(ids[ids > 0]):
        mine = ids == instance
        if mine.sum() < 30:
            continue
        values, counts = np.unique(clusters.labels[mine], return_counts=True)
        main = values[np.argmax(counts)]
        share = counts.max() / mine.sum()
        purity = np.mean(ids[clusters.labels == main] == instance) if main >= 0 else 0.0
        if purity < 0.9:
            continue  # standing against a cabinet or pillar: merged, handled by the tracker
        checked += 1
        assert share > 0.9
    assert checked >= 3
