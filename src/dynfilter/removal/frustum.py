"""Strategy ``frustum``: the LiDAR points inside a detection's box (or mask) and its depth range.

The scan is projected into the detection's camera once per frame; the points
landing in the box (the instance mask when there is one) are candidates. Of
those, the object's are the ones within its *depth range* along the optical axis:

* **with a depth image** the range comes from the depth pixels of the box's
  central (torso) region -- the nearest dominant group of depths there
  (:mod:`.depth_range`), free of floor and mostly of background; or a group
  wholly in front of it that fills much of the box up to its top (a person
  passing close by, cut by the image edge) -- widened by ``depth_margin``;
* **without one** (real street data: LiDAR and a colour camera) from the LiDAR
  points in the box themselves: the dominant group of their depths, first
  among the points of the box's central region (where an occluder in front of
  the legs, a car roof, does not reach).

Both use the size prior (``size_prior``): groups farther than an object of the
class's size can be with this box are background, and the groups' sample counts
are weighted by how well the class's typical height fits the box at their depth.

The range never exceeds the class's horizontal extent, and sideways the points
are kept within the class's radius of their median (a car door beside a person
stepping out of the car stays). With motion compensation
a tracked object's box is moved in the image by the projection of its
displacement ``v * (t_lidar - t_camera)`` (and the depth range along with it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from ..projection import project_points
from ..providers import option
from .depth_range import DepthGroup, depth_groups, object_depth_group
from .detection_removal import DetectionItem, DetectionRemoval, DetectionRemovalParams

__all__ = ["FrustumParams", "FrustumRemovalParams", "FrustumRemoval", "frustum_seeds", "separate_crowds"]

#: Depth-image depths farther apart than this (+1% of the depth) belong to separate surfaces, m.
DEPTH_IMAGE_GAP = 0.1
#: The object's group must hold at least this fraction of the (LiDAR) samples in the region.
MIN_GROUP_FRACTION = 0.2
#: Depth images are dense: a group of this many samples (and 5% of them) is a surface, not noise --
#: a person passing close by may fill only a corner of their (image-edge-cut) box.
MIN_IMAGE_GROUP_FRACTION, MIN_IMAGE_GROUP_COUNT = 0.05, 8
#: A group in front of the torso's holding this fraction of the box's depth samples may be the object.
CLOSE_OBJECT_FRACTION = 0.15
#: Slack on the size prior's farthest distance (boxes are a few pixels loose or tight).
SIZE_TOLERANCE = 1.25
#: Boxes of walking people are wider than they are thick; a person stepping out of a car has the door in the box.
WIDTH_TOLERANCE = 1.5
#: Typical height of an object as a fraction of its class's (maximum) height.
TYPICAL_HEIGHT = 0.85
#: A box edge this close to the image border is cut off: its height says nothing about distance.
BORDER_PIXELS = 2


@dataclass(frozen=True)
class FrustumParams:
    """The frustum method's own options (also the LiDAR-only fallback of ``rgbd-cluster-nn``)."""

    depth_margin: float = option(0.25, "the object's depth range is widened by this on both sides, m", min=0.0)
    use_depth_image: bool = option(True, "take the depth range from the depth image when a camera has one")
    depth_stride: int = option(4, "every n-th depth pixel (in rows and columns) is read", min=1)
    lidar_gap: float = option(
        0.3, "LiDAR depths farther apart than this (+2% of the depth) are separate objects, m", min=0.01
    )
    size_prior: bool = option(
        True, "depths farther than an object of the class's height can be with this box height are background"
    )


@dataclass(frozen=True)
class FrustumRemovalParams(DetectionRemovalParams, FrustumParams):
    """Options of the ``frustum`` strategy: :class:`FrustumParams`, then the common ones."""


class FrustumRemoval(DetectionRemoval):
    """Removes the LiDAR points in each detection's box and depth range."""

    def __init__(self, params: FrustumRemovalParams | None = None):
        params = params or FrustumRemovalParams()
        super().__init__(params)
        self.params = params

    def seeds(self, items: list[DetectionItem]) -> dict[int, np.ndarray]:
        seeds = {item.index: frustum_seeds(self, item, self.params) for item in items}
        lidar_only = [i for i in items if i.view.depth is None or not self.params.use_depth_image]
        return separate_crowds(self, lidar_only, seeds, self.params)


