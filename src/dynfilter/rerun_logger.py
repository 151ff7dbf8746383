"""Observer logging every stage of a run to rerun, on one ``frame`` timeline.

Entities (the 3D view is the map frame, z up)::

    world/lidar                      the LiDAR pose (Transform3D)
    world/lidar/scan/kept            kept points
    world/lidar/scan/removed         removed points (red)
    world/lidar/tracks               LiDAR tracks, when tracking is on (boxes + velocity arrows)
    world/lidar/<camera>             camera pose and pinhole
    world/lidar/<camera>/image       colour image, with .../detections boxes
    world/lidar/<camera>/depth       depth image
    world/map                        the map (every ``map_every`` frames)
    world/trajectory                 the trajectory so far
    timing/<stage>                   milliseconds per stage, as in summary.json: read, detect,
                                     remove, register, map (getting the map out of the backend)
                                     and observe (the observers: files, metrics, this logging);
                                     map and observe are logged once the frame's observers are done

``recording.rrd`` is written in the run folder; with ``spawn`` the viewer opens live too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .geometry import invert
from .hookspecs import hookimpl
from .outputs import RECORDING_FILE

__all__ = ["RerunLogger"]

KEPT_COLOUR = (170, 170, 170)
REMOVED_COLOUR = (230, 40, 40)
MAP_COLOUR = (90, 140, 220)
TRAJECTORY_COLOUR = (40, 200, 90)


class RerunLogger:
    def __init__(self, output_dir: Path, options: dict, *, spawn: bool = False):
        import rerun as rr

        self.rr = rr
        self.options = options
        self.path = Path(output_dir) / RECORDING_FILE
        self.recording = rr.RecordingStream("dynfilter", recording_id=str(Path(output_dir).resolve()))
        sinks = [rr.FileSink(str(self.path))]
        if spawn:
            rr.spawn(connect=False, recording=self.recording)
            sinks.append(rr.GrpcSink())
        self.recording.set_sinks(*sinks)
        self.positions: list[np.ndarray] = []
        self.frames = 0
        self._previous_index: int | None = None  # its map and observe times are not logged yet

    def _log(self, path: str, entity, static: bool = False) -> None:
        self.rr.log(path, entity, static=static, recording=self.recording)

    @hookimpl
    def dynfilter_run_started(self, run) -> None:
        rr = self.rr
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if run.static_map is not None and len(run.static_map):
            step = max(1, len(run.static_map) // 200_000)
            self._log("world/ground_truth/static_map",
                      rr.Points3D(run.static_map[::step], colors=(60, 60, 60), radii=0.01), static=True)

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        rr = self.rr
        frame = result.frame
        self._log_observer_timings(run)
        rr.set_time("frame", sequence=frame.index, recording=self.recording)
        rr.set_time("sensor_time", duration=float(frame.timestamp), recording=self.recording)
        pose = result.pose
        self._log("world/lidar", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        kept = result.kept
        self._log("world/lidar/scan/kept", rr.Points3D(frame.points[kept], colors=KEPT_COLOUR, radii=0.02))
        self._log("world/lidar/scan/removed",
                  rr.Points3D(frame.points[result.removal.removed], colors=REMOVED_COLOUR, radii=0.04))
        for view in frame.cameras:
            self._log_camera(view, [d for d in result.detections if d.camera == view.name])
        self._log_tracks(result.removal.extra)
        self.positions.append(pose[:3, 3].copy())
        self._log("world/trajectory", rr.LineStrips3D([np.array(self.positions)], colors=TRAJECTORY_COLOUR))
        if self.frames % self.options["map_every"] == 0:
            self._log_map(run)
        for stage, milliseconds in result.timings_ms.items():
            self._log(f"timing/{stage}", rr.Scalars(milliseconds))
        self._previous_index = frame.index
        self.frames += 1

    def _log_observer_timings(self, run) -> None:
        """The previous frame's "map" and "observe" times: the pipeline measures them
        around all observers, this one included, so they are known one frame late."""
        if self._previous_index is None:
            return
        self.rr.set_time("frame", sequence=self._previous_index, recording=self.recording)
        for stage in ("map", "observe"):
            values = run.timings_ms.get(stage) or ()
            if len(values) >= self.frames:  # not when the previous frame's observers failed
                self._log(f"timing/{stage}", self.rr.Scalars(values[self.frames - 1]))
        self._previous_index = None

    def _log_camera(self, view, detections) -> None:
        rr = self.rr
        base = f"world/lidar/{view.name}"
        T_lidar_camera = invert(view.T_camera_lidar)
        self._log(base, rr.Transform3D(translation=T_lidar_camera[:3, 3], mat3x3=T_lidar_camera[:3, :3]))
        intrinsics = view.intrinsics
        self._log(base, rr.Pinhole(image_from_camera=intrinsics.matrix,
                                   resolution=[intrinsics.width, intrinsics.height],
                                   camera_xyz=rr.ViewCoordinates.RDF))
        if self.options["images"]:
            self._log(f"{base}/image", rr.Image(view.image))
            if view.depth is not None:
                self._log(f"{base}/depth", rr.DepthImage(view.depth, meter=1.0))
        boxes = np.array([d.box for d in detections], dtype=np.float32).reshape(-1, 4)
        labels = [f"{d.class_name} {d.score:.2f}" for d in detections]
        self._log(f"{base}/image/detections",
                  rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY, labels=labels,
                             colors=REMOVED_COLOUR))

    def _log_tracks(self, extra: dict) -> None:
        rr = self.rr
        for key in ("tracks", "moving_clusters"):
            items = [t for t in extra.get(key) or [] if isinstance(t, dict) and "centroid" in t]
            if not items:
                continue
            centres = np.array([t["centroid"] for t in items], dtype=np.float32).reshape(-1, 3)
            sizes = np.array([t.get("extent", (0.5, 0.5, 1.8)) for t in items], dtype=np.float32).reshape(-1, 3)
            velocity = np.array([t.get("velocity", (0, 0, 0)) for t in items], dtype=np.float32).reshape(-1, 3)
            labels = [f"{t.get('class_name', 'object')} #{t.get('id', '?')}" for t in items]
            self._log(f"world/lidar/{key}", rr.Boxes3D(centers=centres, half_sizes=sizes / 2, labels=labels))
            self._log(f"world/lidar/{key}/velocity", rr.Arrows3D(origins=centres, vectors=velocity))

    def _log_map(self, run) -> None:
        self._log("world/map", self.rr.Points3D(run.current_map(), colors=MAP_COLOUR, radii=0.02))

    @hookimpl
    def dynfilter_run_finished(self, run, summary, interrupted) -> None:
        try:
            self._log_observer_timings(run)
            self._log_map(run)
        finally:
            self.recording.flush()
            self.rr.disconnect(recording=self.recording)
