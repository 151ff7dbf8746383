"""The LiDAR objects of all of a frame's detections at once (:mod:`.person_verification`, step 1).

The same objects, bit for bit, as clustering each detection's neighbourhood on its own: the seeds'
medians, reaches and ranges are segment reductions over all detections' seeds; the neighbourhoods (which
overlap: people a metre apart share most of theirs) are K x P matrices over the points of the square
around all of them (:func:`.neighbourhoods.disc_matrix`), on which their floors are found together
(:func:`.floor.pool_floor_heights`) and the range and height tests run, each point's height and range
computed once (the neighbourhoods' rows concatenated where the matrices would be too large); each
neighbourhood's seeds are found by one binary search of (detection,
index) keys, and the ground-plane grids of all detections are dilated and labelled in one pass (stacked
along the grid's first axis, far enough apart that no two touch). The objects' vertical runs come from
one sort keyed by (object, height); their shapes are segment reductions over all objects' points (sums
by ``np.add.reduceat``, which adds rows one after the other as ``sum(axis=0)`` does; minima and maxima
in any order), their 2 x 2 eigenproblems solved in one call each; medians by :mod:`.small_stats`, no
``np.unique`` or ``np.isin``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..pointcloud import column_max, column_min
from .class_sizes import ObjectSize
from .floor import local_floor_height, local_floor_heights, pool_floor_heights
from .neighbourhoods import disc_matrix, disc_neighbourhoods
from .person_shape import thickness
from .small_stats import (
    column_medians,
    segment_medians,
    sortable_keys,
    sorted_members,
    sorted_with_order,
    split_by_counts,
)

__all__ = ["ObjectCluster", "object_clusters", "cluster_of_seeds", "NEIGHBOURHOOD_RADIUS", "FAR_FLOOR_RADIUS"]

#: Radius (x/y, m) around a detection's points where its object is looked for.
NEIGHBOURHOOD_RADIUS = 2.5
#: Radius (x/y, m) searched for the floor when the neighbourhood holds none (far, sparse rings).
FAR_FLOOR_RADIUS = 5.0
#: Points of one object are never more than this apart in height (LiDAR rings at 40 m: ~0.3 m), m.
VERTICAL_GAP = 0.6
#: Points farther from the sensor than the seeds' median range plus the class's radius and this are
#: behind the object; points nearer than its nearest seed by this are in front of it, m.
BEHIND_GAP, FRONT_GAP = 0.1, 0.3
#: The object's top is measured within this share of the class's radius around the seeds' centre.
TOP_RADIUS_SHARE = 0.5
#: Nothing this far above the floor is part of an object anyone removes (canopies, ceilings), m.
OBJECT_CEILING = 4.0
#: Stacked ground-plane grids larger than this are labelled one detection at a time (cells).
MAX_STACKED_CELLS = 4_000_000


@dataclass
class ObjectCluster:
    """The LiDAR object a detection's points belong to.

    ``indices``: sorted int64 scan indices of its points (above the ground band);
    ``floor``: local floor height (LiDAR z); ``top``: its highest point above the
    floor; ``footprint``: its extent along its principal horizontal axis;
    ``spread``: RMS horizontal distance of its points from its centre; ``thickness``: their spread across
    their narrow horizontal axis (all m).
    ``neighbourhood``: the scan indices it was cut from.

    The thickness is measured when first asked for (only the street profile's thickness test asks):
    ``measured_thickness`` None means it is still to be measured on ``thickness_xy`` (its points' x/y).
    """

    indices: np.ndarray
    floor: float
    centre: np.ndarray
    top: float
    footprint: float
    spread: float
    neighbourhood: np.ndarray
    measured_thickness: float | None = 0.0
    thickness_xy: np.ndarray | None = field(default=None, repr=False)

    @property
    def thickness(self) -> float:
        """Spread of its points across their narrow horizontal axis (:func:`.person_shape.thickness`), m."""
        if self.measured_thickness is None:
            self.measured_thickness, self.thickness_xy = thickness(self.thickness_xy), None
        return self.measured_thickness


def _column_sums(values: np.ndarray) -> np.ndarray:
    """``values.sum(axis=0)`` of an N x 2 array, bit for bit: NumPy adds its rows one after the other (no
    pairwise summation across rows), which is what an accumulation along each column does, faster."""
    return np.add.accumulate(values.T, axis=1)[:, -1]


def cluster_of_seeds(
    x: np.ndarray, y: np.ndarray, is_seed: np.ndarray, sizes: np.ndarray, voxel: float, tolerance: float
) -> np.ndarray:
    """Bool mask of the points in the cluster holding most of the seeds, of each set of points (``x``,
    ``y``: contiguous float32 columns of the sets concatenated, set k the next ``sizes[k]`` rows, each
    with a seed; the arithmetic runs along the columns, per-set values repeated over the rows).

    Single linkage in the ground plane: each set's occupancy grid of ``voxel`` cells (one empty cell
    around it) is dilated by half the tolerance (cells up to ``tolerance`` apart then touch) and labelled
    by ``scipy.ndimage.label``. The sets' grids are stacked along the first axis with ``2 x reach + 1``
    empty rows between them, so their dilations never touch: each set's labels are its own, numbered in
    the same order as on its own grid (the first axis is the raster's slowest).
    """
    count = len(sizes)
    starts = np.cumsum(sizes) - sizes
    x_cells, y_cells = (
        np.floor((values - np.repeat(np.minimum.reduceat(values, starts), sizes)) / voxel).astype(np.int64)
        for values in (x, y)
    )
    rows, columns = np.maximum.reduceat(x_cells, starts) + 3, np.maximum.reduceat(y_cells, starts) + 3
    reach = max(1, int(round(0.5 * tolerance / voxel)))
    heights = rows + 2 * reach + 1
    width = int(columns.max())
    if count > 1 and int(heights.sum()) * width > MAX_STACKED_CELLS:
        return np.concatenate(
            [
                cluster_of_seeds(x[s : s + n], y[s : s + n], is_seed[s : s + n], sizes[k : k + 1], voxel, tolerance)
                for k, (s, n) in enumerate(zip(starts.tolist(), sizes.tolist()))
            ]
        )
    offsets = np.cumsum(heights) - heights
    # Flat cell numbers (the grid's rows are x_cells + 1 after each set's offset, its columns y_cells + 1).
    flat = x_cells * width + y_cells + np.repeat((offsets + 1) * width + 1, sizes)
    grid = np.zeros((int(heights.sum()), width), dtype=bool)
    grid.reshape(-1)[flat] = True
    dilated = _square_dilation(grid, reach)
    if reach > 1:  # a set's dilation reaches past its own grid: cut at it, as on its own
        inside = np.zeros_like(dilated)
        for offset, height, set_width in zip(offsets.tolist(), rows.tolist(), columns.tolist()):
            inside[offset : offset + height, :set_width] = True
        dilated &= inside
    labels, label_count = ndimage.label(dilated, structure=np.ones((3, 3), dtype=bool))
    found = labels.reshape(-1).take(flat)
    seed_labels = found[is_seed]
    seed_counts = np.bincount(seed_labels)
    # Per set the smallest label of most seeds (np.argmax's: the first of the largest). A set's labels run from
    # its first seed's label to the next set's (grids stacked along the raster's slowest axis; each has a seed).
    seed_starts = np.concatenate(([0], np.cumsum(np.add.reduceat(is_seed, starts, dtype=np.int64))[:-1]))
    first = np.minimum.reduceat(seed_labels, seed_starts)
    bounds = np.concatenate(([0], first[1:]))  # (the labels before the first set's: none has a seed)
    most = np.maximum.reduceat(seed_counts, bounds)
    ties = (seed_counts == np.repeat(most, np.diff(bounds, append=len(seed_counts)))).nonzero()[0]
    best = np.zeros(label_count + 1, dtype=bool)
    best[ties.take(np.searchsorted(ties, first))] = True
    return best.take(found)


def _square_dilation(grid: np.ndarray, reach: int) -> np.ndarray:
    """``ndimage.binary_dilation(grid, np.ones((2 * reach + 1,) * 2))`` of a 2-D bool grid (outside it:
    empty), as two passes of shifted ORs (a square is a row of cells swept along a column): a fraction of
    the generic dilation's cost."""
    rows = grid.copy()
    for shift in range(1, reach + 1):
        rows[shift:] |= grid[:-shift]
        rows[:-shift] |= grid[shift:]
    dilated = rows.copy()
    for shift in range(1, reach + 1):
        dilated[:, shift:] |= rows[:, :-shift]
        dilated[:, :-shift] |= rows[:, shift:]
    return dilated


def _footprint(offset: np.ndarray, vectors: np.ndarray | None) -> float:
    """Largest extent of float64 x/y offsets along the principal axes ``vectors`` (None: of x/y points
    along x and y: fewer than 3 points have no principal axes)."""
    along = offset if vectors is None else offset @ vectors
    return float((column_max(along) - column_min(along)).max())


def _offsets(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre (x/y, float64 mean) of N x 3 points and their float64 x/y offsets from it."""
    xy = points[:, :2].astype(np.float64)
    centre = _column_sums(xy) / len(xy)
    return centre, xy - centre


def _wider_than(points: np.ndarray, limit: float) -> bool:
    """Whether the footprint of N x 3 points (along their principal axis) exceeds ``limit``."""
    xy = points[:, :2].astype(np.float64)
    if len(xy) < 3:
        return _footprint(xy, None) > limit
    _, offset = _offsets(points)
    return _footprint(offset, np.linalg.eigh(offset.T @ offset)[1]) > limit


def _shapes(
    points: np.ndarray, sizes: np.ndarray, with_thickness: bool = True
) -> tuple[np.ndarray, list, list, list | None]:
    """Centre (x/y), footprint along the principal axis, RMS horizontal spread and thickness
    (:func:`.person_shape.thickness`; None without ``with_thickness``) of each set of N x 3 points
    (concatenated: set k the next ``sizes[k]`` rows). Sums over the rows of each set's float64 x/y by
    ``np.add.reduceat`` (row by row, as ``sum(axis=0)`` adds an N x 2 array's), the principal axes of
    all sets in one ``eigh`` call (the same LAPACK routine per matrix: the same numbers)."""
    starts = np.cumsum(sizes) - sizes
    # (x and y copied column by column: arithmetic on N x 2 rows runs a loop of two per row)
    xy = np.empty((len(points), 2))
    xy[:, 0], xy[:, 1] = points[:, 0], points[:, 1]
    centres = np.add.reduceat(xy, starts, axis=0) / sizes[:, None]
    offset = xy - np.repeat(centres, sizes, axis=0)
    distance2 = offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1]  # (np.einsum's numbers)
    spreads, moments, wide = [], [], []
    for k, (start, n) in enumerate(zip(starts.tolist(), sizes.tolist())):
        # (a 1-D sum: NumPy's pairwise summation, as ufunc.reduceat does not; then math.sqrt, exact as np.sqrt)
        spreads.append(math.sqrt(float(distance2[start : start + n].sum()) / n))
        if n >= 3:
            mine = offset[start : start + n]  # (contiguous rows: the product of a copy)
            moments.append(mine.T @ mine)
            wide.append(k)
    footprints = [0.0] * len(sizes)
    if wide:
        vectors = np.linalg.eigh(np.stack(moments))[1]
        # Each set's offsets along its axes (one product per set, as alone); the extents of all in one reduction.
        bounds = [(int(starts[k]), int(starts[k]) + int(sizes[k])) for k in wide]
        along = [offset[a:b] @ axes for (a, b), axes in zip(bounds, vectors)]
        along_sizes = sizes.take(wide)
        along_starts = np.cumsum(along_sizes) - along_sizes
        along = np.concatenate(along) if len(along) > 1 else along[0]
        extents = np.maximum.reduceat(along, along_starts, axis=0) - np.minimum.reduceat(along, along_starts, axis=0)
        for k, extent in zip(wide, extents.max(axis=1).tolist()):
            footprints[k] = extent
    for k, n in enumerate(sizes.tolist()):
        if n < 3:
            start = int(starts[k])
            footprints[k] = _footprint(xy[start : start + n], None)
    if not with_thickness:
        return centres, footprints, spreads, None
    # On the x/y view of each set's N x 3 points, as before: NumPy sums the columns of that strided view
    # pairwise, and those of a contiguous N x 2 array row by row (different bits).
    thicknesses = [thickness(points[start : start + n, :2]) for start, n in zip(starts.tolist(), sizes.tolist())]
    return centres, footprints, spreads, thicknesses


def _column_tops(points: np.ndarray, sizes: np.ndarray, centres: np.ndarray, radii: list[float]) -> np.ndarray:
    """The highest point right above the seeds' centre of each set of N x 3 points (concatenated as in
    :func:`_shapes`; ``centres``: float32, K x 2), within ``TOP_RADIUS_SHARE`` of its class's radius: a
    truck's side rises above the box it was mistaken in; a pillar beside a person does not rise *over*
    them. The whole object's top when nothing is that close."""
    starts = np.cumsum(sizes) - sizes
    # (column by column: N x 2 arithmetic on the x/y view of N x 3 rows runs a loop of two per row)
    dx = points[:, 0] - np.repeat(centres[:, 0], sizes)
    dy = points[:, 1] - np.repeat(centres[:, 1], sizes)
    limit = np.array([(TOP_RADIUS_SHARE * r) * (TOP_RADIUS_SHARE * r) for r in radii]).astype(np.float32)
    z = points[:, 2]
    above = dx * dx + dy * dy <= np.repeat(limit, sizes)
    tops = np.maximum.reduceat(np.where(above, z, -np.inf).astype(z.dtype), starts)
    everything = np.maximum.reduceat(z, starts)
    has_above = np.logical_or.reduceat(above, starts)
    return np.where(has_above, tops, everything)


def _vertically_connected(
    member_sets: list[np.ndarray], z: np.ndarray, seed_z: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Per object, its members (ordered by height) in the run of heights (no gap over ``VERTICAL_GAP``)
    around the median of its seeds' heights ``seed_z[j]``: an awning or a branch above a person, a car
    bonnet below an arm, joins them in the ground plane only. The kept members of all objects
    concatenated, and their counts.

    The heights of all objects are sorted in one integer sort keyed by (object, height); an object with
    a gap, or with equal heights (whose order ``np.argsort`` decides: the shapes' sums follow it), is
    handled alone."""
    sizes = np.array([len(members) for members in member_sets], dtype=np.int64)
    members = np.concatenate(member_sets) if len(member_sets) > 1 else member_sets[0]
    owner = np.repeat(np.arange(len(member_sets)), sizes)
    # (an object with equal heights is handled alone: the order among equal keys changes nothing here)
    member_z = z.take(members)
    keys, order = sorted_with_order(sortable_keys(member_z, owner))
    heights, of = member_z.take(order), keys >> 32  # (the keys' values, as key_values gives them back)
    # (-0 and +0 are neighbours in the keys' order and equal as heights: a tie)
    gap_or_tie = (heights[1:] - heights[:-1] > VERTICAL_GAP) | (heights[1:] == heights[:-1])
    alone = set(of[1:].take((gap_or_tie & (of[1:] == of[:-1])).nonzero()[0]).tolist())
    members = members.take(order)
    if not alone:
        return members, sizes
    ends = np.cumsum(sizes).tolist()
    parts = [members[end - size : end] for end, size in zip(ends, sizes.tolist())]
    for j in alone:
        parts[j] = _vertically_connected_one(member_sets[j], z.take(member_sets[j]), seed_z[j])
    return np.concatenate(parts), np.array([len(part) for part in parts], dtype=np.int64)


def _vertically_connected_one(members: np.ndarray, z: np.ndarray, seed_z: np.ndarray) -> np.ndarray:
    """:func:`_vertically_connected` of one object (``z``: its members' heights)."""
    order = np.argsort(z)
    heights = z.take(order)
    breaks = (heights[1:] - heights[:-1] > VERTICAL_GAP).nonzero()[0]
    if len(breaks) == 0:
        return members.take(order)
    seed_height = _median(seed_z)  # (only where there is a gap)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks + 1, [len(heights)]])
    run = int(np.clip(np.searchsorted(heights[starts], seed_height, side="right") - 1, 0, len(starts) - 1))
    return members[order[starts[run] : ends[run]]]


def _span(bounds: tuple[int, int]) -> tuple[int, int]:
    """(start, end) of a (start, count) segment."""
    return bounds[0], bounds[0] + bounds[1]


def _median(values: np.ndarray) -> float:
    """``np.median`` of a 1-D array."""
    return column_medians(values[:, None])[0]


def object_clusters(
    points: np.ndarray,
    seed_sets: list[np.ndarray],
    sizes: list[ObjectSize],
    params,
    columns: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> list[ObjectCluster | None]:
    """The object (see :mod:`.person_verification`) holding most of each set of seeds (non-empty sorted
    scan indices), with that detection's class size; None where none is above the floor."""
    if not seed_sets:  # every detection matched no LiDAR point (min() of nothing below)
        return []
    x, y, z = columns if columns is not None else (points[:, 0], points[:, 1], points[:, 2])
    count = len(seed_sets)
    # The seeds of all detections concatenated (set k the next seed_sizes[k] rows): their medians, reaches
    # and lowest points by segment reductions (minima and maxima do not depend on the order).
    seed_sizes = np.array([len(seeds) for seeds in seed_sets], dtype=np.int64)
    seed_starts = np.cumsum(seed_sizes) - seed_sizes
    seed_of = np.repeat(np.arange(count), seed_sizes)
    seed_all = np.concatenate(seed_sets) if count > 1 else seed_sets[0]
    seed_x, seed_y, seed_z = x.take(seed_all), y.take(seed_all), z.take(seed_all)
    seed_range = np.hypot(seed_x, seed_y)
    # (the medians of the seeds' x, y and range from the sensor, each segment's three rows partitioned at once)
    medians = segment_medians((seed_x, seed_y, seed_range), seed_of, count)
    centres = medians[:, :2]
    offset_x, offset_y = seed_x - centres[:, 0].take(seed_of), seed_y - centres[:, 1].take(seed_of)
    farthest = np.maximum.reduceat(np.sqrt(offset_x * offset_x + offset_y * offset_y), seed_starts).tolist()
    reaches = [NEIGHBOURHOOD_RADIUS + float(f) for f in farthest]
    lowest = np.minimum.reduceat(seed_z, seed_starts).tolist()
    ceilings = [float(low) + 0.1 for low in lowest]
    radii = [size.horizontal_radius for size in sizes]
    # One pass over the scan for all neighbourhoods: the points of the x/y box around all of them (a
    # little wider: float32 rounding of x - centre); each neighbourhood's tests then run on those only, as
    # K x P matrices over them where these are small enough (the neighbourhoods overlap: people a metre
    # apart share most of their discs), else on the neighbourhoods' rows.
    matrix = disc_matrix(x, y, centres, reaches)
    if matrix is not None:
        pool, inside, distance2 = matrix
        flat = inside.reshape(-1).nonzero()[0]
        owner = flat // len(pool)
        all_at = flat - owner * len(pool)
        all_near = pool.take(all_at)
    else:
        all_near, owner, pool, all_at = disc_neighbourhoods(x, y, centres, reaches)
    pool_x, pool_y, pool_z = x.take(pool), y.take(pool), z.take(pool)
    near_sizes = np.bincount(owner, minlength=count)
    nears = split_by_counts(all_near, near_sizes)
    # Every neighbourhood point is within its reach: the outer radius tests nothing more.
    if matrix is not None:
        floors = pool_floor_heights(
            points, pool, inside, distance2, centres, radii, ceilings, outer_radius=np.inf, pool_z=pool_z
        )
    else:
        floors = local_floor_heights(
            points, owner, centres, radii, ceilings, outer_radius=np.inf, rows=all_near, columns=(x, y, z)
        )
    for k, floor in enumerate(floors):
        if floor is None:
            # Only the points of the x/y square around the wider ring are handed over (the floor is found
            # among the points in the ring, in scan order: the same floor, without a pass over N x 3).
            outer = FAR_FLOOR_RADIUS + reaches[k]
            band = (np.abs(x - centres[k, 0]) <= outer + 0.01).nonzero()[0]
            band = band[np.abs(y.take(band) - centres[k, 1]) <= outer + 0.01]
            floor = local_floor_height(
                points.take(band, axis=0),
                centres[k],
                inner_radius=radii[k],
                outer_radius=outer,
                ceiling=ceilings[k],
            )
        if floor is None:  # no floor seen at all: the lowest of the object's own points stands on it
            floor = float(lowest[k]) - params.ground_band
        floors[k] = floor
    floor32 = np.array(floors, dtype=np.float64).astype(np.float32)
    # Only what lies at the object's range from the sensor: a wall behind a person or a car in front of
    # one joins them in the ground plane but not in range (a truck's side, at the seeds' range, stays).
    # (Python floats: the median, plus the radius, plus the gap, each rounded to float64, then float32)
    behind = ((medians[:, 2].astype(np.float64) + radii) + BEHIND_GAP).astype(np.float32)
    front = np.minimum.reduceat(seed_range, seed_starts) - np.float32(FRONT_GAP)
    # (the pool's heights and ranges, computed once: the neighbourhoods overlap)
    pool_range = np.hypot(pool_x, pool_y)
    if matrix is not None:
        height = pool_z - floor32[:, None]
        keep = inside & (height > np.float32(params.ground_band)) & (height < np.float32(OBJECT_CEILING))
        keep &= (pool_range <= behind[:, None]) & (pool_range >= front[:, None])
        # Each neighbourhood's candidates (ascending: the pool is) and which of them are its seeds.
        flat = keep.reshape(-1).nonzero()[0]
        candidate_owner = flat // len(pool)
        all_candidates = pool.take(flat - candidate_owner * len(pool))
    else:
        height = pool_z.take(all_at) - np.repeat(floor32, near_sizes)
        near_range = pool_range.take(all_at)
        keep = (
            (height > np.float32(params.ground_band))
            & (height < np.float32(OBJECT_CEILING))
            & (near_range <= np.repeat(behind, near_sizes))
            & (near_range >= np.repeat(front, near_sizes))
        )
        # Each neighbourhood's candidates and which of them are its seeds, by (object, index) keys.
        kept = keep.nonzero()[0]
        all_candidates, candidate_owner = all_near.take(kept), owner.take(kept)
    span = np.int64(len(points))
    is_seed = sorted_members(seed_of * span + seed_all, candidate_owner * span + all_candidates)
    with_seed = np.bincount(candidate_owner.take(is_seed.nonzero()[0]), minlength=count) > 0
    results: list[ObjectCluster | None] = [None] * count
    found = with_seed.nonzero()[0].tolist()
    if not found:
        return results
    if len(found) < count:  # only the neighbourhoods holding a seed have an object
        chosen = with_seed.take(candidate_owner).nonzero()[0]
        all_candidates, candidate_owner, is_seed = (a.take(chosen) for a in (all_candidates, candidate_owner, is_seed))
    candidate_sizes = np.bincount(candidate_owner, minlength=count).take(found)
    candidate_x, candidate_y = x.take(all_candidates), y.take(all_candidates)
    chosen = cluster_of_seeds(
        candidate_x, candidate_y, is_seed, candidate_sizes, params.voxel_size, params.cluster_tolerance
    )
    chosen = chosen.nonzero()[0]
    member_owner = np.repeat(np.arange(len(found)), candidate_sizes).take(chosen)
    member_counts = np.bincount(member_owner, minlength=len(found))
    first_members, member_is_seed = all_candidates.take(chosen), is_seed.take(chosen)
    member_starts = np.cumsum(member_counts) - member_counts
    # Which objects may be joined to something beside them (taller than the class, or an x/y box whose
    # diagonal -- no extent along any axis exceeds it -- wider than the class): all at once.
    member_points = points.take(first_members, axis=0)
    highest = np.maximum.reduceat(member_points[:, 2], member_starts).tolist()
    xy = np.empty((2, len(member_points)))  # (float64 x and y rows, copied column by column)
    xy[0], xy[1] = member_points[:, 0], member_points[:, 1]
    extent = np.maximum.reduceat(xy, member_starts, axis=1) - np.minimum.reduceat(xy, member_starts, axis=1)
    diagonals = np.sqrt(extent[0] * extent[0] + extent[1] * extent[1]).tolist()
    bounds = list(zip(member_starts.tolist(), member_counts.tolist()))
    splits = []  # the objects to split, in one labelling pass at the finer tolerance
    for j, k in enumerate(found):
        size, floor = sizes[k], floors[k]
        limit = params.footprint_tolerance * max(size.width, size.length)
        too_tall = float(highest[j]) - floor > params.max_height_share * size.height
        # a wall or a car beside the person may be joined to them: split
        if too_tall or (diagonals[j] > limit - 1e-9 and _wider_than(member_points[slice(*_span(bounds[j]))], limit)):
            splits.append(j)
    member_sets = [first_members[slice(*_span(b))] for b in bounds]
    if splits:
        split_members = [member_sets[j] for j in splits]
        split_all = np.concatenate(split_members)
        split = cluster_of_seeds(
            x.take(split_all),
            y.take(split_all),
            np.concatenate([member_is_seed[slice(*_span(bounds[j]))] for j in splits]),
            np.array([len(members) for members in split_members]),
            min(params.voxel_size, 0.05),
            params.split_tolerance,
        )
        kept = split_by_counts(split, [len(members) for members in split_members])
        for j, members, mask in zip(splits, split_members, kept):
            member_sets[j] = members[mask]
    seed_bounds = zip(seed_starts.take(found).tolist(), seed_sizes.take(found).tolist())
    all_members, member_sizes = _vertically_connected(member_sets, z, [seed_z[slice(*_span(b))] for b in seed_bounds])
    member_points = points.take(all_members, axis=0)
    middles, footprints, spreads, _ = _shapes(member_points, member_sizes, with_thickness=False)
    tops = _column_tops(member_points, member_sizes, centres[found], [sizes[k].horizontal_radius for k in found])
    # Each object's members sorted: as they came when every object is kept whole (each set came sorted, as
    # the pool is), else by one sort of (object, index) keys.
    if member_sizes.tolist() == [len(members) for members in member_sets]:
        ordered = np.concatenate(member_sets) if len(member_sets) > 1 else member_sets[0]
    else:
        owner = np.repeat(np.arange(len(found)), member_sizes)
        ordered = np.sort((owner << 32) | all_members) & 0xFFFFFFFF
    ends = np.cumsum(member_sizes).tolist()
    for j, k in enumerate(found):
        results[k] = ObjectCluster(
            ordered[ends[j] - member_sizes[j] : ends[j]],
            float(floors[k]),
            middles[j],
            float(tops[j]) - floors[k],
            footprints[j],
            spreads[j],
            nears[k],
            None,  # the thickness, measured on first use on the x/y view of the object's points:
            member_points[ends[j] - member_sizes[j] : ends[j], :2],
        )
    return results
