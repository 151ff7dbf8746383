"""SemanticKITTI point labels of a frame: which points dynfilter removed, and whether they moved.

A ``.label`` file holds one little-endian uint32 per point of the matching ``.bin`` scan, in
the same order: the lower 16 bits are the semantic class, the upper 16 the instance id
(0 here). The classes are SemanticKITTI's own numbers, so moving-object-segmentation tools
(and the DynamicMap benchmark's SemanticKITTI loaders) read them as they read the dataset's:

* ``MOVING_PERSON`` (254, "moving-person"): a removed point of a person the removal tracked
  moving (a tracked person's velocity of at least ``MOVING_SPEED``, or a moving LiDAR cluster);
* ``PERSON`` (30, "person"): any other removed point (a person seen standing, or one whose
  motion the removal did not measure: a detection without tracking, or a frame replayed by
  ``--resume``, which carries the removal's indices but not its tracks);
* ``STATIC`` (9, "static" in SemanticKITTI-MOS): every point dynfilter kept.
"""

from __future__ import annotations

import numpy as np

from ..types import RemovalResult

__all__ = ["MOVING_PERSON", "PERSON", "STATIC", "MOVING_SPEED", "point_labels", "read_label_file", "moving_points"]

MOVING_PERSON = 254
PERSON = 30
STATIC = 9
#: A tracked person faster than this (m/s, over ground) is moving: people walk at 0.5-1.5 m/s,
#: a standing person's track jitters at a few cm/s.
MOVING_SPEED = 0.3


def moving_points(removal: RemovalResult) -> np.ndarray:
    """Indices of the removed points that belong to a person the removal saw moving."""
    parts = [np.asarray(record.points, dtype=np.int64) for record in removal.moving_clusters]
    for record in removal.tracks:
        if float(np.hypot(record.velocity[0], record.velocity[1])) >= MOVING_SPEED:
            parts.append(np.asarray(record.points, dtype=np.int64))
    if not parts:
        return np.empty(0, dtype=np.int64)
    return np.intersect1d(np.concatenate(parts), removal.removed)


def point_labels(count: int, removal: RemovalResult) -> np.ndarray:
    """One SemanticKITTI label (uint32) per point of a scan of ``count`` points."""
    labels = np.full(count, STATIC, dtype=np.uint32)
    labels[removal.removed] = PERSON
    labels[moving_points(removal)] = MOVING_PERSON
    return labels


def read_label_file(path) -> np.ndarray:
    """A ``.label`` file's semantic classes (the lower 16 bits), uint32."""
    return np.fromfile(path, dtype="<u4") & np.uint32(0xFFFF)
