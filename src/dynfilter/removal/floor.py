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

from .small_stats import sorted_percentile

__all__ = ["local_floor_height"]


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
