"""The camera side of removal: checked camera views, clipped boxes, pixel masks, projections.

Everything a strategy needs to know about "which pixels does this detection
cover, and which LiDAR points land on them" lives here, computed once per frame
and camera (one projection of the scan per camera, however many detections).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..projection import Projection, project_points
from ..types import CameraView, Detection, Frame

__all__ = [
    "PixelRegion",
    "detection_region",
    "checked_view",
    "CameraProjections",
    "BoxSamples",
    "sample_box_depths",
    "inside_regions",
]


@dataclass(frozen=True)
class PixelRegion:
    """The pixels of one detection: the box clipped to the image, and the mask inside it.

    ``c0:c1`` columns and ``r0:r1`` rows (integer pixel edges, non-empty);
    ``mask`` is the instance mask cropped to those bounds (None: the whole box).
    """

    c0: int
    r0: int
    c1: int
    r1: int
    mask: np.ndarray | None = None

    @property
    def width(self) -> int:
        return self.c1 - self.c0

    @property
    def height(self) -> int:
        return self.r1 - self.r0

    def central(
        self, columns: tuple[float, float] = (0.3, 0.7), rows: tuple[float, float] = (0.1, 0.55)
    ) -> PixelRegion:
        """The sub-box where an upright object's torso is: free of floor and of most background."""
        c0 = self.c0 + math.floor(columns[0] * self.width)
        c1 = max(c0 + 1, self.c0 + math.ceil(columns[1] * self.width))
        r0 = self.r0 + math.floor(rows[0] * self.height)
        r1 = max(r0 + 1, self.r0 + math.ceil(rows[1] * self.height))
        mask = None if self.mask is None else self.mask[r0 - self.r0 : r1 - self.r0, c0 - self.c0 : c1 - self.c0]
        return PixelRegion(c0, r0, c1, r1, mask)

    def contains(self, pixels: np.ndarray) -> np.ndarray:
        """Bool per (column, row) pixel: inside the box and, when there is one, inside the mask."""
        cols, rows = pixels[:, 0], pixels[:, 1]
        inside = (cols >= self.c0) & (cols < self.c1) & (rows >= self.r0) & (rows < self.r1)
        if self.mask is not None and inside.any():
            hit = inside.nonzero()[0]
            inside[hit] = self.mask[rows[hit] - self.r0, cols[hit] - self.c0]
        return inside

    def shifted(self, d_col: int, d_row: int, width: int, height: int) -> PixelRegion | None:
        """The region moved by whole pixels and clipped to the image (None when it leaves it)."""
        c0, c1 = max(self.c0 + d_col, 0), min(self.c1 + d_col, width)
        r0, r1 = max(self.r0 + d_row, 0), min(self.r1 + d_row, height)
        if c1 <= c0 or r1 <= r0:
            return None
        mask = None
        if self.mask is not None:
            mask = self.mask[r0 - d_row - self.r0 : r1 - d_row - self.r0, c0 - d_col - self.c0 : c1 - d_col - self.c0]
        return PixelRegion(c0, r0, c1, r1, mask)


@dataclass
class BoxSamples:
    """Strided depth samples of several boxes of one image, box after box (row-major within a box).

    ``points`` M x 3 float32 camera-frame points of the valid samples (finite, > 0, not beyond the
    maximum depth, inside the mask), ``pixels`` their M x 2 int32 (column, row), ``box`` their box's
    position in the batch; box b's samples are ``offsets[b]:offsets[b + 1]``. ``readable``: per box,
    the samples not beyond the maximum depth (inside the mask; zeros count, NaNs do not).
    """

    points: np.ndarray
    pixels: np.ndarray
    box: np.ndarray
    offsets: np.ndarray
    readable: np.ndarray


