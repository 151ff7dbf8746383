"""The height of the floor (ground) under an object, from the LiDAR points around it.

Removal must not eat into the floor: the floor ahead of a person's feet shares
their depth in the image, and region growing would otherwise spread from the
feet across the whole floor. The floor is found locally (a street is not flat,
a robot's LiDAR is not level) as the lowest *dense* height in a horizontal
annulus around the object: the lowest z with at least ``min_points`` points
within ``band`` above it (its upper quartile: the top of the ground band).
Isolated points below the floor (noise, multipath) are thereby skipped.

Where the floor itself is hidden (people on a sidewalk behind parked cars), the
lowest dense height is the bottom of what stands there -- legs, a pole, a car's
side, cut off by the occluder's line of sight. Such a band is on *upright*
things: most of its points have another point right above them (in the same or a
neighbouring ``UPRIGHT_REACH`` x/y cell, ``UPRIGHT_RISE`` above the band). Those points are left
out and the next dense height is tried; a floor lies flat. Only sparse bands (at most
``UPRIGHT_MAX_BAND`` points) are tested: a hidden floor's stand-in is a few points per
ring, and a dense band is a floor.
"""

from __future__ import annotations

import numpy as np

from .small_stats import key_values, sortable_keys, sorted_percentile, sorted_with_order

__all__ = ["local_floor_height", "local_floor_heights"]

#: A point with another one in its UPRIGHT_REACH (m) x/y cell or a neighbouring one, UPRIGHT_RISE (m) above
#: the band, is on an upright thing.
UPRIGHT_REACH, UPRIGHT_RISE = 0.05, (0.1, 0.5)
#: A dense band most of whose points are on upright things is not the floor.
UPRIGHT_SHARE = 0.5
#: A band of more points than this is a floor: the bottom of legs cut off by an occluder's line of sight
#: is a few points per ring (and the test is skipped where floors are dense, indoors).
UPRIGHT_MAX_BAND = 32
#: Bands tried before giving up (each one found upright is left out).
MAX_BANDS = 4


#: The floor's band (m) and the fewest points in it that make a floor (the default of every estimate).
FLOOR_BAND, FLOOR_MIN_POINTS = 0.08, 4


def local_floor_height(
    points: np.ndarray,
    centre_xy,
    *,
    inner_radius: float,
    outer_radius: float = 2.0,
    band: float = FLOOR_BAND,
    min_points: int = FLOOR_MIN_POINTS,
    ceiling: float | None = None,
) -> float | None:
    """Floor height (LiDAR z) around ``centre_xy``, or None when no floor is seen there.

    Uses the points between ``inner_radius`` (the object's own footprint is left
    out) and ``outer_radius`` metres of ``centre_xy`` horizontally. ``ceiling``: a
    height the floor cannot be above (e.g. the object's lowest points plus a
    little); an estimate above it means the annulus saw something else (a table,
    a car bonnet) and gives None.
    """
    dx = points[:, 0] - np.float32(centre_xy[0])
    dy = points[:, 1] - np.float32(centre_xy[1])
    distance2 = dx * dx + dy * dy
    ring = (distance2 >= inner_radius**2) & (distance2 <= outer_radius**2)
    annulus = points[ring]
    low = annulus if ceiling is None else annulus[annulus[:, 2] <= ceiling + band]
    low_z = low[:, 2]
    excluded = None  # points of bands found upright
    for _ in range(MAX_BANDS):
        z = np.sort(low_z if excluded is None else low_z[~excluded])
        if len(z) < min_points:
            return None
        within_band = np.searchsorted(z, z + band, side="right") - np.arange(len(z))
        dense = (within_band >= min_points).nonzero()[0]
        if len(dense) == 0:
            return None
        first = dense[0]
        # The floor's top: on a rough or sloping street the ground band is a few cm thick, and a clearance
        # above its middle would leave its upper half to be removed with the object.
        floor = sorted_percentile(z[first : first + within_band[first]], 75)
        if ceiling is not None and floor > ceiling:
            return None
        if within_band[first] > UPRIGHT_MAX_BAND:
            return floor
        in_band = (low_z >= z[first]) & (low_z <= z[first + within_band[first] - 1])
        if excluded is not None:
            in_band &= ~excluded
        members = in_band.nonzero()[0]
        upright = _on_upright(low[members], annulus)
        if upright.mean() <= UPRIGHT_SHARE:
            return floor
        excluded = np.zeros(len(low), dtype=bool) if excluded is None else excluded
        excluded[members[upright]] = True
    return None


