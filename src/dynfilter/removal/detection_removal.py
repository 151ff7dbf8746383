"""What every camera-driven removal strategy does around its own matching step.

Per frame: check each detection's camera, clip its box, ask the strategy for the
*seed* points (its own matching of camera evidence to LiDAR points), then, the
same way for every strategy:

1. drop seeds on the floor (below the local floor + ``floor_clearance``);
2. with ``grow``, complete the object by bounded region growing
   (:mod:`.region_growing`), for all detections of the frame in one
   connected-components pass;
3. report the union over detections and cameras (a point seen by two cameras
   counts once) as sorted unique indices into the full input scan;
4. with ``compensate_motion``, feed each object's LiDAR centroid to the tracker
   whose velocities the strategies use to move camera evidence by
   ``v * (t_lidar - t_camera)``; the ego-motion over that offset is folded into
   the camera-to-LiDAR transform (:mod:`.motion_compensation`).

What every detection needs of the scan is made once per frame and shared: the scan's
projection into each camera (:class:`.camera_inputs.CameraProjections`, also for the
growth barrier), its x/y columns and, for scans of ``GRID_MIN_POINTS`` or more, an x/y
grid through which neighbourhoods and boxes are found without a pass over the scan. The floor cuts
and growth problems of all detections are set up together (:meth:`DetectionRemoval._growths`:
medians, growth bounds, barriers and unions over concatenated arrays, the same numbers as setting
them up per detection, which tests/test_removal_batching.py keeps as its reference).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from ..geometry import invert, transform_points
from ..providers import option
from ..types import CameraView, Detection, Frame, RemovalResult
from .camera_inputs import CameraProjections, PixelRegion, detection_region, inside_regions
from .class_sizes import ClassSizes, ObjectSize
from .floor import local_floor_height, local_floor_heights, pool_floor_heights
from .motion_compensation import ObjectTracker, OdometryEgoMotion
from .neighbourhoods import disc_matrix, disc_neighbourhoods
from .region_growing import Growth, grow_regions, growth_problems
from .small_stats import segment_medians, split_by_counts

__all__ = ["DetectionRemovalParams", "DetectionItem", "DetectionRemoval"]


@dataclass(frozen=True)
class DetectionRemovalParams:
    """Options shared by the camera-driven strategies (defaults chosen by examples/bench_removal.py);
    each strategy's params inherit them, after its own."""

    class_sizes: list[str] = option(
        ["person=0.8x0.8x2.0", "cart=1.2x0.8x1.2"],
        "size priors CLASS=WIDTHxLENGTHxHEIGHT (m) bounding what is removed per detected class",
    )
    default_size: str = option("1.0x1.0x2.0", "size prior (WxLxH, m) of classes not in class_sizes")
    grow: bool = option(True, "complete matched objects by region growing over their LiDAR cluster")
    grow_radius: float = option(
        0.15,
        "region growing links LiDAR points closer than this horizontally "
        "(vertically: twice this, or the ring spacing at the object's range), m",
        min=0.01,
    )
    grow_margin: float = option(0.1, "growth stays within the class-sized cylinder widened by this, m", min=0.0)
    ring_spacing_deg: float = option(
        2.0,
        "vertical angle between the LiDAR's rings (VLP-16: 2); region growing links rings this far apart",
        min=0.0,
        max=30.0,
    )
    floor_clearance: float = option(0.04, "points less than this above the local floor are never removed, m", min=0.0)
    compensate_motion: bool = option(
        False,
        "move camera evidence by the robot's and the object's motion over t_lidar - t_camera (off: region "
        "growing recovers what the offset costs, see examples/bench_removal.py)",
    )
    track_gate: float = option(1.0, "an object continues a track within this distance of its prediction, m", min=0.05)
    max_speed: float = option(3.0, "object speeds are clipped to this, m/s", min=0.0)


#: Scan points in a box this far (m) behind or in front of the object's depth range are not the object.
BARRIER_GAP = 0.3
#: Radius (x/y, m) of an object's neighbourhood: its floor annulus and anything it can grow into.
NEIGHBOURHOOD_RADIUS = 2.0
#: Radius (x/y, m) searched for the floor when the neighbourhood holds none.
FAR_FLOOR_RADIUS = 5.0
#: The square searched for a neighbourhood is this much (m) wider than its radius; the exact test follows.
BAND_SLACK = 0.01
#: Cell (m) of the per-frame x/y grid of the scan through which neighbourhoods and boxes are found.
GRID_CELL = 1.0
#: Scans with fewer points are searched by one pass (measured: 0.04 vs 0.08 ms per neighbourhood on a
#: 14k-point scan, 0.18 vs 0.04 ms on 120k points).
GRID_MIN_POINTS = 30_000
#: Boxes x points tested at once by :meth:`DetectionRemoval.points_in_boxes` (more: the boxes in groups).
MAX_BOX_TESTS = 1_000_000