def sample_box_depths(
    depth: np.ndarray, intrinsics, regions: list[PixelRegion], strides: list[int], max_depth: float
) -> BoxSamples:
    """Every box's strided depth pixels back-projected in one pass over all boxes.

    Box by box this is ``depth_to_points`` of the strided crop ``depth[r0:r1:s, c0:c1:s]`` (mask
    ``[::s, ::s]``) with the crop's intrinsics: the same float operations on the same values, so the
    same points in the same order.
    """
    count = len(regions)
    r0 = np.array([r.r0 for r in regions], dtype=np.int64)
    c0 = np.array([r.c0 for r in regions], dtype=np.int64)
    stride = np.array(strides, dtype=np.int64)
    rows_per_box = -(-(np.array([r.r1 for r in regions], dtype=np.int64) - r0) // stride)
    cols_per_box = -(-(np.array([r.c1 for r in regions], dtype=np.int64) - c0) // stride)
    sizes = rows_per_box * cols_per_box
    # Per-box values per pixel by np.repeat (the pixels are in box order): the same as indexing by box.
    box = np.repeat(np.arange(count), sizes)
    starts = np.cumsum(sizes) - sizes
    local = np.arange(len(box)) - np.repeat(starts, sizes)
    width = np.repeat(cols_per_box, sizes)
    crop_rows = local // width
    crop_cols = local - crop_rows * width
    pixel_stride = np.repeat(stride, sizes)
    rows = np.repeat(r0, sizes) + pixel_stride * crop_rows
    cols = np.repeat(c0, sizes) + pixel_stride * crop_cols
    depth = np.asarray(depth)
    values = depth.take(rows * depth.shape[1] + cols) if depth.flags.c_contiguous else depth[rows, cols]
    readable = values <= max_depth
    if any(r.mask is not None for r in regions):
        readable &= np.concatenate(
            [
                np.ones(n, dtype=bool) if r.mask is None else r.mask[::s, ::s].ravel()
                for r, s, n in zip(regions, strides, sizes.tolist())
            ]
        )
    valid = (np.isfinite(values) & (values > 0) & readable).nonzero()[0]
    box, crop_rows, crop_cols = box.take(valid), crop_rows.take(valid), crop_cols.take(valid)
    found = np.bincount(box, minlength=count)
    z = values.take(valid).astype(np.float32)
    # Per box, the crop's intrinsics: fx / s, (cx - c0) / s (as the single crop's CameraIntrinsics holds them).
    fx, fy = intrinsics.fx / stride.astype(np.float64), intrinsics.fy / stride.astype(np.float64)
    cx, cy = (intrinsics.cx - c0) / stride, (intrinsics.cy - r0) / stride
    points = np.empty((len(z), 3), dtype=np.float32)
    points[:, 0] = (crop_cols - np.repeat(cx, found)) * z / np.repeat(fx, found)
    points[:, 1] = (crop_rows - np.repeat(cy, found)) * z / np.repeat(fy, found)
    points[:, 2] = z
    pixels = np.empty((len(z), 2), dtype=np.int32)
    pixels[:, 0], pixels[:, 1] = cols.take(valid), rows.take(valid)
    offsets = np.concatenate(([0], np.cumsum(found)))
    # (each box's readable samples counted in float64, as a bincount weighted by them counts them: exactly)
    return BoxSamples(points, pixels, box, offsets, np.add.reduceat(readable, starts, dtype=np.float64))


def inside_regions(pixels: np.ndarray, owner: np.ndarray, regions: list[PixelRegion]) -> np.ndarray:
    """Per (column, row) pixel, inside the region ``regions[owner]``: :meth:`PixelRegion.contains` of
    every pixel at once (the masks, where there are any, region by region)."""
    # Each bound per pixel by a take of its column, in the pixels' dtype (image coordinates fit it): a
    # fancy index of a K x 4 int64 array by owner costs twice as much.
    bounds = np.array([(r.c0, r.c1, r.r0, r.r1) for r in regions], dtype=pixels.dtype).reshape(-1, 4).T
    c0, c1, r0, r1 = (column.take(owner) for column in bounds)
    cols, rows = pixels[:, 0], pixels[:, 1]
    inside = (cols >= c0) & (cols < c1) & (rows >= r0) & (rows < r1)
    for k, region in enumerate(regions):
        if region.mask is not None:
            at = (owner == k).nonzero()[0]
            inside[at] = region.contains(pixels[at])
    return inside


def detection_region(detection: Detection, view: CameraView, frame_index: int) -> PixelRegion | None:
    """The detection's pixels in its image: the box clipped to the image (None if nothing is left).

    A box partly outside the image is clipped, one wholly outside gives None (the
    detection is skipped). A mask must have the image's shape; it replaces the box
    (its pixels are taken within the box, so a mask and its box agree).
    """
    width, height = view.intrinsics.width, view.intrinsics.height
    x1, y1, x2, y2 = (float(v) for v in detection.box)
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)):
        raise InputError(f"frame {frame_index}: detection on camera {view.name!r} has a non-finite box {detection.box}")
    mask = detection.mask
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (height, width):
            raise InputError(
                f"frame {frame_index}: mask of a {detection.class_name!r} detection on camera "
                f"{view.name!r} has shape {mask.shape}, expected {(height, width)} (the image)"
            )
        rows, cols = np.nonzero(mask)
        if len(rows) == 0:
            return None
        # The mask decides; the box only narrows it (a detector's box and mask agree anyway).
        x1, y1 = max(x1, cols.min()), max(y1, rows.min())
        x2, y2 = min(x2, cols.max() + 1.0), min(y2, rows.max() + 1.0)
    # (math.floor / math.ceil of the box's floats: np.floor's / np.ceil's values, as ints)
    c0, r0 = max(math.floor(min(x1, x2)), 0), max(math.floor(min(y1, y2)), 0)
    c1, r1 = min(math.ceil(max(x1, x2)), width), min(math.ceil(max(y1, y2)), height)
    if c1 <= c0 or r1 <= r0:
        return None
    crop = None if mask is None else mask[r0:r1, c0:c1]
    if crop is not None and not crop.any():
        return None
    return PixelRegion(c0, r0, c1, r1, crop)


