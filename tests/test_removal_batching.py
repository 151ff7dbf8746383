"""The per-frame (all boxes at once) parts of ``rgbd-cluster-nn`` equal their per-box originals.

tests/test_removal_batched.py checks the whole removal against saved outputs; these check each batched
part against the function it replaces, on perturbed versions of the 8-person frame (noise, holes, near
occluders, boxes cut by the image's top edge, masks) and on random sets, including the rare paths (a
group in front of the torso, boxes without a central group, voxels in two clusters' boxes).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from removal_scenes import (
    eight_people_frame,
    registry_factory,
    simulated_frames,
    truth_detections,
)
from scipy.spatial import cKDTree

from dynfilter.pointcloud import voxel_downsample_indices
from dynfilter.projection import depth_to_points
from dynfilter.removal.box_groups import box_object_groups
from dynfilter.removal.camera_inputs import PixelRegion, detection_region, sample_box_depths
from dynfilter.removal.class_sizes import ClassSizes
from dynfilter.removal.cluster_matching import match_clusters
from dynfilter.removal.depth_range import object_depth_group
from dynfilter.removal.detection_removal import BARRIER_GAP, DetectionItem
from dynfilter.removal.floor import local_floor_height, local_floor_heights
from dynfilter.removal.frustum import DEPTH_IMAGE_GAP, image_object_group, size_prior
from dynfilter.removal.region_growing import Growth
from dynfilter.removal.rgbd_cluster import segment_voxel_downsample
from dynfilter.removal.small_stats import column_medians, segment_column_medians
from dynfilter.types import CameraIntrinsics


@pytest.fixture(scope="module")
def eight():
    return eight_people_frame()


def perturbed_boxes(frame, rng, trial: int):
    """The frame's boxes (masks on odd trials) on a perturbed depth image, with random strides."""
    view = frame.cameras[0]
    depth = np.array(view.depth)
    if trial > 1:
        depth += rng.normal(0, 0.05 * (trial % 4), depth.shape).astype(np.float32)
        r, c = rng.integers(0, 400), rng.integers(0, 600)
        depth[r : r + rng.integers(10, 200), c : c + rng.integers(10, 200)] = rng.uniform(0.5, 3)
        depth[rng.random(depth.shape) < 0.1] = np.nan
    view = replace(view, depth=depth)
    sizes = ClassSizes(["person=0.8x0.8x2.0"], "1.0x1.0x2.0")
    items = []
    for index, detection in enumerate(truth_detections(frame, masks=trial % 2 == 1)):
        region = detection_region(detection, view, 0)
        if trial > 1 and rng.random() < 0.3:  # cut by the image's top edge, no mask
            region = PixelRegion(max(0, region.c0 - 20), 0, region.c1, region.r1)
        items.append(DetectionItem(index, detection, view, region, sizes[detection.class_name]))
    return view, items, [int(rng.integers(1, 7)) for _ in items]


def test_box_samples_and_torso_groups_equal_the_per_box_ones(eight):
    rng = np.random.default_rng(1)
    found = in_front = alone = 0
    for trial in range(40):
        view, items, strides = perturbed_boxes(eight, rng, trial)
        samples = sample_box_depths(view.depth, view.intrinsics, [i.region for i in items], strides, 10.0)
        groups = box_object_groups(samples, items)
        for b, (item, s) in enumerate(zip(items, strides)):
            region, intrinsics = item.region, view.intrinsics
            crop = np.asarray(view.depth)[region.r0 : region.r1 : s, region.c0 : region.c1 : s]
            readable = crop <= 10.0
            if region.mask is not None:
                readable &= region.mask[::s, ::s]
            cropped = CameraIntrinsics(
                crop.shape[1],
                crop.shape[0],
                intrinsics.fx / s,
                intrinsics.fy / s,
                (intrinsics.cx - region.c0) / s,
                (intrinsics.cy - region.r0) / s,
            )
            points, pixels = depth_to_points(crop, cropped, readable)
            pixels = pixels * s + np.array([region.c0, region.r0], dtype=np.int32)
            at = slice(samples.offsets[b], samples.offsets[b + 1])
            np.testing.assert_array_equal(samples.points[at], points)
            np.testing.assert_array_equal(samples.pixels[at], pixels)
            assert samples.readable[b] == readable.sum()
            expected = image_object_group(points[:, 2], pixels, item)
            assert groups[b] == expected
            central = region.central().contains(pixels)
            torso = object_depth_group(
                points[central, 2],
                gap=DEPTH_IMAGE_GAP,
                relative_gap=0.01,
                min_fraction=0.05,
                min_count=8,
                **size_prior(item),
            )
            found += expected is not None
            in_front += torso is not None and expected != torso
            alone += torso is None
    assert found > 200 and in_front > 0 and alone > 0  # the rare paths were taken too


