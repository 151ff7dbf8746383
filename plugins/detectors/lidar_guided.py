"""Detector ``lidar-guided``: YOLO on the whole image plus crops where the LiDAR sees person-sized objects.

A fixed-size model shrinks a street image so much that a person 30 m away is 15-20
model pixels tall, below what YOLOX-Nano finds; uniform tiles magnify everything,
mostly sky and road. The LiDAR says where people *can* be:

1. the scan's points in the camera's view are clustered (:mod:`dynfilter.removal.lidar_clusters`);
   clusters of person size (footprint at most ``max_footprint``, vertical extent
   ``min_extent``..``max_extent``, top at most ``max_top`` above the fitted ground,
   at least ``min_points``) are *proposals*;
2. a proposal whose person (``person_height`` tall at its range) would be at least
   ``full_pass_pixels`` tall in the full-image model input is left to the full-image
   pass; every other one gets a square crop around its projection, sized so that the
   person fills ``person_fill`` of it (never smaller than ``min_crop`` image pixels);
   a proposal whose whole person (``PERSON_WIDTH_SHARE`` of its height wide) lies inside an earlier
   crop shares it; nearest first, at most ``max_crops``;
   clusters wider than a person but of a person's height, up to ``max_group_footprint``
   (people side by side merge into one cluster), can propose one crop per piece of at most
   ``group_spacing`` along their long axis, after the person-sized ones (off by default: on
   the Argoverse frames it changed no removal and cost proposal time, docs/detectors.md);
3. all crops go to the model in **one** inference call at ``crop_input`` x
   ``crop_input`` (the model is given a dynamic batch and input size once, cached:
   :func:`.model_store.dynamic_model`; the source file stays untouched); a box found in a
   crop is kept from ``crop_score_threshold`` up, lower than the full image's
   ``score_threshold``: the LiDAR saw a person-sized object there, and the removal's LiDAR
   verification checks the shape of what the box holds;
4. crop and full-image detections are merged as tiles are (:func:`.tiling.merge_tiled`:
   fragments cut by a crop's inner edge are joined or dropped, then NMS across).

A frame without a scan (a camera-only recording) gets no crops; its full-image pass runs
the ``tiles_without_scan`` tiles instead (the ``street`` profile: 2x1).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from dynfilter.api import (
    CameraView,
    ClusterParams,
    Detection,
    Frame,
    Provider,
    cluster_scan,
    hookimpl,
    option,
    project_points,
)

from .model_store import dynamic_model, resolve_model
from .tiling import tiles_problem
from .yolo import InferenceParams, YoloDetector, YoloParams, _check_image, _View, letterbox, model_tensor

__all__ = [
    "LidarGuidedDetector",
    "LidarGuidedParams",
    "CropParams",
    "person_proposals",
    "crop_rects",
    "dynfilter_providers",
]


#: A proposal's person box (for the test "an earlier crop holds it"): ``person_px`` tall, this share of
#: it wide (arms and stride included), around the proposal's projection.
PERSON_WIDTH_SHARE = 0.5
#: ... held only if it lies this share of the crop's side inside its edges (the merge counts a box within
#: 3 % of a crop's edge as cut by it).
CROP_MARGIN = 0.05


@dataclass(frozen=True)
class CropParams:
    """Where the LiDAR proposes crops and how large they are (options of ``lidar-guided``, except the
    cluster's vertical extent and top, which are fixed)."""

    person_height: float = option(1.7, "height of the person a crop is sized for, m", min=0.5)
    person_fill: float = option(0.5, "share of the crop's side the person fills", min=0.1, max=1.0)
    min_crop: int = option(64, "smallest crop side, image pixels (limits the magnification)", min=16)
    full_pass_pixels: float = option(
        48.0,
        "proposals whose person is at least this tall in the "
        "full-image model input get no crop (the full pass finds them), pixels",
        min=0.0,
    )
    max_crops: int = option(4, "most crops per image (nearest proposals first)", min=0)
    min_range: float = option(3.0, "LiDAR clusters nearer than this are not proposals, m", min=0.0)
    max_range: float = option(60.0, "LiDAR clusters farther than this are not proposals, m", min=1.0)
    max_footprint: float = option(1.2, "largest horizontal extent of a proposal cluster, m", min=0.1)
    max_group_footprint: float = option(
        0.0,
        "clusters wider than max_footprint up to this, of a person's height, are a group (people side by side "
        "merge into one cluster): one proposal per piece of at most group_spacing along their long axis, m "
        "(0: no groups)",
        min=0.0,
    )
    group_spacing: float = option(
        2.0,
        "longest piece of a group one proposal stands for (a crop is person_height / person_fill wide "
        "at the group's range), m",
        min=0.1,
    )
    min_extent: float = 0.3
    max_extent: float = 2.2
    max_top: float = 2.5
    min_points: int = option(3, "fewest points of a proposal cluster", min=1)


@dataclass(frozen=True)
class LidarGuidedParams(InferenceParams, CropParams):
    model: str = option(
        "yolox-nano",
        "a known model name or an .onnx path (given a dynamic batch and "
        "input size once, cached; the file itself is never changed)",
    )
    input_size: int = option(416, "full-image model input size", min=32)
    crop_input: int = option(192, "model input size of each crop (multiple of 32)", min=32)
    crop_score_threshold: float = option(
        0.15,
        "least score of a box found in a crop (the LiDAR proposed a person-sized object there; "
        "the removal's LiDAR verification checks its shape)",
        min=0.0,
        max=1.0,
    )
    tiles_without_scan: str = option(
        "none",
        "tiles of the full-image pass for a frame without a LiDAR scan (a camera-only recording: no crops "
        "can be proposed): none, band or COLSxROWS as the yolo detector's tiles",
        check=tiles_problem,
    )


def person_proposals(frame: Frame, view: CameraView, params: CropParams) -> np.ndarray:
    """K x 3 (LiDAR frame) centres of person-sized clusters in the camera's view, nearest first.

    The centre is at the cluster's x/y and the middle of its vertical extent.
    """
    points = frame.points
    subset = points.take(np.flatnonzero(_in_view(points, view, params.max_range)), axis=0)
    if len(subset) == 0:
        return np.empty((0, 3))
    clusters = cluster_scan(
        subset,
        ClusterParams(
            min_range=params.min_range, max_range=params.max_range, ground_radius=15.0, max_height=params.max_top + 0.5
        ),
    )
    if len(clusters) == 0:
        return np.empty((0, 3))
    extent = clusters.extent
    with np.errstate(invalid="ignore"):  # clusters wider than 3 m have no z bounds (nan): never people
        upright = (
            (clusters.counts >= params.min_points)
            & (extent[:, 2] >= params.min_extent)
            & (extent[:, 2] <= params.max_extent)
            & (clusters.top <= params.max_top)
        )
    footprint = clusters.footprint
    person = upright & (footprint <= params.max_footprint)
    centres = clusters.centroid[person].copy()
    centres[:, 2] = 0.5 * (clusters.minimum[person, 2] + clusters.maximum[person, 2])
    group = np.flatnonzero(upright & (footprint > params.max_footprint) & (footprint <= params.max_group_footprint))
    along = [_along_group(subset, clusters, k, params.group_spacing) for k in group]
    groups = np.concatenate(along) if along else np.empty((0, 3))
    # People first, then groups (a car seen from behind is as wide and as tall as two people), each nearest first.
    return np.concatenate([_nearest_first(centres), _nearest_first(groups)])


def _nearest_first(centres: np.ndarray) -> np.ndarray:
    return centres[np.argsort(np.linalg.norm(centres[:, :2], axis=1), kind="stable")]


def _along_group(points: np.ndarray, clusters, k: int, spacing: float) -> np.ndarray:
    """Proposals at the middles of pieces at most ``spacing`` long along cluster ``k``'s long horizontal
    (principal) axis, at the middle of its vertical extent. People side by side merge into one cluster
    wider than a person (the sidewalk groups at 30 m on Argoverse); a crop sized for one person
    (3.4 m wide at the defaults) holds a piece of 2 m with margins."""
    xy = points[clusters.members(k), :2].astype(np.float64)
    middle = 0.5 * (clusters.minimum[k, 2] + clusters.maximum[k, 2])
    if len(xy) < 2:
        return np.array([[*clusters.centroid[k, :2], middle]])
    mean = xy.mean(axis=0)
    axis = np.linalg.svd(xy - mean, full_matrices=False)[2][0]
    along = (xy - mean) @ axis
    low, high = float(along.min()), float(along.max())
    count = max(1, int(np.ceil((high - low) / spacing)))  # pieces at most `spacing` long, one proposal each
    offsets = low + (np.arange(count) + 0.5) * (high - low) / count
    at = mean + offsets[:, None] * axis
    return np.column_stack([at, np.full(count, middle)])


def _in_view(points: np.ndarray, view: CameraView, max_range: float) -> np.ndarray:
    """Bool mask of the points projecting into the image within ``max_range`` of the camera.

    In float32 on the points in front of the camera only: the whole scan's full projection
    (float64, every pixel kept) costs more than an inference on a 2-core machine.
    """
    T = np.asarray(view.T_camera_lidar, dtype=np.float32)
    depth = points @ T[2, :3] + T[2, 3]
    front = np.flatnonzero((depth > 0.5) & (depth < max_range))
    camera = points.take(front, axis=0) @ T[:3, :3].T + T[:3, 3]  # (take: 4x cheaper than points[front])
    k = view.intrinsics
    u = k.fx * camera[:, 0] / camera[:, 2] + k.cx
    v = k.fy * camera[:, 1] / camera[:, 2] + k.cy
    mask = np.zeros(len(points), dtype=bool)
    mask[front[(u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)]] = True
    return mask


def crop_rects(
    view: CameraView, centres: np.ndarray, params: CropParams, full_scale: float
) -> list[tuple[int, int, int, int]]:
    """Square crops (x0 y0 x1 y1, image pixels) for the proposals the full-image pass would miss.

    ``full_scale``: model input pixels per image pixel in the full-image pass.
    """
    if len(centres) == 0:
        return []
    intrinsics = view.intrinsics
    projection = project_points(centres.astype(np.float32), view.T_camera_lidar, intrinsics)
    width, height = intrinsics.width, intrinsics.height
    rects: list[tuple[int, int, int, int]] = []
    for k in np.flatnonzero(projection.in_image):
        depth = float(projection.depth[k])
        person_px = intrinsics.fy * params.person_height / depth
        if person_px * full_scale >= params.full_pass_pixels:
            continue
        u, v = projection.uv[k]
        # An earlier crop holds this proposal only if it holds the person whole: a person it cuts at an
        # edge is missed or dropped as a fragment (a sidewalk group's crop ends at the next person's arm).
        half_width, half_height = 0.5 * PERSON_WIDTH_SHARE * person_px, 0.5 * person_px
        if any(
            x0 + CROP_MARGIN * (x1 - x0) <= u - half_width
            and u + half_width <= x1 - CROP_MARGIN * (x1 - x0)
            and y0 + CROP_MARGIN * (y1 - y0) <= v - half_height
            and v + half_height <= y1 - CROP_MARGIN * (y1 - y0)
            for x0, y0, x1, y1 in rects
        ):
            continue
        side = int(min(max(params.min_crop, person_px / params.person_fill), width, height))
        x0 = int(np.clip(round(u - side / 2), 0, width - side))
        y0 = int(np.clip(round(v - side / 2), 0, height - side))
        rects.append((x0, y0, x0 + side, y0 + side))
        if len(rects) >= params.max_crops:
            break
    return rects


class LidarGuidedDetector(YoloDetector):
    """:class:`YoloDetector` on the whole image plus LiDAR-proposed crops, batched in one call."""

    def __init__(self, params: LidarGuidedParams | None = None):
        p = params or LidarGuidedParams()
        source = resolve_model(p.model)
        self.source_model = source
        path = dynamic_model(source)
        inference = {f.name: getattr(p, f.name) for f in dataclasses.fields(InferenceParams)}
        super().__init__(YoloParams(model=str(path), input_size=p.input_size, tiles=p.tiles_without_scan, **inference))
        if self.batch_size is not None:
            raise RuntimeError(f"model {path}: the batch dimension is still fixed")  # dynamic_model's contract
        self.crop_input = int(p.crop_input)
        self.crop_score_threshold = float(p.crop_score_threshold)
        self.crops = p  # a CropParams
        self.source_sha256 = self.session.get_modelmeta().custom_metadata_map.get("dynfilter.source_sha256")
        self.last_crops: dict[str, list[tuple[int, int, int, int]]] = {}

    def detect(self, frame: Frame) -> list[Detection]:
        started = time.perf_counter()
        full_views, crop_views, crops = [], [], {}
        # Without a scan no crop can be proposed: the full-image pass runs the tiles_without_scan tiles
        # (a camera-only recording); with one, it runs untiled and the crops go where the LiDAR says.
        scanless = frame.points is None or len(frame.points) == 0
        for index, view in enumerate(frame.cameras):
            _check_image(view.image, view.name)
            full_views.extend(self._views(index, view.image, tiled=scanless))
            height, width = view.image.shape[:2]
            scale = min(self.input_height / height, self.input_width / width)
            rects = crop_rects(view, person_proposals(frame, view, self.crops), self.crops, scale)
            crops[view.name] = rects
            crop_views.extend(self._crop_view(index, view.image, rect) for rect in rects)
        proposed = time.perf_counter()
        outputs = self._infer_views(full_views)  # one call per input size (band tiles run smaller)
        crop_outputs = self._infer(np.stack([v.tensor for v in crop_views]) if crop_views else None)
        inferred = time.perf_counter()
        found: list[list] = [[] for _ in frame.cameras]
        for view, output in zip(full_views, outputs):
            found[view.camera_index].append((view, *self._candidates(output, view)))
        for view, output in zip(crop_views, crop_outputs):
            found[view.camera_index].append((view, *self._candidates(output, view, self.crop_score_threshold)))
        results = [d for i, view in enumerate(frame.cameras) for d in self._finish(view.image, view.name, found[i])]
        self.last_crops = crops
        self.last_timings_ms = {
            "proposals": (proposed - started) * 1e3,
            "inference": (inferred - proposed) * 1e3,
            "postprocess": (time.perf_counter() - inferred) * 1e3,
            "views": float(len(full_views) + len(crop_views)),
            "crops": float(len(crop_views)),
        }
        return results

    def _crop_view(self, camera_index: int, image: np.ndarray, rect) -> _View:
        x0, y0, x1, y1 = rect
        canvas, box = letterbox(image[y0:y1, x0:x1], self.crop_input, self.crop_input, centred=self.layout.centred)
        return _View(camera_index, rect, model_tensor(canvas, self.layout), box)

    def describe(self) -> str:
        return (
            f"{super().describe()} (frames without a scan only); LiDAR-proposed crops at "
            f"{self.crop_input}x{self.crop_input}, at most "
            f"{self.crops.max_crops}; source {self.source_model} (SHA-256 {self.source_sha256})"
        )


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "YOLO on the whole image plus crops around person-sized LiDAR clusters (far people), batched in one call"


@hookimpl
def dynfilter_providers() -> list[Provider]:
    """The detector ``lidar-guided``: its factory, description and options."""
    return [Provider("detector", "lidar-guided", LidarGuidedDetector, DESCRIPTION, LidarGuidedParams)]