_EYE3 = np.eye(3)


def checked_view(frame: Frame, name: str) -> CameraView:
    """The frame's camera ``name``, with its extrinsic and depth image checked.

    Raises InputError naming the camera when it is missing, has no usable
    ``T_camera_lidar`` (4 x 4, finite, rigid) or a depth image whose shape is not
    the intrinsics' height x width.
    """
    try:
        view = frame.camera(name)
    except KeyError:
        raise InputError(
            f"frame {frame.index}: a detection names camera {name!r}, but the frame has "
            f"cameras {[v.name for v in frame.cameras]}"
        ) from None
    T = view.T_camera_lidar
    if T is None:
        raise InputError(
            f"frame {frame.index}: camera {name!r} has no extrinsic T_camera_lidar; removal needs "
            f"it to relate the image to the LiDAR (check the sensor's calibration)"
        )
    T = np.asarray(T, dtype=np.float64)
    # (np.allclose's test, |a - b| <= atol + rtol * |b|, written out: the matrix is finite by then)
    if (
        T.shape != (4, 4)
        or not np.isfinite(T).all()
        or not (np.abs(T[:3, :3] @ T[:3, :3].T - _EYE3) <= 1e-3 + 1e-5 * _EYE3).all()
    ):
        raise InputError(
            f"frame {frame.index}: camera {name!r} has an unusable T_camera_lidar (shape "
            f"{T.shape}); expected a finite 4 x 4 rigid transform"
        )
    expected = (view.intrinsics.height, view.intrinsics.width)
    if view.depth is not None and tuple(np.shape(view.depth)) != expected:
        raise InputError(
            f"frame {frame.index}: camera {name!r} has a depth image of shape "
            f"{tuple(np.shape(view.depth))}, expected {expected} (height x width of its intrinsics)"
        )
    return view


class CameraProjections:
    """The frame's scan projected into each camera, computed on first use and kept for the frame.

    ``extrinsic(view)`` gives the transform used (the camera's ``T_camera_lidar``,
    or a motion-compensated one when the strategy sets ``extrinsic_for``).
    """

    def __init__(self, frame: Frame, extrinsic_for=None):
        self.frame = frame
        self._extrinsic_for = extrinsic_for
        self._views: dict[str, CameraView] = {}
        self._projections: dict[str, Projection] = {}
        self._extrinsics: dict[str, np.ndarray] = {}

    def view(self, name: str) -> CameraView:
        if name not in self._views:
            self._views[name] = checked_view(self.frame, name)
        return self._views[name]

    def extrinsic(self, view: CameraView) -> np.ndarray:
        if view.name not in self._extrinsics:
            T = np.asarray(view.T_camera_lidar, dtype=np.float64)
            self._extrinsics[view.name] = T if self._extrinsic_for is None else self._extrinsic_for(view, T)
        return self._extrinsics[view.name]

    def projection(self, view: CameraView) -> Projection:
        if view.name not in self._projections:
            self._projections[view.name] = project_points(self.frame.points, self.extrinsic(view), view.intrinsics)
        return self._projections[view.name]

    def project(self, view: CameraView, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``uv``, ``depth`` and ``in_image`` of the scan points ``indices`` only: the rows of
        :meth:`projection` (taken from it when the frame's projection exists), without projecting the scan."""
        if view.name in self._projections:
            projection = self._projections[view.name]
            return projection.uv.take(indices, axis=0), projection.depth[indices], projection.in_image[indices]
        # One point would be transformed by another BLAS path (a matrix-vector product): never project one alone.
        rows = indices if len(indices) != 1 else np.repeat(indices, 2)
        projection = project_points(self.frame.points.take(rows, axis=0), self.extrinsic(view), view.intrinsics)
        count = len(indices)
        return projection.uv[:count], projection.depth[:count], projection.in_image[:count]

    def points_in(self, view: CameraView, region: PixelRegion) -> np.ndarray:
        """Indices (into the full scan) of the points that project into the region."""
        projection = self.projection(view)
        # A coarse box test on all points first, the exact (mask) test only on the few inside.
        uv = projection.uv
        near = (
            projection.in_image
            & (uv[:, 0] >= region.c0)
            & (uv[:, 0] < region.c1)
            & (uv[:, 1] >= region.r0)
            & (uv[:, 1] < region.r1)
        ).nonzero()[0]
        if region.mask is None or len(near) == 0:
            return near
        return near[region.contains(projection.pixels[near])]
