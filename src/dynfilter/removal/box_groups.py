"""The object's depth group of every box of a frame at once: :func:`.frustum.image_object_group` batched.

``rgbd-cluster-nn`` needs, per box, the torso's depth group of the box's depth samples
(:func:`.frustum.image_object_group`). Box by box that is a sort, a cut into groups and a
few dozen NumPy calls on a few hundred values; here the samples of all boxes are sorted
in one integer sort keyed by (box, depth) (:func:`.small_stats.sortable_keys`), cut into
groups where two neighbours are too far apart *or* belong to different boxes, and each
box's groups are selected with the same rules and the same float operations. The result
is the group :func:`.frustum.image_object_group` finds for each box alone (tested); the
rare boxes whose central region holds no dominant group are handed to it as they are.
"""

from __future__ import annotations

import numpy as np

from .camera_inputs import BoxSamples, inside_regions
from .depth_range import DepthGroup, size_prior_weight
from .frustum import (
    CLOSE_OBJECT_FRACTION,
    DEPTH_IMAGE_GAP,
    MIN_IMAGE_GROUP_COUNT,
    MIN_IMAGE_GROUP_FRACTION,
    expected_depth,
    farthest_depth,
    image_object_group,
)
from .small_stats import key_values, sortable_keys

__all__ = ["box_object_groups"]

#: ``relative_gap`` of the depth-image groups (as :func:`.frustum.image_object_group` cuts them).
RELATIVE_GAP = 0.01


def box_object_groups(samples: BoxSamples, items: list) -> list[DepthGroup | None]:
    """Per box of ``samples`` (the detection ``items[b]``), its object's depth group, or None."""
    count = len(items)
    depths, pixels, box = samples.points[:, 2], samples.pixels, samples.box
    regions = [item.region for item in items]
    centrals = [region.central() for region in regions]
    central = inside_regions(pixels, box, centrals)
    max_depth = np.array([farthest_depth(item) for item in items], dtype=np.float64)
    expected = [expected_depth(item) for item in items]

    # The torso: the object's group of each box's central samples.
    picked = central.nonzero()[0]
    values, starts, ends, group_box = _groups(depths.take(picked), box.take(picked))
    near_enough = values[starts] <= max_depth[group_box]
    starts, ends, group_box = starts[near_enough], ends[near_enough], group_box[near_enough]
    counts = ends - starts
    total = np.bincount(group_box, weights=counts, minlength=count)
    threshold = np.maximum(MIN_IMAGE_GROUP_COUNT, MIN_IMAGE_GROUP_FRACTION * total)
    chosen = (counts >= threshold[group_box]).nonzero()[0]
    torso: list[DepthGroup | None] = [None] * count
    best_score = [0.0] * count
    for g, a, b in zip(group_box[chosen].tolist(), starts[chosen].tolist(), ends[chosen].tolist()):
        if torso[g] is not None and expected[g] is None:
            continue  # without the size prior's expected depth: the nearest dominant group
        group = DepthGroup(float(values[a]), float(values[b - 1]), float(values[(a + b - 1) // 2]), int(b - a))
        if expected[g] is None:
            torso[g] = group
            continue
        score = group.count * size_prior_weight(group.median, expected[g])
        if torso[g] is None or score > best_score[g]:  # np.argmax: the first of equal scores
            torso[g], best_score[g] = group, score

    # A group wholly in front of the torso's that fills much of the box up to its top is the object.
    values, starts, ends, group_box = _groups(depths, box)
    # (boxes without a torso group are left to image_object_group below: NaN compares false)
    torso_near = np.array([np.nan if t is None else t.near for t in torso], dtype=np.float64)
    in_front = (values[ends - 1] < torso_near[group_box]).nonzero()[0]
    if len(in_front):
        top_row = np.array([r.r0 + 0.25 * r.height for r in regions], dtype=np.float64)
        # the samples in the top quarter, in sorted order (a group's count does not depend on the order of
        # equal depths: they are all in the same group)
        top = (pixels[:, 1] < top_row[box])[np.argsort(sortable_keys(depths, box))]
        top_before = np.concatenate(([0], np.cumsum(top)))
        sizes = np.diff(samples.offsets)
        close = in_front[
            ((ends - starts)[in_front] >= CLOSE_OBJECT_FRACTION * sizes[group_box[in_front]])
            & (top_before[ends[in_front]] - top_before[starts[in_front]] >= MIN_IMAGE_GROUP_COUNT)
        ]
        taken = set()
        for g, a, b in zip(group_box[close].tolist(), starts[close].tolist(), ends[close].tolist()):
            if g not in taken:  # the nearest such group
                taken.add(g)
                torso[g] = DepthGroup(float(values[a]), float(values[b - 1]), float(values[(a + b - 1) // 2]), b - a)
    for g in range(count):
        if np.isnan(torso_near[g]):  # no dominant central group: the box's own rules, box alone
            at = slice(samples.offsets[g], samples.offsets[g + 1])
            torso[g] = image_object_group(depths[at], pixels[at], items[g])
    return torso


def _groups(depths: np.ndarray, box: np.ndarray):
    """Sorted depths (float64) grouped per box: the values, each group's start and end, and its box."""
    keys = np.sort(sortable_keys(depths, box))
    values = key_values(keys).astype(np.float64)
    group_of = keys >> 32
    if len(values) == 0:
        empty = np.empty(0, dtype=np.int64)
        return values, empty, empty, empty
    cuts = (
        (np.diff(values) > DEPTH_IMAGE_GAP + RELATIVE_GAP * values[:-1]) | (group_of[1:] != group_of[:-1])
    ).nonzero()[0]
    starts = np.concatenate(([0], cuts + 1))
    ends = np.concatenate((cuts + 1, [len(values)]))
    return values, starts, ends, group_of[starts]
