"""Can a LiDAR cluster be a person? The shape tests the tracker and the moving-object filter share.

:class:`PersonSizeParams` declares the limits (point count, footprint, height above the
floor, thickness across); :func:`person_sized` applies them to a scan's clusters,
:func:`thickness` and :func:`cluster_thickness` tell a person from a flat wall piece, and
:func:`log_density` is the range-normalised point count that keeps a track on clusters of
its object's density.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..providers import option
from .lidar_clusters import ScanClusters

__all__ = ["PersonSizeParams", "person_sized", "cluster_thickness", "thickness", "log_density"]


@dataclass(frozen=True)
class PersonSizeParams:
    """Which clusters can be a person (options of ``[removal.tracking]`` and ``[removal.moving]``)."""

    min_cluster_points: int = option(8, "clusters with fewer points are never tracked", min=1)
    max_cluster_points: int = option(4000, "clusters with more points are never tracked", min=1)
    max_footprint: float = option(1.0, "clusters wider than this (larger horizontal side) are not people, m", min=0.05)
    min_top: float = option(0.5, "clusters whose top is lower than this above the floor are not people, m", min=0.0)
    min_thickness: float = option(
        0.025,
        "clusters thinner than this across (std. dev. along their narrow horizontal axis) are wall "
        "pieces, not people, m",
        min=0.0,
    )


def person_sized(clusters: ScanClusters, points: np.ndarray, size: PersonSizeParams) -> np.ndarray:
    """Indices of the clusters that can be a person (point count, footprint, height, thickness).

    Kept on the clusters object per set of limits: the tracker and the moving-object
    filter ask the same question of the same scan.
    """
    min_cluster_points, max_cluster_points = size.min_cluster_points, size.max_cluster_points
    max_footprint, min_top, min_thickness = size.max_footprint, size.min_top, size.min_thickness
    key = ("person_sized", min_cluster_points, max_cluster_points, max_footprint, min_top, min_thickness)
    if key in clusters.memo:
        return clusters.memo[key]
    if len(clusters) == 0:
        return np.empty(0, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        ok = (
            (clusters.counts >= min_cluster_points)
            & (clusters.counts <= max_cluster_points)
            & (clusters.footprint <= max_footprint)
            & (clusters.top >= min_top)
        )
    chosen = np.flatnonzero(ok)
    if min_thickness > 0 and len(chosen):
        chosen = chosen[cluster_thickness(clusters, points, chosen) >= min_thickness]
    clusters.memo[key] = chosen
    return chosen


def cluster_thickness(clusters: ScanClusters, points: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Per chosen cluster: the spread of its points across their narrow horizontal axis (m)."""
    local = np.full(len(clusters), -1, dtype=np.int64)
    local[chosen] = np.arange(len(chosen))
    point_local = local[np.maximum(clusters.labels, 0)]
    point_local[clusters.labels < 0] = -1
    members = np.flatnonzero(point_local >= 0)
    group = point_local[members]
    x = points[members, 0].astype(np.float64)
    y = points[members, 1].astype(np.float64)
    count = np.maximum(np.bincount(group, minlength=len(chosen)), 1)
    mean_x, mean_y = np.bincount(group, x, len(chosen)) / count, np.bincount(group, y, len(chosen)) / count
    dx, dy = x - mean_x[group], y - mean_y[group]
    xx = np.bincount(group, dx * dx, len(chosen)) / count
    yy = np.bincount(group, dy * dy, len(chosen)) / count
    xy = np.bincount(group, dx * dy, len(chosen)) / count
    smallest = 0.5 * (xx + yy) - np.sqrt((0.5 * (xx - yy)) ** 2 + xy**2)
    return np.sqrt(np.maximum(smallest, 0.0))


def log_density(count, xy_lidar: np.ndarray) -> np.ndarray:
    """log(points x range^2): about constant for one object as the robot moves (a LiDAR's
    returns on an object fall off with the square of its range); ranges below 1.5 m
    count as 1.5 m, where the rings no longer cover a whole person."""
    ranges = np.maximum(np.hypot(xy_lidar[..., 0], xy_lidar[..., 1]), 1.5)
    return np.log(np.maximum(np.asarray(count, dtype=np.float64), 1.0) * ranges**2)


def thickness(xy: np.ndarray) -> float:
    """Spread of points across their narrow horizontal axis (std. dev., m): ~0 for a wall piece."""
    if len(xy) < 3:
        return 0.0
    centred = xy.astype(np.float64) - xy.mean(axis=0)
    covariance = centred.T @ centred / len(xy)
    return float(np.sqrt(max(np.linalg.eigvalsh(covariance)[0], 0.0)))