def test_segmented_medians_floors_and_downsampling_equal_the_per_set_ones():
    rng = np.random.default_rng(3)
    floors = 0
    for trial in range(200):
        count = int(rng.integers(1, 6))
        sizes = rng.integers(1, 300, count)
        sets = []
        for n in sizes:
            centre = rng.uniform(-5, 5, 2)
            heights = rng.normal(-1.5, 0.03, n) if rng.random() < 0.6 else rng.uniform(-2, 1, n)
            sets.append(np.column_stack([rng.uniform(centre - 2.2, centre + 2.2, (n, 2)), heights]).astype(np.float32))
        if trial % 3 == 0:  # ties
            sets = [np.round(s, 1) for s in sets]
        points = np.concatenate(sets)
        owner = np.repeat(np.arange(count), sizes)
        medians = segment_column_medians(points, owner, count)
        centres = [column_medians(s[:, :2]) for s in sets]
        inner = [float(rng.uniform(0.2, 0.6)) for _ in sets]
        ceilings = [None if rng.random() < 0.3 else float(rng.uniform(-1.6, 0)) for _ in sets]
        heights = local_floor_heights(points, owner, np.array(centres), inner, ceilings)
        kept = segment_voxel_downsample(points, owner, 0.05)
        offsets = np.cumsum(sizes) - sizes
        expected_kept = np.concatenate([voxel_downsample_indices(s, 0.05) + o for s, o in zip(sets, offsets)])
        np.testing.assert_array_equal(kept, expected_kept)
        for k, s in enumerate(sets):
            np.testing.assert_array_equal(medians[k], column_medians(s))
            expected = local_floor_height(s, centres[k], inner_radius=inner[k], outer_radius=2.0, ceiling=ceilings[k])
            assert heights[k] == expected
            floors += expected is not None
    assert floors > 300


def test_one_tree_matching_equals_a_tree_per_cluster():
    """Voxels in one cluster's box are searched in one tree of all clusters: the same matches as a
    tree per cluster, also where the clusters' boxes overlap."""
    rng = np.random.default_rng(7)
    for trial in range(30):
        scan = rng.uniform([0, -3, -1], [8, 3, 1], (5000, 3)).astype(np.float32)
        clusters = {}
        for key in range(int(rng.integers(1, 6))):
            centre = (
                rng.uniform([1, -2, -0.5], [7, 2, 0.5]) if trial % 2 else rng.uniform([3, -0.5, 0], [3.6, 0.5, 0.1])
            )
            clusters[key * 3] = (centre + rng.normal(0, 0.3, (int(rng.integers(1, 300)), 3))).astype(np.float32)
        for voxel in (0.0, 0.1):
            got = match_clusters(scan, clusters, radius=0.15, voxel_size=voxel)
            for key, cluster in clusters.items():
                np.testing.assert_array_equal(got[key], reference_match(scan, cluster, 0.15, voxel))


def reference_match(scan, cluster, radius, voxel):
    """The per-cluster matching (the code before the batching): every voxel centroid near the cluster
    queried in the cluster's own tree."""
    pad = radius + voxel
    low, high = cluster.min(axis=0) - pad, cluster.max(axis=0) + pad
    candidates = np.flatnonzero(np.all((scan >= low) & (scan <= high), axis=1))
    if len(candidates) == 0:
        return candidates
    candidate_points = scan[candidates].astype(np.float64)
    if voxel > 0:
        from dynfilter.pointcloud import voxel_keys

        _, voxel_of, counts = np.unique(voxel_keys(candidate_points, voxel), return_inverse=True, return_counts=True)
        centroids = np.stack([np.bincount(voxel_of, weights=candidate_points[:, a]) for a in range(3)], axis=1)
        centroids /= counts[:, None]
    else:
        voxel_of, centroids = np.arange(len(candidates)), candidate_points
    low, high = cluster.min(axis=0) - radius, cluster.max(axis=0) + radius
    near = np.flatnonzero(np.all((centroids >= low) & (centroids <= high), axis=1))
    hit = np.zeros(len(centroids), dtype=bool)
    if len(near):
        distance, _ = cKDTree(cluster).query(centroids[near], k=1, distance_upper_bound=radius)
        hit[near[np.isfinite(distance)]] = True
    return candidates[hit[voxel_of]]


