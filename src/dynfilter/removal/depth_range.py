"""Which depth range along a camera ray belongs to the detected object.

A box in an image covers the object and whatever is in front of it (an occluder,
a car roof) or behind it (wall, street). Along the optical axis these form
separate groups of depths: the values are sorted and cut wherever two neighbours
are farther apart than a gap (1-D single-linkage clustering). The object's group
is the *nearest dominant* one -- the nearest group holding at least
``min_fraction`` of the samples -- optionally weighted by a size prior: an object
of typical height ``H`` whose box is ``h`` pixels tall stands at about
``fy * H / h`` metres, which tells a person from a small occluder in front of it
or from the background behind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DepthGroup", "depth_groups", "object_depth_group", "PRIOR_SIGMA"]

#: Spread (natural log) of the size prior: people's heights and detectors' boxes vary by ~30%.
PRIOR_SIGMA = 0.3
#: A group less likely than this under the size prior (about 2.4 sigma, a factor 2 in distance) is not the object.
MIN_PRIOR = 0.05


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
    return [DepthGroup(float(values[a]), float(values[b - 1]), float(values[(a + b - 1) // 2]), int(b - a))
            for a, b in zip(bounds[:-1], bounds[1:])]


def object_depth_group(depths: np.ndarray, *, gap: float, relative_gap: float = 0.0,
                       min_fraction: float = 0.25, min_count: int = 1,
                       expected_depth: float | None = None, prior_sigma: float = PRIOR_SIGMA) -> DepthGroup | None:
    """The object's group of depths, or None when no group has enough samples.

    Without ``expected_depth``: the nearest group with at least ``min_fraction`` of
    the samples (and ``min_count``). With it, among those groups the one with the
    most samples weighted by ``exp(-0.5 (ln(median / expected) / prior_sigma)^2)``,
    and None when even that one's weight is below ``MIN_PRIOR``.
    """
    groups = depth_groups(depths, gap=gap, relative_gap=relative_gap)
    total = sum(group.count for group in groups)
    significant = [g for g in groups if g.count >= max(min_count, min_fraction * total)]
    if not significant:
        return None
    if expected_depth is None or not np.isfinite(expected_depth) or expected_depth <= 0:
        return significant[0]  # groups are in depth order: the nearest dominant one
    priors = np.array([np.exp(-0.5 * (np.log(max(g.median, 1e-3) / expected_depth) / prior_sigma) ** 2)
                       for g in significant])
    best = int(np.argmax(priors * [g.count for g in significant]))
    # Nothing near where an object of that size would be: the object itself was not seen (hidden, or
    # too far for the sensor), and what the box holds is something else.
    return significant[best] if priors[best] >= MIN_PRIOR else None
