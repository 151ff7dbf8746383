"""Observer logging every stage of a run to rerun, on one ``frame`` timeline.

The entity paths and the layout (sent with the recording) are in
:mod:`dynfilter.rerun_blueprint`. What keeps a recording small (``docs/viewing.md``):
what does not change is logged once as static (view coordinates, each camera's
extrinsics and intrinsics, the true static map); the trajectory is one segment per
frame (the layout shows every segment up to the cursor), never the whole path again;
images are JPEG, depth a 16-bit PNG in ``depth_step_mm`` steps; the map is logged every
``map_every`` frames, voxel-thinned to ``map_voxel_size``, only its new voxels (``map_mode``).

``recording.rrd`` is written in the run folder; with ``spawn`` a viewer listening on
127.0.0.1 (``viewer_bind``) opens and gets the recording live, or the run warns and goes on.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from . import rerun_blueprint as paths
from .geometry import invert
from .hookspecs import hookimpl
from .outputs import RECORDING_FILE
from .pointcloud import column_max, column_min, unique_keys_first, voxel_keys
from .projection import project_points

__all__ = ["RerunLogger", "encode_jpeg", "encode_depth_png", "voxel_thin"]

log = logging.getLogger("dynfilter.rerun")

KEPT_COLOUR = (170, 170, 170)
REMOVED_COLOUR = (230, 40, 40)
REJECTED_COLOUR = (150, 150, 150)
MAP_COLOUR = (90, 140, 220)
TRAJECTORY_COLOUR = (40, 200, 90)
GT_TRAJECTORY_COLOUR = (20, 20, 20)
GATE_COLOUR = (250, 170, 0)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """An H x W x 3 uint8 RGB image as JPEG bytes."""
    import cv2

    # (OpenCV's channel swap: a copy of NumPy's reversed-channel view costs ~3x as much)
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {rgb.shape} image as JPEG")
    return data.tobytes()


def encode_depth_png(depth_m: np.ndarray, step_mm: int) -> bytes:
    """A float32 depth image in metres as a 16-bit PNG in units of ``step_mm`` millimetres
    (0: no return). A coarser step drops the noise bits that PNG cannot compress."""
    import cv2

    depth = np.asarray(depth_m)
    units = np.where(np.isfinite(depth) & (depth > 0), np.rint(depth * (1000.0 / step_mm)), 0)
    ok, data = cv2.imencode(".png", np.clip(units, 0, 65535).astype(np.uint16))
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {depth.shape} depth image as PNG")
    return data.tobytes()


def voxel_thin(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel (the first), for display; all points when ``voxel_size`` is 0."""
    points = np.asarray(points)
    if voxel_size <= 0:
        return points
    finite = np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])
    if not finite.any():
        return points
    if not finite.all():
        points = points.take(np.flatnonzero(finite), axis=0)
    cells = np.floor(points / voxel_size).astype(np.int64)
    cells -= column_min(cells)
    extent = column_max(cells) + 1
    voxels = int(extent[0]) * int(extent[1]) * int(extent[2])  # (Python ints: no int64 overflow)
    if voxels >= 1 << 62:  # a box too large for one integer per voxel (far-off points at a fine voxel)
        return points.take(np.sort(np.unique(cells, axis=0, return_index=True)[1]), axis=0)
    # One integer per voxel (row-major over the occupied box): a 1-D unique is ~10x a row-wise one.
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    return points.take(np.sort(unique_keys_first(keys, bound=voxels)[1]), axis=0)


