"""Whole-object removal: a verified detection grown to its full LiDAR extent.

The strategy finds the points a camera box sees: a person's arms beyond the box,
feet under a loose box bottom, and everything past the image edge stay. The
object's LiDAR cluster (:func:`.person_verification.object_cluster`, already
checked to have the class's shape) holds all of them; removed are

* the cluster's points, and the strategy's own points, inside the class's
  upright cylinder (radius of the class + ``MARGIN``) around the cluster's
  centre, up to the class's height (x ``HEIGHT_SLACK``) above the floor;
* the feet: points between ``floor_clearance`` and ``ground_band`` above the
  floor within ``FEET_REACH`` of a cluster point (horizontally); whatever is lower
  is left to the floor.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .class_sizes import ObjectSize
from .small_stats import column_medians

__all__ = ["whole_object", "MARGIN", "FEET_REACH"]

#: The cylinder an object is grown within is the class's radius plus this, m.
MARGIN = 0.2
#: ... and reaches up to the class's height times this above the floor.
HEIGHT_SLACK = 1.2
#: A low point is a foot when a cluster point is this close to it horizontally, m.
FEET_REACH = 0.1


def whole_object(
    points: np.ndarray,
    seeds: np.ndarray,
    cluster,
    size: ObjectSize,
    *,
    floor_clearance: float,
    ground_band: float,
) -> np.ndarray:
    """Sorted int64 scan indices of the whole object (see the module docstring).

    ``floor_clearance`` and ``ground_band`` (m) are the verification's (``[removal.verify]``,
    :class:`~.person_verification.VerifyParams`)."""
    near = cluster.neighbourhood
    near_points = points.take(near, axis=0)
    # Centred on the strategy's points (the camera saw the person there), not on the cluster.
    offset = near_points[:, :2] - column_medians(points.take(seeds, axis=0)[:, :2]).astype(np.float32)
    radius = size.horizontal_radius + MARGIN
    height = near_points[:, 2] - np.float32(cluster.floor)
    inside = (np.einsum("ij,ij->i", offset, offset) <= radius * radius) & (height <= HEIGHT_SLACK * size.height)
    # Flags over the scan rather than np.isin / np.unique (a few hundred values each: their overhead).
    flags = np.zeros(len(points), dtype=bool)
    flags[cluster.indices] = True
    flags[seeds] = True
    member = flags.take(near)
    chosen = near[inside & member & (height > floor_clearance)]
    seed_height = points[seeds, 2] - np.float32(cluster.floor)
    flags[:] = False
    flags[chosen] = True
    flags[seeds[seed_height > floor_clearance]] = True
    low = inside & (height > floor_clearance) & ~member & (height <= ground_band)
    if low.any() and len(cluster.indices):
        distance, _ = cKDTree(points[cluster.indices, :2]).query(near_points[low, :2], distance_upper_bound=FEET_REACH)
        flags[near[low][np.isfinite(distance)]] = True
    return np.flatnonzero(flags).astype(np.int64)
