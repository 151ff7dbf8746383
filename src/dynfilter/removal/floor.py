"""The height of the floor (ground) under an object, from the LiDAR points around it.

Removal must not eat into the floor: the floor ahead of a person's feet shares
their depth in the image, and region growing would otherwise spread from the
feet across the whole floor. The floor is found locally (a street is not flat,
a robot's LiDAR is not level) as the lowest *dense* height in a horizontal
annulus around the object: the lowest z with at least ``min_points`` points
within ``band`` above it (its upper quartile: the top of the ground band).
Isolated points below the floor (noise, multipath) are thereby skipped.
"""

from __future__ import annotations

import numpy as np

from .small_stats import key_values, sortable_keys, sorted_percentile

__all__ = ["local_floor_height", "local_floor_heights"]


def local_floor_height(
    points: np.ndarray,
    centre_xy,
    *,
    inner_radius: float,
    outer_radius: float = 2.0,
    band: float = 0.08,
    min_points: int = 4,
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
    if ceiling is not None:
        ring &= points[:, 2] <= ceiling + band
    z = np.sort(points[ring, 2])
    if len(z) < min_points:
        return None
    within_band = np.searchsorted(z, z + band, side="right") - np.arange(len(z))
    dense = np.flatnonzero(within_band >= min_points)
    if len(dense) == 0:
        return None
    first = dense[0]
    # The floor's top: on a rough or sloping street the ground band is a few cm thick, and a clearance
    # above its middle would leave its upper half to be removed with the object.
    floor = sorted_percentile(z[first : first + within_band[first]], 75)
    if ceiling is not None and floor > ceiling:
        return None
    return floor


def local_floor_heights(
    points: np.ndarray,
    owner: np.ndarray,
    centres: np.ndarray,
    inner_radii: list[float],
    ceilings: list[float | None],
    *,
    outer_radius: float = 2.0,
    band: float = 0.08,
    min_points: int = 4,
    rows: np.ndarray | None = None,
) -> list[float | None]:
    """:func:`local_floor_height` of several objects at once: ``points`` are the objects' neighbourhoods
    concatenated (``owner``: ascending object numbers, one per point; or ``points[rows]`` are, so that
    only the points low enough are gathered), ``centres`` K x 2.

    The same floors: the same float32 tests and sums; the heights of all objects are sorted in one
    integer sort keyed by (object, height), and each height's count within the band is one binary
    search in it.
    """
    count = len(centres)
    dtype = points.dtype.type
    centres = np.asarray(centres).astype(points.dtype)  # as np.float32(centre_xy[k]) of each
    inner = np.array([r**2 for r in inner_radii]).astype(points.dtype)
    no_ceiling = np.inf
    top = np.array([no_ceiling if c is None else c + band for c in ceilings]).astype(points.dtype)
    # The height test first (most of a neighbourhood is above the floor), the ring test on the rest.
    if rows is None:
        rows = np.arange(len(points))
    low = np.flatnonzero(points[rows, 2] <= top[owner])
    points, owner = points.take(rows[low], axis=0), owner[low]
    dx = points[:, 0] - centres[:, 0].take(owner)
    dy = points[:, 1] - centres[:, 1].take(owner)
    distance2 = dx * dx + dy * dy
    ring = (distance2 >= inner[owner]) & (distance2 <= dtype(outer_radius**2))
    ring = np.flatnonzero(ring)
    keys = sortable_keys(points[:, 2].take(ring), owner.take(ring))
    keys.sort()
    z = key_values(keys)
    of = keys >> 32
    within_band = np.searchsorted(keys, sortable_keys(z + dtype(band), of), side="right") - np.arange(len(z))
    dense = np.flatnonzero(within_band >= min_points)
    floors: list[float | None] = [None] * count
    if len(dense) == 0:
        return floors
    dense_of = of[dense]
    firsts = dense[np.concatenate(([True], dense_of[1:] != dense_of[:-1]))]
    for first in firsts.tolist():
        k = int(of[first])
        floor = sorted_percentile(z[first : first + within_band[first]], 75)
        if ceilings[k] is None or floor <= ceilings[k]:
            floors[k] = floor
    return floors