def separate_crowds(
    strategy: DetectionRemoval, items: list[DetectionItem], seeds: dict[int, np.ndarray], params: FrustumParams
) -> dict[int, np.ndarray]:
    """Boxes whose first choices share one LiDAR object: people in a crowd, one partly hidden behind
    another, whose box holds more of the front one's points than of its own (``items``: the boxes
    whose depth range comes from the LiDAR, without a depth image).

    Of two boxes sharing half the smaller one's points, the box centred on the object (all the points
    both chose) keeps it; the other chooses again, once, without the points of every box it lost to,
    and takes the new choice only if it lies behind the shared points (the hidden person). The
    sharing is counted for all pairs at once (a sparse product), so a detector returning hundreds of
    overlapping boxes costs one re-choice per box at most.
    """
    chosen = [i for i in items if len(seeds[i.index]) >= 3]
    for name in dict.fromkeys(i.view.name for i in chosen):
        boxes = [i for i in chosen if i.view.name == name]
        if len(boxes) < 2:
            continue
        projection = strategy.cameras.projection(boxes[0].view)
        first = [seeds[box.index] for box in boxes]
        sizes = np.array([len(points) for points in first])
        points = np.concatenate(first)
        owner = np.repeat(np.arange(len(boxes)), sizes)
        columns = projection.uv[points, 0].astype(np.float64)
        shape = (len(boxes), len(projection.depth))
        incidence = sparse.csr_matrix((np.ones(len(points)), (owner, points)), shape=shape)
        shared = (incidence @ incidence.T).toarray()
        shared_columns = (sparse.csr_matrix((columns, (owner, points)), shape=shape) @ incidence.T).toarray()
        i, j = np.nonzero(np.triu(shared >= 0.5 * np.minimum.outer(sizes, sizes), 1))
        if len(i) == 0:
            continue
        column_sums = np.bincount(owner, columns, len(boxes))
        column = (column_sums[i] + column_sums[j] - shared_columns[i, j]) / (sizes[i] + sizes[j] - shared[i, j])
        centres = np.array([0.5 * (box.region.c0 + box.region.c1) for box in boxes])
        widths = np.array([box.region.width for box in boxes], dtype=np.float64)
        second_loses = np.abs(column - centres[j]) / widths[j] >= np.abs(column - centres[i]) / widths[i]
        losers, keepers = np.where(second_loses, j, i), np.where(second_loses, i, j)
        for k in np.unique(losers):
            won = keepers[losers == k]
            excluded = np.concatenate([first[m] for m in won])
            lost = np.intersect1d(first[k], excluded)
            again = frustum_seeds(strategy, boxes[k], params, excluded=excluded)
            if len(again) >= 3 and np.median(projection.depth[again]) > np.median(projection.depth[lost]):
                seeds[boxes[k].index] = again
    return seeds


def frustum_seeds(
    strategy: DetectionRemoval, item: DetectionItem, params: FrustumParams, excluded: np.ndarray | None = None
) -> np.ndarray:
    """The scan indices in the detection's frustum and depth range (motion-compensated when tracked);
    ``excluded``: scan indices that are another object's, left out of the candidates."""
    image_group = _depth_image_group(item, params) if params.use_depth_image else None
    seeds = _match(strategy, item, item.region, image_group, 0.0, params, excluded)
    if len(seeds) == 0 or not strategy.compensate_motion:
        return seeds
    centre = np.median(strategy.frame.points[seeds], axis=0)
    displacement = strategy.object_displacement(item.view, item.detection.class_name, centre)
    if np.linalg.norm(displacement) < 0.02:
        return seeds
    cameras = strategy.cameras
    view = item.view
    ends = project_points(
        np.stack([centre, centre + displacement]).astype(np.float32), cameras.extrinsic(view), view.intrinsics
    )
    if not ends.in_image.all():
        return seeds
    d_col, d_row = np.rint(ends.uv[1] - ends.uv[0]).astype(int)
    region = item.region.shifted(int(d_col), int(d_row), view.intrinsics.width, view.intrinsics.height)
    if region is None:
        return seeds
    return _match(strategy, item, region, image_group, float(ends.depth[1] - ends.depth[0]), params, excluded)


def _match(
    strategy: DetectionRemoval,
    item: DetectionItem,
    region,
    image_group: DepthGroup | None,
    depth_shift: float,
    params: FrustumParams,
    excluded: np.ndarray | None = None,
) -> np.ndarray:
    cameras = strategy.cameras
    candidates = cameras.points_in(item.view, region)
    if excluded is not None:
        candidates = candidates[~np.isin(candidates, excluded)]
    if len(candidates) == 0:
        return candidates
    depth = cameras.projection(item.view).depth[candidates]
    group = image_group
    if group is None:
        group = _lidar_group(item, region, candidates, depth, cameras.projection(item.view).pixels[candidates], params)
        depth_shift = 0.0  # the LiDAR already shows the object where it is now
    if group is None:
        return candidates[:0]
    extent = 2.0 * item.size.horizontal_radius
    near = group.near + depth_shift - params.depth_margin
    far = min(group.far, group.near + extent) + depth_shift + params.depth_margin
    seeds = candidates[(depth >= near) & (depth <= far)]
    if len(seeds) < 3:
        return seeds
    # Sideways, too, the object is no wider than its class: a car door beside a person at the same
    # depth stays (the box of a person stepping out of a car holds both).
    points = strategy.frame.points[seeds]
    offset = points[:, :2] - np.median(points[:, :2], axis=0)
    reach = item.size.horizontal_radius + strategy.grow_margin
    return seeds[np.einsum("ij,ij->i", offset, offset) <= reach * reach]