class RerunLogger:
    def __init__(self, output_dir: Path, options: dict, *, spawn: bool = False):
        import rerun as rr

        from .viewer import spawn_viewer

        self.rr = rr
        self.options = options
        self.path = Path(output_dir) / RECORDING_FILE
        self.recording = rr.RecordingStream("dynfilter", recording_id=str(Path(output_dir).resolve()))
        sinks = [rr.FileSink(str(self.path))]
        if spawn:
            url = spawn_viewer(bind=options["viewer_bind"], port=options["viewer_port"])
            if url is not None:
                sinks.append(rr.GrpcSink(url))
        self.live = len(sinks) > 1
        self.recording.set_sinks(*sinks)
        self.frames = 0
        self._previous_index: int | None = None  # its map and observe times are not logged yet
        self._previous_position: np.ndarray | None = None
        self._previous_truth: np.ndarray | None = None
        self._static_cameras: dict[str, np.ndarray] = {}  # camera -> T_camera_lidar logged as static
        self._blueprint_sent = False
        self._shown_tracks: set[str] = set()
        self._logged_voxels = np.empty(0, dtype=np.int64)  # map voxels already in the recording (delta mode)

    def _log(self, path: str, entity, static: bool = False) -> None:
        self.rr.log(path, entity, static=static, recording=self.recording)

    @hookimpl
    def dynfilter_run_started(self, run) -> None:
        rr = self.rr
        self._log(paths.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if run.static_map is not None and len(run.static_map):
            static_map = voxel_thin(np.asarray(run.static_map, dtype=np.float32), self.options["map_voxel_size"])
            self._log(paths.GT_STATIC_MAP, rr.Points3D(static_map, colors=(60, 60, 60), radii=0.01), static=True)

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        rr = self.rr
        frame = result.frame
        if not self._blueprint_sent:
            self._send_blueprint(result)
        self._log_observer_timings(run)
        rr.set_time("frame", sequence=frame.index, recording=self.recording)
        rr.set_time("sensor_time", duration=float(frame.timestamp), recording=self.recording)
        pose = result.pose
        self._log(paths.LIDAR, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        kept, removed = result.kept, result.removal.removed
        kept_rows = np.flatnonzero(kept)
        # (rows by take: boolean and fancy indexing of an N x 3 scan cost ~4x as much)
        kept_points, removed_points = frame.points.take(kept_rows, axis=0), frame.points.take(removed, axis=0)
        self._log(
            paths.KEPT,
            rr.Points3D(voxel_thin(kept_points, self.options["scan_voxel_size"]), colors=KEPT_COLOUR, radii=0.02),
        )
        self._log(paths.REMOVED, rr.Points3D(removed_points, colors=REMOVED_COLOUR, radii=0.04))
        rejected = _rejected_detections(result)
        rejected_indices = {r.index for r in getattr(result.removal, "rejected", None) or []}
        used = [d for i, d in enumerate(result.detections) if i not in rejected_indices]
        for view in frame.cameras:
            self._log_camera(
                view,
                [(d, None) for d in used if d.camera == view.name],
                [(d, why) for d, why in rejected if getattr(d, "camera", None) == view.name],
                removed_points,
            )
        self._log_tracks(result.removal)
        self._log_trajectory(pose, frame.ground_truth)
        self._log_registration(pose, _registration_diagnostics(result))
        if self.frames % self.options["map_every"] == 0:
            self._log_map(run)
        for stage, milliseconds in result.timings_ms.items():
            self._log(f"{paths.TIMING}/{stage}", rr.Scalars(milliseconds))
        self._log(f"{paths.COUNTS}/removed_points", rr.Scalars(len(removed)))
        self._log(f"{paths.COUNTS}/kept_points", rr.Scalars(len(kept_rows)))
        self._previous_index = frame.index
        self.frames += 1

    def _send_blueprint(self, result) -> None:
        """At the first frame: the cameras (and whether they have depth) are known only then."""
        from .rerun_blueprint import debug_blueprint

        cameras = [view.name for view in result.frame.cameras]
        depth = [view.name for view in result.frame.cameras if view.depth is not None and self._depth_on]
        if not self.options["images"]:
            cameras, depth = [], []
        blueprint = debug_blueprint(
            cameras,
            depth,
            registration=bool(_registration_diagnostics(result)),
            map_delta=self.options["map_mode"] == "delta" and self.options["map_voxel_size"] > 0,
        )
        self.rr.send_blueprint(blueprint, recording=self.recording)
        self._blueprint_sent = True

    @property
    def _depth_on(self) -> bool:
        return self.options["images"] and self.options["depth"] != "off"

    def _log_observer_timings(self, run) -> None:
        """The previous frame's "map" and "observe" times: the pipeline measures them
        around all observers, this one included, so they are known one frame late."""
        if self._previous_index is None:
            return
        self.rr.set_time("frame", sequence=self._previous_index, recording=self.recording)
        for stage in ("map", "observe"):
            values = run.timings_ms.get(stage) or ()
            if len(values) >= self.frames:  # not when the previous frame's observers failed
                self._log(f"{paths.TIMING}/{stage}", self.rr.Scalars(values[self.frames - 1]))
        self._previous_index = None

    def _log_camera(self, view, detections, rejected, removed_points) -> None:
        rr = self.rr
        base = paths.camera_path(view.name)
        self._log_camera_geometry(base, view)
        if not self.options["images"]:
            return
        if self.options["image_format"] == "jpeg":
            self._log(
                f"{base}/image",
                rr.EncodedImage(
                    contents=encode_jpeg(view.image, self.options["jpeg_quality"]), media_type="image/jpeg"
                ),
            )
        else:
            self._log(f"{base}/image", rr.Image(view.image))
        if view.depth is not None and self._depth_on:
            self._log_depth(base, view)
        self._log_boxes(f"{base}/image/detections", detections, REMOVED_COLOUR)
        self._log_boxes(f"{base}/image/rejected", rejected, REJECTED_COLOUR)
        projection = project_points(removed_points, view.T_camera_lidar, view.intrinsics)
        self._log(
            f"{base}/image/removed_points",
            rr.Points2D(projection.uv[projection.in_image], colors=REMOVED_COLOUR, radii=1.5),
        )

    def _log_camera_geometry(self, base: str, view) -> None:
        """Extrinsics on ``<camera>``, the pinholes of the image and of the (subsampled)
        depth image on its children: static, once per camera, and again only if a camera's
        calibration changes (static data shadows the timeline in rerun: the newest holds)."""
        rr = self.rr
        intrinsics = view.intrinsics
        with_depth = view.depth is not None and self._depth_on
        calibration = (np.array(view.T_camera_lidar), intrinsics, with_depth)
        logged = self._static_cameras.get(view.name)
        if logged is not None and np.array_equal(logged[0], calibration[0]) and logged[1:] == calibration[1:]:
            return
        T_lidar_camera = invert(view.T_camera_lidar)
        self._log(base, rr.Transform3D(translation=T_lidar_camera[:3, 3], mat3x3=T_lidar_camera[:3, :3]), static=True)
        self._log(
            f"{base}/image",
            rr.Pinhole(
                image_from_camera=intrinsics.matrix,
                resolution=[intrinsics.width, intrinsics.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.5,
            ),
            static=True,
        )
        if with_depth:
            stride = self.options["depth_stride"]
            depth_from_image = np.diag([1.0 / stride, 1.0 / stride, 1.0])
            height, width = np.asarray(view.depth)[::stride, ::stride].shape
            # Depth pixel j is image pixel stride * j, in the same pixel convention as the image's.
            self._log(
                f"{base}/depth",
                rr.Pinhole(
                    image_from_camera=depth_from_image @ intrinsics.matrix,
                    resolution=[width, height],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.5,
                ),
                static=True,
            )
        self._static_cameras[view.name] = calibration

    def _log_depth(self, base: str, view) -> None:
        rr = self.rr
        depth = np.ascontiguousarray(
            np.asarray(view.depth)[:: self.options["depth_stride"], :: self.options["depth_stride"]]
        )
        if self.options["depth"] == "png":
            step_mm = self.options["depth_step_mm"]
            entity = rr.EncodedDepthImage(
                encode_depth_png(depth, step_mm), media_type="image/png", meter=1000.0 / step_mm
            )
        else:
            entity = rr.DepthImage(depth, meter=1.0)
        self._log(f"{base}/depth", entity)

    def _log_boxes(self, path: str, detections, colour) -> None:
        """``detections``: (detection, reason or None) pairs."""
        boxes = np.array([d.box for d, _ in detections], dtype=np.float32).reshape(-1, 4)
        labels = [_box_label(d, why) for d, why in detections]
        self._log(
            path, self.rr.Boxes2D(array=boxes, array_format=self.rr.Box2DFormat.XYXY, labels=labels, colors=colour)
        )

    def _log_tracks(self, removal) -> None:
        """The LiDAR tracks and the moving clusters (:class:`~dynfilter.types.TrackRecord`) as boxes
        with velocity arrows; a path whose last frame had boxes and this one none is cleared."""
        rr = self.rr
        for items, path in ((removal.tracks, paths.TRACKS), (removal.moving_clusters, paths.MOVING)):
            if not items:
                if path in self._shown_tracks:  # last frame's boxes are gone now
                    self._log(path, rr.Clear(recursive=False))
                    self._log(f"{path}/velocity", rr.Clear(recursive=False))
                    self._shown_tracks.discard(path)
                continue
            self._shown_tracks.add(path)
            centres = np.array([t.centroid for t in items], dtype=np.float32).reshape(-1, 3)
            sizes = np.array([t.extent for t in items], dtype=np.float32).reshape(-1, 3)
            velocity = np.array([t.velocity for t in items], dtype=np.float32).reshape(-1, 3)
            labels = [f"{t.class_name} #{t.id} {np.linalg.norm(v):.1f} m/s" for t, v in zip(items, velocity)]
            self._log(path, rr.Boxes3D(centers=centres, half_sizes=sizes / 2, labels=labels))
            self._log(f"{path}/velocity", rr.Arrows3D(origins=centres, vectors=velocity))

    def _log_trajectory(self, pose: np.ndarray, truth) -> None:
        """One segment per frame (previous position to this one): the layout shows all
        segments up to the cursor, so the recording grows by a constant per frame."""
        position = np.asarray(pose[:3, 3], dtype=np.float32)
        previous = position if self._previous_position is None else self._previous_position
        self._log(paths.TRAJECTORY, self.rr.LineStrips3D([[previous, position]], colors=TRAJECTORY_COLOUR))
        self._previous_position = position
        if truth is not None and truth.pose is not None:
            true_position = np.asarray(truth.pose[:3, 3], dtype=np.float32)
            previous = true_position if self._previous_truth is None else self._previous_truth
            self._log(
                paths.GT_TRAJECTORY, self.rr.LineStrips3D([[previous, true_position]], colors=GT_TRAJECTORY_COLOUR)
            )
            self._previous_truth = true_position

    def _log_registration(self, pose: np.ndarray, diagnostics: dict) -> None:
        """The backend's per-frame numbers as time series; a gate that fired also as a
        marker at the LiDAR position in the 3D view."""
        fired = []
        for name, value in diagnostics.items():
            if isinstance(value, (bool, np.bool_)):
                if value:
                    fired.append(name)
                value = float(value)
            if isinstance(value, (int, float, np.number)) and np.isfinite(value):
                self._log(f"{paths.REGISTRATION}/{name}", self.rr.Scalars(float(value)))
        if fired:
            self._log(
                paths.GATE, self.rr.Points3D([pose[:3, 3]], colors=GATE_COLOUR, radii=0.12, labels=[", ".join(fired)])
            )

    def _log_map(self, run) -> None:
        points = voxel_thin(np.asarray(run.current_map()), self.options["map_voxel_size"])
        if self.options["map_mode"] == "delta" and self.options["map_voxel_size"] > 0:
            # Only voxels not logged before: the layout shows every delta up to the cursor, so the
            # recording holds the mapped area once, however often it is logged.
            keys = voxel_keys(points, self.options["map_voxel_size"])
            new = ~np.isin(keys, self._logged_voxels)
            points = points[new]
            self._logged_voxels = np.union1d(self._logged_voxels, keys[new])
        self._log(paths.MAP, self.rr.Points3D(points, colors=MAP_COLOUR, radii=0.02))

    @hookimpl
    def dynfilter_run_finished(self, run, summary, interrupted) -> None:
        try:
            self._log_observer_timings(run)
            self._log_map(run)
        finally:
            try:
                self.recording.flush()
                self.rr.disconnect(recording=self.recording)
            except Exception as error:  # a live viewer gone away must not fail a run whose file is written
                if not self.live:
                    raise
                log.warning("rerun: streaming to the viewer failed at the end (%s); %s is complete", error, self.path)


def _box_label(detection, reason: str | None = None) -> str:
    label = f"{detection.class_name} {detection.score:.2f}"
    return f"{label} ({reason})" if reason else label


def _rejected_detections(result) -> list[tuple]:
    """(detection, reason) for each detection whose points were left in the scan: the removal's
    ``RemovalResult.rejected`` (``Rejection``: ``index``, ``detection``, ``reason``), and, where a
    stage reports them so, ``FrameResult.rejected_detections`` (detections, optionally with a ``reason``)."""
    found = [(r.detection, getattr(r, "reason", None)) for r in getattr(result.removal, "rejected", None) or []]
    reported = getattr(result, "rejected_detections", None)
    found += [(d, getattr(d, "reason", None)) for d in reported or []]
    return found


def _registration_diagnostics(result) -> dict:
    """The backend's per-frame diagnostics where it reports them (``FrameResult.registration``
    or ``FrameResult.diagnostics``): a mapping of name to number or bool (a gate that fired)."""
    for name in ("registration", "diagnostics"):
        value = getattr(result, name, None)
        if value is not None:
            if not isinstance(value, dict):
                value = getattr(value, "__dict__", {}) or {}
            return dict(value)
    return {}