@dataclass
class DetectionItem:
    """One detection with what the common part worked out for it."""

    index: int
    detection: Detection
    view: CameraView
    region: PixelRegion
    size: ObjectSize


def sorted_unique(indices: np.ndarray) -> np.ndarray:
    """``np.unique`` of an index array, which the strategies' seeds already are (sorted, unique) as a rule."""
    indices = np.asarray(indices)
    if len(indices) < 2 or bool((indices[1:] > indices[:-1]).all()):
        return indices
    return np.unique(indices)


class DetectionRemoval:
    """Base of the camera-driven strategies; subclasses implement :meth:`seeds`."""

    def __init__(self, params: DetectionRemovalParams):
        self.sizes = ClassSizes(list(params.class_sizes), params.default_size)
        self.grow, self.grow_radius = bool(params.grow), float(params.grow_radius)
        self.grow_margin, self.floor_clearance = float(params.grow_margin), float(params.floor_clearance)
        self.ring_spacing_deg = float(params.ring_spacing_deg)
        self.compensate_motion = bool(params.compensate_motion)
        self.ego = OdometryEgoMotion()
        self.tracker = ObjectTracker(gate=params.track_gate, max_speed=params.max_speed)
        self.frame: Frame | None = None
        self.cameras: CameraProjections | None = None
        #: Per detection index: (centre x/y, neighbourhood indices, floor height) a strategy already found.
        self.floor_hints: dict[int, tuple[np.ndarray, np.ndarray, float | None]] = {}
        self._columns: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        #: Per frame: the scan's points sorted by x/y grid cell (see :meth:`_in_square`).
        self._grid: tuple | None = None

    # -- what a subclass provides ---------------------------------------------------------------------
    def seeds(self, items: list[DetectionItem]) -> dict[int, np.ndarray]:
        """Indices (into the full scan) matched to each detection, by detection index."""
        raise NotImplementedError

    # -- the common part ------------------------------------------------------------------------------
    def remove(self, frame: Frame, detections: list[Detection]) -> RemovalResult:
        self.frame = frame
        self._columns = self._grid = None
        self.floor_hints: dict[int, tuple[np.ndarray, np.ndarray, float | None]] = {}
        self.ego.update(frame)
        self.cameras = CameraProjections(frame, self._compensated_extrinsic if self.compensate_motion else None)
        items = self.items(detections)
        seeds = self.seeds(items) if items else {}
        per_detection: dict[int, np.ndarray] = {}
        observations = []
        # Floor cut and growth bound per detection, then one connected-components pass for all of them.
        growths = self._growths(items, seeds)
        for item, chosen in zip(items, grow_regions(growths)):
            chosen = chosen.astype(np.int64)
            per_detection[item.index] = chosen
            if len(chosen) and self.compensate_motion:
                observations.append((item.detection.class_name, self._odometry_xy(chosen)))
        if self.compensate_motion:
            self.tracker.update(frame.timestamp, observations)
        parts = [v for v in per_detection.values() if len(v)]
        removed = np.empty(0, dtype=np.int64)
        if parts:  # the union, sorted: a mask over the scan (cheaper than np.unique's sort)
            taken = np.zeros(len(frame.points), dtype=bool)
            for part in parts:
                taken[part] = True
            removed = taken.nonzero()[0].astype(np.int64)
        return RemovalResult(removed, per_detection, camera_tracks=self.tracker.records())

    def items(self, detections: list[Detection]) -> list[DetectionItem]:
        """The detections of this frame whose box (clipped to its camera's image) is usable."""
        items = []
        for index, detection in enumerate(detections):
            view = self.cameras.view(detection.camera)
            region = detection_region(detection, view, self.frame.index)
            if region is not None:
                items.append(DetectionItem(index, detection, view, region, self.sizes[detection.class_name]))
        return items

    def neighbourhood(self, centre_xy, radius: float = NEIGHBOURHOOD_RADIUS) -> np.ndarray:
        """Indices of the scan's points within ``radius`` (x/y) of ``centre_xy`` (ascending): after which
        the floor, the growth bound and the matching look at a few hundred points only.

        The candidates come from the frame's x/y grid (:meth:`_in_square`, a few binary searches, not a
        pass over the scan); the exact tests run on them only, so the indices are those of a full pass.
        """
        x, y, _ = self.columns()
        cx, cy = np.float32(centre_xy[0]), np.float32(centre_xy[1])
        if len(x) < GRID_MIN_POINTS:  # a small scan: one pass over it costs less than the grid's gathering
            band = (np.abs(x - cx) <= np.float32(radius)).nonzero()[0]
            dx, dy = x.take(band) - cx, y.take(band) - cy
            return band.take((dx * dx + dy * dy <= np.float32(radius * radius)).nonzero()[0])
        slack = radius + BAND_SLACK  # a little wider than the radius (float32 rounding of x - cx)
        band = self._in_square(float(cx) - slack, float(cx) + slack, float(cy) - slack, float(cy) + slack)
        dx = x[band] - cx
        band = band[np.abs(dx) <= np.float32(radius)]
        dx, dy = x[band] - cx, y[band] - cy
        return np.sort(band[dx * dx + dy * dy <= np.float32(radius * radius)])

    def neighbourhoods(self, centres: np.ndarray, radius: float = NEIGHBOURHOOD_RADIUS) -> list[np.ndarray]:
        """:meth:`neighbourhood` of each of the K x 2 float32 ``centres``: on a small scan the discs of all
        tested together on the points of the square around them (:func:`.neighbourhoods.disc_neighbourhoods`,
        the same float32 tests), on a large one through the grid, one by one."""
        x, y, _ = self.columns()
        if len(x) >= GRID_MIN_POINTS or len(centres) < 2 or not np.isfinite(centres).all():
            return [self.neighbourhood(centre, radius) for centre in centres]
        indices, owner, _, _ = disc_neighbourhoods(x, y, centres, [radius] * len(centres))
        return split_by_counts(indices, np.bincount(owner, minlength=len(centres)))

    def columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The scan's x, y, z as contiguous arrays (made once per frame): fast masks over the scan."""
        if self._columns is None:
            points = self.frame.points
            self._columns = tuple(np.ascontiguousarray(points[:, k]) for k in range(3))
        return self._columns

    def _in_square(self, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
        """Indices (unordered) of a superset of the scan's points with x in [x0, x1] and y in [y0, y1].

        The frame's points are sorted once by their ``GRID_CELL`` x/y cell (column-major runs: each
        column of cells is one contiguous run); a query takes, per column, the run of its rows by binary
        search. Every detection of the frame shares the grid.
        """
        if self._grid is None:
            x, y, _ = self.columns()
            ix = np.floor(x.astype(np.float64) / GRID_CELL).astype(np.int64)
            iy = np.floor(y.astype(np.float64) / GRID_CELL).astype(np.int64)
            origin = (int(ix.min(initial=0)), int(iy.min(initial=0)))
            rows = int(iy.max(initial=0)) - origin[1] + 1
            keys = (ix - origin[0]) * rows + (iy - origin[1])
            order = np.argsort(keys, kind="stable")
            self._grid = (origin, rows, int(ix.max(initial=0)) - origin[0] + 1, order, keys[order])
        (ox, oy), rows, columns, order, keys = self._grid
        c0 = max(int(np.floor(x0 / GRID_CELL)) - ox, 0)
        c1 = min(int(np.floor(x1 / GRID_CELL)) - ox, columns - 1)
        r0 = max(int(np.floor(y0 / GRID_CELL)) - oy, 0)
        r1 = min(int(np.floor(y1 / GRID_CELL)) - oy, rows - 1)
        if c1 < c0 or r1 < r0:
            return order[:0]
        column_keys = np.arange(c0, c1 + 1, dtype=np.int64) * rows
        starts = np.searchsorted(keys, column_keys + r0, side="left")
        ends = np.searchsorted(keys, column_keys + r1, side="right")
        return np.concatenate([order[a:b] for a, b in zip(starts.tolist(), ends.tolist())])

    def points_in_box(self, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """Indices (ascending) of the scan's points inside an axis-aligned box (LiDAR frame)."""
        x, y, z = self.columns()
        if len(x) < GRID_MIN_POINTS:
            inside = ((x >= low[0]) & (x <= high[0])).nonzero()[0]
            inside = inside[(y[inside] >= low[1]) & (y[inside] <= high[1])]
            return inside[(z[inside] >= low[2]) & (z[inside] <= high[2])]
        inside = self._in_square(float(low[0]), float(high[0]), float(low[1]), float(high[1]))
        inside = inside[(x[inside] >= low[0]) & (x[inside] <= high[0])]
        inside = inside[(y[inside] >= low[1]) & (y[inside] <= high[1])]
        return np.sort(inside[(z[inside] >= low[2]) & (z[inside] <= high[2])])

    def points_in_boxes(self, lows: np.ndarray, highs: np.ndarray) -> np.ndarray:
        """Indices (ascending) of the scan's points inside any of the boxes (``lows``, ``highs``: B x 3):
        the union of :meth:`points_in_box` of each, with one test of all boxes on the points near them."""
        x, y, z = self.columns()
        if len(x) < GRID_MIN_POINTS:
            pool = ((x >= lows[:, 0].min()) & (x <= highs[:, 0].max())).nonzero()[0]
        else:
            found = np.zeros(len(x), dtype=bool)
            for low, high in zip(lows, highs):
                found[self._in_square(float(low[0]), float(high[0]), float(low[1]), float(high[1]))] = True
            pool = found.nonzero()[0]
        inside = np.zeros(len(pool), dtype=bool)
        columns = (x[pool], y[pool], z[pool])
        # Every box tested at once, axis by axis, on boxes x points matrices (boxes in groups when large).
        group = max(1, MAX_BOX_TESTS // max(len(pool), 1))
        for start in range(0, len(lows), group):
            low, high = lows[start : start + group], highs[start : start + group]
            box = (columns[0] >= low[:, :1]) & (columns[0] <= high[:, :1])
            for axis in (1, 2):
                box &= (columns[axis] >= low[:, axis : axis + 1]) & (columns[axis] <= high[:, axis : axis + 1])
            inside |= box.any(axis=0)
        return pool[inside]

    def neighbourhoods_and_floors(
        self, centres: np.ndarray, sizes: list[ObjectSize], ceilings: list[float]
    ) -> tuple[list[np.ndarray], list[float | None]]:
        """:meth:`neighbourhoods` of the K x 2 float32 ``centres`` and :meth:`floors_under` them. On a
        small scan the discs' tests are K x P matrices over the points of the square around them
        (:func:`.neighbourhoods.disc_matrix`), on which the floors are found too
        (:func:`.floor.pool_floor_heights`): the neighbourhoods overlap, and gathering their rows costs
        more. The same neighbourhoods and floors."""
        x, y, z = self.columns()
        matrix = None
        if len(x) < GRID_MIN_POINTS and len(centres) >= 2 and np.isfinite(centres).all():
            matrix = disc_matrix(x, y, centres, [NEIGHBOURHOOD_RADIUS] * len(centres))
        if matrix is None:
            nears = self.neighbourhoods(centres)
            return nears, self.floors_under(nears, centres, sizes, ceilings)
        pool, inside, distance2 = matrix
        flat = inside.reshape(-1).nonzero()[0]
        owner = flat // len(pool)
        nears = split_by_counts(pool.take(flat - owner * len(pool)), inside.sum(axis=1))
        floors = pool_floor_heights(
            self.frame.points,
            pool,
            inside,
            distance2,
            centres,
            [size.horizontal_radius for size in sizes],
            ceilings,
            outer_radius=NEIGHBOURHOOD_RADIUS,
            pool_z=z.take(pool),
        )
        return nears, self._far_floors(floors, centres, sizes, ceilings)

    def floors_under(
        self, nears: list[np.ndarray], centres: np.ndarray, sizes: list[ObjectSize], ceilings: list[float]
    ) -> list[float | None]:
        """:meth:`floor_under` of several objects (their neighbourhoods, centres K x 2, sizes, ceilings):
        the first estimate of all at once (:func:`.floor.local_floor_heights`), the far one per object."""
        if not nears:
            return []
        points = self.frame.points
        owner = np.repeat(np.arange(len(nears)), [len(near) for near in nears])
        floors = local_floor_heights(
            points,
            owner,
            centres,
            [size.horizontal_radius for size in sizes],
            ceilings,
            outer_radius=NEIGHBOURHOOD_RADIUS,
            rows=np.concatenate(nears),
            columns=self.columns(),
        )
        return self._far_floors(floors, centres, sizes, ceilings)

    def _far_floors(self, floors: list, centres: np.ndarray, sizes: list[ObjectSize], ceilings: list[float]) -> list:
        """``floors`` with the far estimate where the neighbourhood held none."""
        for k, floor in enumerate(floors):
            if floor is None:
                floors[k] = self._far_floor(centres[k], sizes[k], ceilings[k])
        return floors

    def floor_under(self, near: np.ndarray, centre_xy, size: ObjectSize, ceiling: float) -> float | None:
        """The local floor height around an object, from its neighbourhood's points.

        Far away a spinning LiDAR's rings hit the ground metres apart: when the
        neighbourhood holds no floor, a ``FAR_FLOOR_RADIUS`` one is tried.
        """
        floor = local_floor_height(
            self.frame.points[near],
            centre_xy,
            inner_radius=size.horizontal_radius,
            outer_radius=NEIGHBOURHOOD_RADIUS,
            ceiling=ceiling,
        )
        return self._far_floor(centre_xy, size, ceiling) if floor is None else floor

    def _far_floor(self, centre_xy, size: ObjectSize, ceiling: float) -> float | None:
        wide = self.neighbourhood(centre_xy, FAR_FLOOR_RADIUS)
        return local_floor_height(
            self.frame.points[wide],
            centre_xy,
            inner_radius=size.horizontal_radius,
            outer_radius=FAR_FLOOR_RADIUS,
            ceiling=ceiling,
        )

    def _growths(self, items: list[DetectionItem], seeds: dict[int, np.ndarray]) -> list[Growth]:
        """Per detection: its seeds cut at the local floor and, with ``grow``, its region growing problem
        (:func:`.region_growing.growth_problems`), the array work for all detections at once."""
        chosen = [sorted_unique(seeds.get(item.index, np.empty(0, dtype=np.int64))).astype(np.int64) for item in items]
        growths = [Growth(c) for c in chosen]
        present = [k for k, c in enumerate(chosen) if len(c)]
        if not present:
            return growths
        points = self.frame.points
        count = len(present)
        sizes = np.array([len(chosen[k]) for k in present])
        seed_all = np.concatenate([chosen[k] for k in present])
        seed_of = np.repeat(np.arange(count), sizes)
        x, y, z = self.columns()  # (the columns needed only, gathered from contiguous ones)
        seed_z = z.take(seed_all)
        centres = segment_medians((x.take(seed_all), y.take(seed_all)), seed_of, count)
        lowest = np.minimum.reduceat(seed_z, np.cumsum(sizes) - sizes).tolist()
        above = np.full(count, -np.inf, dtype=points.dtype)
        floors, nears = [], []
        for j, k in enumerate(present):
            item, centre, ceiling = items[k], centres[j], float(lowest[j]) + 0.1
            hint = self.floor_hints.get(item.index)
            if hint is not None and np.hypot(*(hint[0] - centre)) < 0.5 and (hint[2] is None or hint[2] <= ceiling):
                _, near, floor = hint  # the strategy looked at this neighbourhood already
            else:
                near = self.neighbourhood(centre)
                floor = self.floor_under(near, centre, item.size, ceiling=ceiling)
            if floor is not None:
                above[j] = floor + self.floor_clearance
            floors.append(floor)
            nears.append(near)
        cut = seed_z >= above[seed_of]
        ends = np.cumsum(np.bincount(seed_of[cut], minlength=count)).tolist()
        seed_all = seed_all[cut]
        kept = [seed_all[(ends[j - 1] if j else 0) : ends[j]] for j in range(count)]
        for j, k in enumerate(present):
            growths[k] = Growth(kept[j])
        growing = [j for j in range(count) if len(kept[j])] if self.grow else []
        if not growing:
            return growths
        grown = growth_problems(
            points,
            [kept[j] for j in growing],
            [items[present[j]].size for j in growing],
            [floors[j] for j in growing],
            [nears[j] for j in growing],
            partial(self.barriers, [items[present[j]] for j in growing], [kept[j] for j in growing]),
            radius=self.grow_radius,
            margin=self.grow_margin,
            floor_clearance=self.floor_clearance,
            ring_spacing_deg=self.ring_spacing_deg,
            # the seeds' medians found above, where the floor cut took none of them
            centres=[centres[j] if len(kept[j]) == sizes[j] else None for j in growing],
            columns=self.columns(),
        )
        for j, growth in zip(growing, grown):
            growths[present[j]] = growth
        return growths

    def barriers(
        self, items: list[DetectionItem], seeds: list[np.ndarray], indices: np.ndarray, owner: np.ndarray
    ) -> np.ndarray:
        """Per index, whether it is a barrier point of ``items[owner]``: a scan point the camera saw
        *past* or *in front of* that object.

        Barrier points project into the detection's box but lie more than ``BARRIER_GAP`` behind the
        seeds' farthest or before their nearest depth: background (the wall behind) or occluders.
        Region growing must not take them or pass through them. Only the points asked about are
        projected (:meth:`.camera_inputs.CameraProjections.project`).
        """
        barrier = np.zeros(len(indices), dtype=bool)
        by_view: dict[str, list[int]] = {}
        for k, item in enumerate(items):
            by_view.setdefault(item.view.name, []).append(k)
        for group in by_view.values():
            view = items[group[0]].view
            seed_sizes = np.array([len(seeds[k]) for k in group])
            seed_all = np.concatenate([seeds[k] for k in group])
            if len(by_view) > 1:
                asked = np.isin(owner, group).nonzero()[0]
                asked_indices = indices.take(asked)
            else:
                asked, asked_indices = np.arange(len(indices)), indices
            uv, depth, in_image = self.cameras.project(view, np.concatenate((seed_all, asked_indices)))
            seed_depth, depth, in_image, uv = (
                depth[: len(seed_all)],
                depth[len(seed_all) :],
                in_image[len(seed_all) :],
                uv[len(seed_all) :],
            )
            starts = np.cumsum(seed_sizes) - seed_sizes
            # As barrier(): the bounds in Python floats, compared in the projection's dtype.
            near = [v - BARRIER_GAP for v in np.minimum.reduceat(seed_depth, starts).tolist()]
            far = [v + BARRIER_GAP for v in np.maximum.reduceat(seed_depth, starts).tolist()]
            position = np.zeros(len(items), dtype=np.int64)
            position[group] = np.arange(len(group))
            local = position[owner[asked]]
            near = np.array(near).astype(depth.dtype)[local]
            far = np.array(far).astype(depth.dtype)[local]
            hit = in_image.nonzero()[0]
            pixels = np.floor(uv.take(hit, axis=0)).astype(np.int32)
            in_image[hit] = inside_regions(pixels, local[hit], [items[k].region for k in group])
            barrier[asked] = in_image & ((depth < near) | (depth > far))
        return barrier

    # -- motion -------------------------------------------------------------------------------------------
    def _compensated_extrinsic(self, view: CameraView, T_camera_lidar: np.ndarray) -> np.ndarray:
        """Camera at its own time <- LiDAR at the scan's time (ego-motion over the offset folded in)."""
        dt = float(view.timestamp) - float(self.frame.timestamp)
        return T_camera_lidar @ invert(self.ego.T_now_then(dt))

    def _odometry_xy(self, indices: np.ndarray) -> np.ndarray:
        centre = np.median(self.frame.points[indices], axis=0, keepdims=True)
        if self.ego.odometry is not None:
            centre = transform_points(self.ego.odometry, centre)
        return centre[0, :2].astype(np.float64)

    def object_displacement(self, view: CameraView, class_name: str, centre_lidar: np.ndarray) -> np.ndarray:
        """How far (LiDAR frame, m) the object moved from the camera's time to the scan's: ``v * dt``."""
        if not self.compensate_motion:
            return np.zeros(3)
        dt = float(self.frame.timestamp) - float(view.timestamp)
        if dt == 0:
            return np.zeros(3)
        centre = np.asarray(centre_lidar, dtype=np.float64).reshape(1, 3)
        if self.ego.odometry is not None:
            centre_odom = transform_points(self.ego.odometry, centre)[0]
            velocity = self.tracker.velocity_near(class_name, centre_odom, self.frame.timestamp)
            velocity_lidar = self.ego.odometry[:3, :3].T @ np.array([velocity[0], velocity[1], 0.0])
        else:
            velocity = self.tracker.velocity_near(class_name, centre[0], self.frame.timestamp)
            velocity_lidar = np.array([velocity[0], velocity[1], 0.0])
        return velocity_lidar * dt
