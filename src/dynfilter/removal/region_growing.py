"""Completing a partly matched object: Euclidean region growing over the LiDAR scan.

Camera-to-LiDAR matching finds only part of a person when the two sensors see
them at different times (a walking person moves ~0.1 m in 100 ms) or from
different places. The rest of the person is whatever is *connected* to the
matched points in the LiDAR scan: points within about ``radius`` of each other
are linked (connected components of the occupancy grid of the bounded points,
``scipy.ndimage.label`` -- Euclidean clustering on a voxel grid, far cheaper than
KD-tree pairs plus a sparse graph), and every component holding matched (seed)
points is taken. Growth is bounded so that it cannot run along a wall or
the floor: only points inside a class-sized upright cylinder around the seeds'
centre and above the local floor (plus a clearance) can be added.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .class_sizes import ObjectSize
from .small_stats import column_medians, segment_column_medians, segment_medians

#: Batched labelling stacks slabs padded to the largest; beyond this many cells the sets are labelled alone.
MAX_SLAB_CELLS = 8_000_000

__all__ = ["growth_problems", "grow_regions", "Growth"]


def grid_components(points: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """Connected components of points on a grid of ``cell`` (x, y, z) sized voxels, 26-neighbourhood.

    Points in touching voxels are linked: single linkage at one to two cells per
    axis (``scipy.ndimage.label`` on the occupancy grid of the bounded points).
    """
    return batched_grid_components([(points, cell)])[0]


def batched_grid_components(problems: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """:func:`grid_components` of several point sets (each with its own cell) in one labelling pass.

    Each set's occupancy grid is placed in its own slab of one grid, slabs stacked
    along x with an empty layer between them, and ``scipy.ndimage.label`` runs once.
    A slab's components are numbered in the same raster order as on its own grid
    (consecutively, after those of the slabs before it), so subtracting the slab's
    first label gives exactly the labels of labelling the set alone.
    """
    if not problems:
        return []
    return slab_components(
        [np.floor((points - points.min(axis=0)) / cell).astype(np.int64) for points, cell in problems]
    )


def slab_components(cells: list[np.ndarray]) -> list[np.ndarray]:
    """0-based connected components (26-neighbourhood) of several sets of occupied integer cells
    (each N x 3, >= 0, none empty), each labelled as if alone, in one ``scipy.ndimage.label`` pass over
    slabs (:func:`stacked_components`)."""
    if not cells:
        return []
    sizes = np.array([len(c) for c in cells])
    stacked = stacked_components(np.concatenate(cells), sizes)
    if stacked is None:  # one large set would pad every slab to its size: label them one by one
        return [slab_components([c])[0] for c in cells]
    found, first = stacked
    ends = np.cumsum(sizes).tolist()
    return [found[end - size : end] - start for end, size, start in zip(ends, sizes.tolist(), first.tolist())]


def stacked_components(cells: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`slab_components` of sets given concatenated (``cells`` N x 3 int64 >= 0, set k the next
    ``sizes[k]`` rows, none empty), without a call per set: each cell's label in the stacked grid and
    each set's first label (a set's labels are consecutive from it: slabs are stacked along the raster's
    slowest axis). None when the slabs would exceed ``MAX_SLAB_CELLS`` (label the sets one by one)."""
    starts = np.cumsum(sizes) - sizes
    shapes = np.maximum.reduceat(cells, starts, axis=0) + 1
    if (
        len(sizes) > 1
        and int((shapes[:, 0] + 1).sum()) * int(shapes[:, 1].max()) * int(shapes[:, 2].max()) > MAX_SLAB_CELLS
    ):
        return None
    offsets = np.cumsum(shapes[:, 0] + 1) - (shapes[:, 0] + 1)
    grid = np.zeros((int(offsets[-1] + shapes[-1, 0]), int(shapes[:, 1].max()), int(shapes[:, 2].max())), dtype=bool)
    rows = cells[:, 0] + np.repeat(offsets, sizes)
    # Flat cell numbers: one 1-D assignment and one take instead of indexing by three arrays.
    flat = (rows * grid.shape[1] + cells[:, 1]) * grid.shape[2] + cells[:, 2]
    grid.reshape(-1)[flat] = True
    components, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    found = components.reshape(-1).take(flat)
    return found, np.minimum.reduceat(found, starts)


@dataclass
class Growth:
    """One object's region growing, between :func:`growth_problems` and :func:`grow_regions`."""

    seeds: np.ndarray
    nodes: np.ndarray | None = None  # None: nothing to grow into, the result is the seeds
    node_points: np.ndarray | None = None
    cell: np.ndarray | None = None
    min_seed_fraction: float = 0.2