def farthest_depth(item: DetectionItem) -> float:
    """How far an object no bigger than its class can be with a box this tall and wide.

    A box cut by the image edge or by an occluder is smaller than the object, which
    only makes this bound looser: it holds for every box.
    """
    region, intrinsics = item.region, item.view.intrinsics
    by_height = SIZE_TOLERANCE * intrinsics.fy * item.size.height / max(region.height, 1)
    by_width = WIDTH_TOLERANCE * intrinsics.fx * 2.0 * item.size.horizontal_radius / max(region.width, 1)
    return min(by_height, by_width)


def expected_depth(item: DetectionItem) -> float | None:
    """Where an object of the class's typical height most likely is (None: box cut by the image edge)."""
    region, intrinsics = item.region, item.view.intrinsics
    if region.r0 <= BORDER_PIXELS or region.r1 >= intrinsics.height - BORDER_PIXELS:
        return None
    return intrinsics.fy * TYPICAL_HEIGHT * item.size.height / max(region.height, 1)


def size_prior(item: DetectionItem, enabled: bool = True) -> dict:
    """The size-prior arguments of :func:`object_depth_group` for this detection."""
    if not enabled:
        return {}
    return {"max_depth": farthest_depth(item), "expected_depth": expected_depth(item)}


def image_object_group(
    depths: np.ndarray, pixels: np.ndarray, item: DetectionItem, use_prior: bool = True
) -> DepthGroup | None:
    """The object's group of depth-image depths sampled in the detection's box (``pixels``: column, row).

    First the torso: the nearest dominant group of the box's central region (free
    of floor, which would bridge the object to the wall behind, and of occluders
    in front of the legs). But a person passing close by, cut by the image edge,
    may miss the central region: a group wholly in front of the torso's that
    holds ``CLOSE_OBJECT_FRACTION`` of the box's samples and reaches into its top
    quarter (an occluder in front of the legs never does) is the object instead.
    """
    region = item.region
    prior = size_prior(item, use_prior)
    central = region.central().contains(pixels)
    torso = object_depth_group(
        depths[central],
        gap=DEPTH_IMAGE_GAP,
        relative_gap=0.01,
        min_fraction=MIN_IMAGE_GROUP_FRACTION,
        min_count=MIN_IMAGE_GROUP_COUNT,
        **prior,
    )
    if torso is None:
        return object_depth_group(
            depths,
            gap=DEPTH_IMAGE_GAP,
            relative_gap=0.01,
            min_fraction=MIN_IMAGE_GROUP_FRACTION,
            min_count=MIN_IMAGE_GROUP_COUNT,
            **prior,
        )
    top = pixels[:, 1] < region.r0 + 0.25 * region.height
    for group in depth_groups(depths, gap=DEPTH_IMAGE_GAP, relative_gap=0.01):
        if group.far >= torso.near:
            break
        members = (depths >= group.near) & (depths <= group.far)
        if group.count >= CLOSE_OBJECT_FRACTION * len(depths) and (members & top).sum() >= MIN_IMAGE_GROUP_COUNT:
            return group
    return torso


def _depth_image_group(item: DetectionItem, params: FrustumParams) -> DepthGroup | None:
    depth_image = item.view.depth
    if depth_image is None:
        return None
    region, s = item.region, params.depth_stride
    values = depth_image[region.r0 : region.r1 : s, region.c0 : region.c1 : s]
    rows, cols = np.mgrid[region.r0 : region.r1 : s, region.c0 : region.c1 : s]
    valid = np.isfinite(values) & (values > 0)
    if region.mask is not None:
        valid &= region.mask[::s, ::s]
    pixels = np.stack([cols[valid], rows[valid]], axis=1)
    return image_object_group(values[valid], pixels, item, params.size_prior)


def _lidar_group(
    item: DetectionItem, region, candidates: np.ndarray, depth: np.ndarray, pixels: np.ndarray, params: FrustumParams
) -> DepthGroup | None:
    central = region.central().contains(pixels)
    for values in (depth[central], depth):
        if len(values) < 3:
            continue
        group = object_depth_group(
            values,
            gap=params.lidar_gap,
            relative_gap=0.02,
            min_fraction=MIN_GROUP_FRACTION,
            min_count=2,
            **size_prior(item, params.size_prior),
        )
        if group is not None:
            return group
    return None