def _on_upright(band: np.ndarray, annulus: np.ndarray) -> np.ndarray:
    """Bool per band point: some annulus point lies ``UPRIGHT_RISE`` above the band, in the point's
    ``UPRIGHT_REACH`` x/y cell or one of its 8 neighbours (sorted cell keys: no tree to build)."""
    z = annulus[:, 2]
    above = annulus[(z > band[:, 2].min() + UPRIGHT_RISE[0]) & (z < band[:, 2].max() + UPRIGHT_RISE[1])]
    if len(above) == 0:
        return np.zeros(len(band), dtype=bool)
    cells = np.floor(above[:, :2] * np.float32(1.0 / UPRIGHT_REACH)).astype(np.int64)
    occupied = np.sort(cells[:, 0] * _CELL_KEY + cells[:, 1])
    own = np.floor(band[:, :2] * np.float32(1.0 / UPRIGHT_REACH)).astype(np.int64)
    keys = ((own[:, 0, None] + _NEIGHBOURS[:, 0]) * _CELL_KEY + (own[:, 1, None] + _NEIGHBOURS[:, 1])).ravel()
    found = occupied[np.minimum(np.searchsorted(occupied, keys), len(occupied) - 1)] == keys
    return found.reshape(len(band), len(_NEIGHBOURS)).any(axis=1)


#: Cell keys: column * _CELL_KEY + row (scans span far fewer UPRIGHT_REACH cells than this).
_CELL_KEY = 1 << 24
_NEIGHBOURS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)