def growth_problems(
    points: np.ndarray,
    seeds: list[np.ndarray],
    sizes: list[ObjectSize],
    floors: list[float | None],
    candidates: list[np.ndarray],
    barrier=None,
    *,
    radius: float,
    margin: float,
    floor_clearance: float,
    ring_spacing_deg: float = 0.0,
    min_seed_fraction: float = 0.2,
    centres: list[np.ndarray | None] | None = None,
    columns: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> list[Growth]:
    """Several objects' region growing, set up: per object its seeds and the points growth may link,
    with their cells.

    :func:`grow_regions` then labels every object of a frame in one pass and returns, per object, the
    seeds plus the points connected to them within the growth bound (sorted int64 indices). The growth
    bound is the class-sized cylinder around the seeds: centred on their median x/y, of radius
    ``size.horizontal_radius + margin``, from ``floor_clearance`` above the floor (or the lowest seed
    when no floor is known) to ``size.height + margin`` above it.

    Linking runs on a grid of ``radius / 2`` cells (horizontally) over the bounded
    points: points in touching cells are linked. A spinning LiDAR's rings are
    ``ring_spacing_deg`` apart, i.e. ``range * tan(spacing)`` metres vertically on
    the object: vertical links may be that long (times 1.25) so that a person at
    10 m is not cut into one piece per ring. A component is taken when it holds at
    least ``min_seed_fraction`` of the seeds of the best-seeded component: a few
    stray seeds on a nearby wall do not pull that wall in. Barrier points are
    known not to be the object (the camera saw past them or in front of them, see
    :meth:`.detection_removal.DetectionRemoval.barriers`): growth neither takes nor crosses them.

    ``centres``: per object, the x/y median of its seeds when the caller has it (None: found here).
    ``columns``: ``points``' x, y, z as contiguous arrays, when the caller has them.

    Per object: its seeds (sorted, unique, not empty), size, floor and ``candidates`` (its neighbourhood:
    unique indices). ``barrier(indices, objects)``: per index, a barrier point of that object (asked only
    for the points inside the growth bounds). Medians, the growth bound and the union of bound and seeds
    run once over all objects.
    """
    count = len(seeds)
    seed_sizes = np.array([len(s) for s in seeds])
    seed_all = np.concatenate(seeds)
    seed_of = np.repeat(np.arange(count), seed_sizes)
    # (only the columns needed, from contiguous ones: a fraction of the cost of gathering N x 3 rows)
    xs, ys, zs = columns if columns is not None else (points[:, 0], points[:, 1], points[:, 2])
    seed_z = zs.take(seed_all)
    missing = [k for k in range(count) if centres is None or centres[k] is None]
    if len(missing) == count:
        centre = segment_medians((xs.take(seed_all), ys.take(seed_all)), seed_of, count)
    else:
        centre = np.empty((count, 2), dtype=points.dtype)
        for k in range(count):
            known = centres[k]
            centre[k] = column_medians(points.take(seeds[k], axis=0)[:, :2]) if known is None else known
    lowest = np.minimum.reduceat(seed_z, np.cumsum(seed_sizes) - seed_sizes).tolist()
    base, top, reach = (np.empty(count, dtype=points.dtype) for _ in range(3))
    for k, (size, floor_z) in enumerate(zip(sizes, floors)):
        # The bound in Python floats, compared in float32 (the points' dtype).
        bottom = floor_z + floor_clearance if floor_z is not None else float(lowest[k])
        base[k] = bottom
        top[k] = (floor_z if floor_z is not None else bottom) + size.height + margin
        horizontal = size.horizontal_radius + margin
        reach[k] = horizontal * horizontal
    pool = np.concatenate(candidates)
    pool_sizes = [len(c) for c in candidates]
    pool_of = np.repeat(np.arange(count), pool_sizes)
    # x first: dx * dx <= reach holds wherever dx * dx + dy * dy <= reach does (float32 sums of
    # non-negative terms do not decrease), so the full test runs on the points passing it only.
    # (np.repeat of per-object values: the pool is in object order, the same as taking them by pool_of)
    dx = xs.take(pool) - np.repeat(centre[:, 0], pool_sizes)
    near = (dx * dx <= np.repeat(reach, pool_sizes)).nonzero()[0]
    pool, pool_of, dx = pool.take(near), pool_of.take(near), dx.take(near)
    dy, z = ys.take(pool) - centre[:, 1].take(pool_of), zs.take(pool)
    inside = (dx * dx + dy * dy <= reach[pool_of]) & (z >= base[pool_of]) & (z <= top[pool_of])
    inside = inside.nonzero()[0]  # (indices: NumPy's boolean indexing costs several times more)
    pool, pool_of = pool.take(inside), pool_of.take(inside)
    if barrier is not None and len(pool):
        free = ~barrier(pool, pool_of)
        free = free.nonzero()[0]
        pool, pool_of = pool.take(free), pool_of.take(free)
    # Per object, the union of its bound and its seeds (sorted): one sort of (object, index) keys.
    span = np.int64(len(points))
    keys = np.concatenate((pool_of * span + pool, seed_of * span + seed_all))
    keys.sort()
    first = np.empty(len(keys), dtype=bool)
    first[:1] = True
    np.not_equal(keys[1:], keys[:-1], out=first[1:])
    keys = keys[first]
    node_of = keys // span
    nodes = keys - node_of * span
    node_sizes = np.bincount(node_of, minlength=count).tolist()
    node_points = points.take(nodes, axis=0)
    middle = segment_column_medians(node_points[:, :2], node_of, count)
    ends = np.cumsum(node_sizes).tolist()
    ring_slope = np.tan(np.radians(ring_spacing_deg))  # (once, not per object: the same number)
    growths = []
    for k in range(count):
        if node_sizes[k] == len(seeds[k]):
            growths.append(Growth(seeds[k]))
            continue
        at = slice(ends[k] - node_sizes[k], ends[k])
        distance = float(np.linalg.norm(middle[k]))
        vertical = max(2.0 * radius, 1.25 * distance * ring_slope)
        cell = np.array([radius / 2.0, radius / 2.0, vertical / 2.0])
        growths.append(Growth(seeds[k], nodes[at], node_points[at], cell, min_seed_fraction))
    return growths


def grow_regions(growths: list[Growth]) -> list[np.ndarray]:
    """Finish several :func:`growth_problems` results: one connected-components pass for all of them."""
    pending = [g for g in growths if g.nodes is not None]
    if not pending:
        return [g.seeds for g in growths]
    finished = _grow_stacked(pending)
    if finished is not None:
        done = dict(zip(map(id, pending), finished))
        return [g.seeds if g.nodes is None else done[id(g)] for g in growths]
    labels = dict(zip(map(id, pending), batched_grid_components([(g.node_points, g.cell) for g in pending])))
    return [g.seeds if g.nodes is None else finish_growth(g, labels[id(g)]) for g in growths]


def _grow_stacked(growths: list[Growth]) -> list[np.ndarray] | None:
    """:func:`finish_growth` of every growth from one :func:`stacked_components` pass, with the same
    per-growth arithmetic done for all at once (None: too large to stack)."""
    sizes = np.array([len(g.nodes) for g in growths])
    points = np.concatenate([g.node_points for g in growths])
    starts = np.cumsum(sizes) - sizes
    owner = np.repeat(np.arange(len(growths)), sizes)
    cell = np.array([g.cell for g in growths])
    low = np.minimum.reduceat(points, starts, axis=0)
    cells = np.floor((points - np.repeat(low, sizes, axis=0)) / np.repeat(cell, sizes, axis=0)).astype(np.int64)
    stacked = stacked_components(cells, sizes)
    if stacked is None:
        return None
    labels, first = stacked
    # The seeds among the nodes: (growth, index) keys, ascending over all growths.
    span = np.int64(max(int(g.nodes[-1]) for g in growths) + 1)
    node_keys = owner * span + np.concatenate([g.nodes for g in growths])
    seed_sizes = [len(g.seeds) for g in growths]
    seed_keys = np.repeat(np.arange(len(growths)), seed_sizes) * span + np.concatenate([g.seeds for g in growths])
    is_seed = np.zeros(len(node_keys), dtype=bool)
    is_seed[np.searchsorted(node_keys, seed_keys)] = True
    seeds_per_component = np.bincount(labels[is_seed], minlength=int(labels.max()) + 1)
    # A set's labels run from its first to the next set's first: the most seeds of any of its components.
    most = np.maximum.reduceat(seeds_per_component, first)
    fraction = np.array([g.min_seed_fraction for g in growths])
    label_owner = np.zeros(len(seeds_per_component), dtype=np.int64)
    label_owner[first[0] :] = np.repeat(np.arange(len(growths)), np.diff(np.append(first, len(seeds_per_component))))
    taken = seeds_per_component >= np.maximum(1.0, fraction * most)[label_owner]
    chosen = (taken[labels] | is_seed).nonzero()[0]
    ends = np.cumsum(np.bincount(owner[chosen], minlength=len(growths))).tolist()
    nodes = np.concatenate([g.nodes for g in growths])[chosen]
    return [nodes[(ends[k - 1] if k else 0) : ends[k]] for k in range(len(growths))]


def finish_growth(growth: Growth, labels: np.ndarray) -> np.ndarray:
    """The seeds plus the nodes of every component holding enough of them."""
    seeds, nodes = growth.seeds, growth.nodes
    is_seed = np.zeros(len(nodes), dtype=bool)
    is_seed[np.searchsorted(nodes, seeds)] = True  # the seeds are among the nodes
    seeds_per_component = np.bincount(labels[is_seed], minlength=labels.max() + 1)
    taken = seeds_per_component >= max(1.0, growth.min_seed_fraction * seeds_per_component.max())
    return sorted_union(seeds, nodes[taken[labels]])


def sorted_union(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.union1d(a, b)`` of two integer index arrays: sorted, unique."""
    both = np.concatenate([a, b])
    both.sort()
    if len(both) < 2:
        return both
    keep = np.empty(len(both), dtype=bool)
    keep[0] = True
    np.not_equal(both[1:], both[:-1], out=keep[1:])
    return both[keep]
