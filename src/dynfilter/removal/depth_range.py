"""Which depth range along a camera ray belongs to the detected object.

A box in an image covers the object and whatever is in front of it (an occluder,
a car roof) or behind it (wall, street). Along the optical axis these form
separate groups of depths: the values are sorted and cut wherever two neighbours
are farther apart than a gap (1-D single-linkage clustering). The object's group
is the *nearest dominant* one -- the nearest group holding at least
``min_fraction`` of the samples -- among the groups that are not too far for the
box: an object no taller than its class (``H`` metres) whose box is ``h`` pixels
tall is at most ``fy * H / h`` metres away (a box cut short by an occluder only
makes it look farther, never nearer), so farther groups are background; and
with a typical height (0.85 ``H``) it is most likely near ``fy * 0.85 H / h``,
which weighs the groups' sample counts (the near side more leniently). Callers
look at the box's central (torso) region first, where an occluder in front of
the legs (a car bonnet) does not reach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DepthGroup", "depth_groups", "object_depth_group", "size_prior_weight"]

#: Spread (natural log) of the size prior beyond / before the expected distance.
PRIOR_SIGMA_FAR, PRIOR_SIGMA_NEAR = 0.25, 0.6


@dataclass(frozen=True)
class DepthGroup:
    """A run of sorted depths without a gap: ``near``..``far`` metres, ``count`` samples."""

    near: float
    far: float
    median: float
    count: int


def depth_groups(depths: np.ndarray, *, gap: float, relative_gap: float = 0.0) -> list[DepthGroup]:
    """Cut sorted depths where neighbours are more than ``gap + relative_gap * depth`` apart."""
    values = np.sort(np.asarray(depths, dtype=np.float64))
    if len(values) == 0:
        return []
    cuts = np.flatnonzero(np.diff(values) > gap + relative_gap * values[:-1]) + 1
    bounds = np.concatenate([[0], cuts, [len(values)]])
    return [
        DepthGroup(float(values[a]), float(values[b - 1]), float(values[(a + b - 1) // 2]), int(b - a))
        for a, b in zip(bounds[:-1], bounds[1:])
    ]


def size_prior_weight(depth: float, expected: float) -> float:
    """How plausible an object at ``depth`` is when its size says ``expected``: log-normal, wider on
    the near side (a box cut short by an occluder makes the object look farther than it is)."""
    ratio = np.log(max(depth, 1e-3) / expected)
    sigma = PRIOR_SIGMA_NEAR if ratio < 0 else PRIOR_SIGMA_FAR
    return float(np.exp(-0.5 * (ratio / sigma) ** 2))


def object_depth_group(
    depths: np.ndarray,
    *,
    gap: float,
    relative_gap: float = 0.0,
    min_fraction: float = 0.25,
    min_count: int = 1,
    max_depth: float | None = None,
    expected_depth: float | None = None,
) -> DepthGroup | None:
    """The object's group of depths, or None when no group qualifies.

    Groups whose near end is beyond ``max_depth`` are background. Of the rest,
    those with at least ``min_fraction`` of the samples (and ``min_count``) are
    candidates: without ``expected_depth`` the nearest one, with it the one with
    the most samples weighted by :func:`size_prior_weight`.
    """
    # The groups as arrays (a box's samples may make dozens of groups; only the candidates become objects).
    values = np.sort(np.asarray(depths, dtype=np.float64))
    if len(values) == 0:
        return None
    cuts = np.flatnonzero(np.diff(values) > gap + relative_gap * values[:-1]) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [len(values)]])
    if max_depth is not None and np.isfinite(max_depth):
        near_enough = values[starts] <= max_depth
        starts, ends = starts[near_enough], ends[near_enough]
    counts = ends - starts
    total = int(counts.sum())
    chosen = np.flatnonzero(counts >= max(min_count, min_fraction * total))
    if len(chosen) == 0:
        return None
    candidates = [
        DepthGroup(float(values[a]), float(values[b - 1]), float(values[(a + b - 1) // 2]), int(b - a))
        for a, b in zip(starts[chosen].tolist(), ends[chosen].tolist())
    ]
    if expected_depth is None:
        return candidates[0]  # in depth order: the nearest dominant group
    scores = [g.count * size_prior_weight(g.median, expected_depth) for g in candidates]
    return candidates[int(np.argmax(scores))]