def local_floor_heights(
    points: np.ndarray,
    owner: np.ndarray,
    centres: np.ndarray,
    inner_radii: list[float],
    ceilings: list[float | None],
    *,
    outer_radius: float = 2.0,
    band: float = FLOOR_BAND,
    min_points: int = FLOOR_MIN_POINTS,
    rows: np.ndarray | None = None,
    columns: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> list[float | None]:
    """:func:`local_floor_height` of several objects at once: ``points`` are the objects' neighbourhoods
    concatenated (``owner``: ascending object numbers, one per point; or ``points[rows]`` are, so that
    only the points low enough are gathered), ``centres`` K x 2. ``columns``: ``points``' x, y, z as
    contiguous arrays, when the caller has them (the tests then gather from those: the same values).

    The same floors: the same float32 tests and sums; the heights of all objects are sorted in one
    integer sort keyed by (object, height), and each height's count within the band is one binary
    search in it. An object whose lowest dense band is sparse (at most ``UPRIGHT_MAX_BAND`` points:
    perhaps the bottom of upright things) is decided by :func:`local_floor_height` on its own.
    """
    dtype = points.dtype.type
    all_points, all_owner = points, owner  # each object's whole neighbourhood, for the upright test
    centres_xy = np.asarray(centres)
    centres = centres_xy.astype(points.dtype)  # as np.float32(centre_xy[k]) of each
    inner = np.array([r**2 for r in inner_radii]).astype(points.dtype)
    no_ceiling = np.inf
    top = np.array([no_ceiling if c is None else c + band for c in ceilings]).astype(points.dtype)
    # The height test first (most of a neighbourhood is above the floor), the ring test on the rest.
    if rows is None:
        rows = np.arange(len(points))
    xs, ys, zs = columns if columns is not None else (points[:, 0], points[:, 1], points[:, 2])
    low = (zs.take(rows) <= top.take(owner)).nonzero()[0]
    chosen, owner = rows.take(low), owner.take(low)
    dx = xs.take(chosen) - centres[:, 0].take(owner)
    dy = ys.take(chosen) - centres[:, 1].take(owner)
    distance2 = dx * dx + dy * dy
    ring = (distance2 >= inner.take(owner)) & (distance2 <= dtype(outer_radius**2))
    ring = ring.nonzero()[0]
    keys = sortable_keys(zs.take(chosen.take(ring)), owner.take(ring))
    keys.sort()

    def neighbourhood(k: int) -> np.ndarray:
        return all_points.take(rows.take((all_owner == k).nonzero()[0]), axis=0)

    return _floors_of_keys(
        keys, centres_xy, inner_radii, ceilings, neighbourhood, outer_radius, band, min_points, dtype
    )


def pool_floor_heights(
    points: np.ndarray,
    pool: np.ndarray,
    inside: np.ndarray,
    distance2: np.ndarray,
    centres: np.ndarray,
    inner_radii: list[float],
    ceilings: list[float | None],
    *,
    outer_radius: float,
    pool_z: np.ndarray | None = None,
) -> list[float | None]:
    """:func:`local_floor_heights` of neighbourhoods given as K x P matrices over one pool of points
    (:func:`.neighbourhoods.disc_matrix`, with :func:`local_floor_heights`' default band and minimum
    count: ``inside[k, p]``: point ``pool[p]`` is in neighbourhood k;
    ``distance2``: its squared x/y distance from ``centres[k]`` (float32, K x 2), as the per-row test
    computes it). ``pool_z``: the pool's heights, when the caller has them.

    The same floors: the same float32 tests, on the matrices; the pool's heights are ordered once (in the
    keys' order) and the (object, height) keys are read off the ring matrix in that column order, sorted
    already -- the neighbourhoods overlap, and gathering and sorting their rows costs several times more.
    """
    dtype, band, min_points = points.dtype.type, FLOOR_BAND, FLOOR_MIN_POINTS
    inner = np.array([r**2 for r in inner_radii]).astype(points.dtype)
    top = np.array([np.inf if c is None else c + band for c in ceilings]).astype(points.dtype)
    if pool_z is None:
        pool_z = points[:, 2].take(pool)
    ring = inside & (pool_z <= top[:, None]) & (distance2 >= inner[:, None])
    if outer_radius < np.inf:  # (an infinite radius tests nothing: the distances are finite)
        ring &= distance2 <= dtype(outer_radius**2)
    used = ring.any(axis=0).nonzero()[0]
    # The used columns ordered by height (equal keys are equal heights, whose order among themselves
    # changes nothing).
    heights, order = sorted_with_order(sortable_keys(pool_z.take(used)))
    flat = ring.take(used.take(order), axis=1).reshape(-1).nonzero()[0]
    of = flat // max(len(used), 1)
    keys = (of << 32) | heights.take(flat - of * len(used))

    def neighbourhood(k: int) -> np.ndarray:
        return points.take(pool.take(inside[k].nonzero()[0]), axis=0)

    return _floors_of_keys(keys, centres, inner_radii, ceilings, neighbourhood, outer_radius, band, min_points, dtype)


def _floors_of_keys(
    keys: np.ndarray,
    centres_xy: np.ndarray,
    inner_radii: list[float],
    ceilings: list[float | None],
    neighbourhood,
    outer_radius: float,
    band: float,
    min_points: int,
    dtype,
) -> list[float | None]:
    """The floors of :func:`local_floor_heights` from the sorted (object, height) keys of the ring's
    points (:func:`.small_stats.sortable_keys`); ``neighbourhood(k)``: object k's neighbourhood points
    (N x 3), for the per-object rule; ``dtype``: the points' scalar type."""
    count = len(centres_xy)
    z = key_values(keys)
    of = keys >> 32
    # Height i is dense when its object's height min_points - 1 places on is within the band above it (the
    # sorted keys: as many as min_points heights in [z, z + band]); the count in the band is found for
    # each object's first dense height only. (z + band is never -0: the float test is the keys' test.)
    upper = z + dtype(band)
    reach, starts = min_points - 1, max(len(z) - min_points + 1, 0)
    dense = ((z[reach:] <= upper[:starts]) & (of[reach:] == of[:starts])).nonzero()[0]
    floors: list[float | None] = [None] * count
    if len(dense) == 0:
        return floors
    dense_of = of[dense]
    firsts = dense[np.concatenate(([True], dense_of[1:] != dense_of[:-1]))]
    counts = np.searchsorted(keys, sortable_keys(upper.take(firsts), of.take(firsts)), side="right") - firsts
    for first, within_band in zip(firsts.tolist(), counts.tolist()):
        k = int(of[first])
        floor = sorted_percentile(z[first : first + within_band], 75)
        if ceilings[k] is not None and floor > ceilings[k]:
            continue
        if within_band > UPRIGHT_MAX_BAND:  # a dense band is a floor (every indoor floor)
            floors[k] = floor
            continue
        # A sparse lowest band may be the bottom of upright things: the per-object rule decides.
        floors[k] = local_floor_height(
            neighbourhood(k),
            centres_xy[k],
            inner_radius=inner_radii[k],
            outer_radius=outer_radius,
            band=band,
            min_points=min_points,
            ceiling=ceilings[k],
        )
    return floors