# -- the per-detection growth set-up _growths replaced, kept here as its reference ------------------------
def _barrier(strategy, item, seeds: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Of ``candidates``, the points the camera saw past or in front of the object (one detection)."""
    projection = strategy.cameras.projection(item.view)
    seed_depth = projection.depth[seeds]
    depth = projection.depth[candidates]
    inside = projection.in_image[candidates]
    hit = np.flatnonzero(inside)
    inside[hit] = item.region.contains(np.floor(projection.uv[candidates[hit]]).astype(np.int32))
    near, far = float(seed_depth.min()) - BARRIER_GAP, float(seed_depth.max()) + BARRIER_GAP
    return candidates[inside & ((depth < near) | (depth > far))]


def _growth_problem(points, seeds, size, *, radius, margin, floor_z, floor_clearance, ring_spacing_deg, near, barrier):
    """One object's growth bound (the class-sized cylinder), minus the barrier, and its grid cells."""
    seed_points = points[seeds]
    centre = column_medians(seed_points[:, :2])
    base = floor_z + floor_clearance if floor_z is not None else float(seed_points[:, 2].min())
    top = (floor_z if floor_z is not None else base) + size.height + margin
    reach = size.horizontal_radius + margin
    subset = points[near]
    dx = subset[:, 0] - np.float32(centre[0])
    dy = subset[:, 1] - np.float32(centre[1])
    bound = near[np.flatnonzero((dx * dx + dy * dy <= reach * reach) & (subset[:, 2] >= base) & (subset[:, 2] <= top))]
    if len(barrier):
        bound = bound[~np.isin(bound, barrier)]
    nodes = np.union1d(bound, seeds)
    if len(nodes) == len(seeds):
        return Growth(seeds)
    node_points = points[nodes]
    distance = float(np.linalg.norm(column_medians(node_points[:, :2])))
    vertical = max(2.0 * radius, 1.25 * distance * np.tan(np.radians(ring_spacing_deg)))
    return Growth(seeds, nodes, node_points, np.array([radius / 2.0, radius / 2.0, vertical / 2.0]))


def _growth(strategy, item, seeds: np.ndarray) -> Growth:
    """Floor cut of one detection's seeds and (with grow) its region growing problem, on its own."""
    if len(seeds) == 0:
        return Growth(seeds.astype(np.int64))
    points = strategy.frame.points
    seed_points = points[seeds]
    centre = column_medians(seed_points[:, :2])
    ceiling = float(seed_points[:, 2].min()) + 0.1
    hint = strategy.floor_hints.get(item.index)
    if hint is not None and np.hypot(*(hint[0] - centre)) < 0.5 and (hint[2] is None or hint[2] <= ceiling):
        _, near, floor = hint
    else:
        near = strategy.neighbourhood(centre)
        floor = strategy.floor_under(near, centre, item.size, ceiling=ceiling)
    if floor is not None:
        seeds = seeds[seed_points[:, 2] >= floor + strategy.floor_clearance]
    if not (strategy.grow and len(seeds)):
        return Growth(seeds.astype(np.int64))
    return _growth_problem(
        points,
        seeds,
        item.size,
        radius=strategy.grow_radius,
        margin=strategy.grow_margin,
        floor_z=floor,
        floor_clearance=strategy.floor_clearance,
        ring_spacing_deg=strategy.ring_spacing_deg,
        near=near,
        barrier=_barrier(strategy, item, seeds, near),
    )


def test_boxes_and_growth_problems_of_a_frame_equal_the_per_detection_ones():
    """points_in_boxes is the union of points_in_box; _growths sets up each detection's region growing
    exactly as the per-detection code above does (the walkers run: people walking, floor cuts, barriers)."""
    strategy = registry_factory("removal", "rgbd-cluster-nn")
    for frame, detections in list(simulated_frames("walkers", frames=12))[::3]:
        result = strategy.remove(frame, detections)  # sets the frame, its projections and floor hints
        assert len(result.removed)
        items = strategy.items(detections)
        seeds = {i.index: result.per_detection[i.index] for i in items if len(result.per_detection[i.index])}
        for growth, item in zip(strategy._growths(items, seeds), items):
            alone = _growth(strategy, item, seeds.get(item.index, np.empty(0, dtype=np.int64)))
            np.testing.assert_array_equal(growth.seeds, alone.seeds)
            assert (growth.nodes is None) == (alone.nodes is None)
            if alone.nodes is not None:
                np.testing.assert_array_equal(growth.nodes, alone.nodes)
                np.testing.assert_array_equal(growth.node_points, alone.node_points)
                np.testing.assert_array_equal(growth.cell, alone.cell)
        lows = np.array([[0.5, -2.0, -1.0], [2.0, -0.5, -0.9], [2.5, -1.0, -2.0]], dtype=np.float32)
        highs = lows + np.float32([2.0, 1.5, 1.0])
        union = np.unique(np.concatenate([strategy.points_in_box(lo, hi) for lo, hi in zip(lows, highs)]))
        np.testing.assert_array_equal(strategy.points_in_boxes(lows, highs), union)


def test_points_in_boxes_through_the_grid_of_a_large_scan():
    from dynfilter.removal import detection_removal as dr
    from dynfilter.types import Frame

    rng = np.random.default_rng(5)
    points = rng.uniform([-30, -30, -2], [30, 30, 3], (dr.GRID_MIN_POINTS + 90_000, 3)).astype(np.float32)
    points[:5000, :2] = np.round(points[:5000, :2])  # points on cell edges
    strategy = registry_factory("removal", "rgbd-cluster-nn")
    strategy.frame, strategy._columns, strategy._grid = Frame(0, 0.0, points, []), None, None
    lows = np.float32([[-1, -0.5, -1], [0.5, 0.2, -0.5], [20, 20, 0], [-45, 0, 0]])
    highs = lows + np.float32([1.7, 1.5, 2.0])
    union = np.unique(np.concatenate([strategy.points_in_box(lo, hi) for lo, hi in zip(lows, highs)]))
    assert len(union) > 50
    np.testing.assert_array_equal(strategy.points_in_boxes(lows, highs), union)
