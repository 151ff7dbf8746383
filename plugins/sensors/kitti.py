"""Sensor ``kitti``: KITTI-style folders (odometry, object, tracking-style calibration, raw).

Layouts recognised under ``path``:

* object / odometry: ``velodyne/NNNNNN.bin``, ``image_2/NNNNNN.png``, optional
  ``depth_2/NNNNNN.png`` (16-bit, millimetres along the optical axis, registered to
  ``image_2``), calibration as one ``calib.txt`` (odometry: ``P0``-``P3``, ``Tr``;
  tracking: ``P2``, ``R0_rect``, ``Tr_velo_to_cam``) or per frame ``calib/NNNNNN.txt``,
  optional ``label_2/NNNNNN.txt``, ``times.txt``, ``poses.txt``, ``odometry.txt``;
* raw: ``velodyne_points/data/*.bin``, ``image_02/data/*.png``, ``calib.txt`` (or the
  raw ``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt``, here or one folder up),
  optional ``velodyne_points/timestamps.txt``;
* tracking (with ``sequence = "SSSS"``): ``velodyne/SSSS/``, ``image_02/SSSS/``,
  ``calib/SSSS.txt``, ``label_02/SSSS.txt`` (instance id = track id + 1, stable over frames).

``poses.txt`` and ``odometry.txt`` follow the KITTI odometry convention (camera 0 in
camera 0 of the first frame); they become ``T_map_lidar`` ground truth and the
``T_odom_lidar`` wheel odometry through ``Tr``, with the LiDAR of frame 0 as origin.
Person labels (``Pedestrian``, ``Person_sitting``, ``Cyclist``, any case) give per-point
ground truth by points-in-box and, where their 2D box is not degenerate, ground-truth
detections.

PNG images are decoded when first used (``decode_images = "on-demand"``, see
``lazy_images.py``): a run that never looks at them does not decode them; once any
frame's image is used, frames are decoded as they are read (in the read-ahead thread).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from dynfilter.api import (
    GROUND_ROBOT,
    STATIC_ID,
    CameraIntrinsics,
    CameraView,
    CorruptFrame,
    Detection,
    Frame,
    GroundTruth,
    InputError,
    Provider,
    RecordedFrames,
    frame_reader,
    hookimpl,
    option,
    present_file,
    readable_file,
    transform_points,
)

from .kitti_formats import (
    PERSON_CLASSES,
    KittiCalibration,
    ObjectLabel,
    label_points_in_boxes,
    lidar_poses_from_camera_poses,
    read_calibration,
    read_object_labels,
    read_poses,
    read_raw_timestamps,
    read_times,
    read_tracking_labels,
    read_velodyne_bin,
)
from .kitti_layout import KittiLayout, find_layout, read_raw_calibration
from .lazy_images import PNG_GREYSCALE, DecodeDemand, LazyCameraView, png_header, png_size

__all__ = ["KittiSensor", "KittiParams", "KittiLayout", "find_layout", "open_kitti_path"]

log = logging.getLogger("dynfilter.sensors")


def _stems(folder: Path, suffix: str) -> list[str]:
    return sorted(p.stem for p in folder.iterdir() if p.suffix.lower() == suffix and p.is_file())


def _describe_difference(expected: list[str], found: list[str]) -> str:
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    parts = []
    if missing:
        parts.append(f"missing {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
    if extra:
        parts.append(f"without a scan: {', '.join(extra[:5])}{' ...' if len(extra) > 5 else ''}")
    return "; ".join(parts)


@dataclass(frozen=True)
class KittiParams:
    path: Path = option(
        None, "the KITTI folder (with velodyne/ or velodyne_points/data/)", required=True, must_exist=True
    )
    camera_name: str = option("front", "name given to the image_2 camera in frames and detections")
    frame_period: float = option(0.1, "seconds between frames when there is no times.txt", min=0.0)
    images: bool = option(True, "load image_2 (and depth_2) with each scan")
    depth_scale: float = option(0.001, "metres per unit of the 16-bit depth_2 PNGs", min=0.0)
    person_classes: list[str] = option(list(PERSON_CLASSES), "label classes that are people (case-insensitive)")
    sequence: str = option(
        "", 'tracking layout: the sequence (e.g. "0016") under velodyne/, image_02/, calib/, label_02/'
    )
    box_origin: Literal["bottom", "centre"] = option(
        "bottom",
        "where a label's 3D location sits on its box: KITTI's bottom centre, or the box's centre (what "
        "some converters write, e.g. the Argoverse frames in KITTI layout: docs/detectors.md)",
    )
    decode_images: Literal["on-demand", "eager"] = option(
        "on-demand",
        "PNGs: decoded when first used (on-demand; once any frame's "
        "image is used, decoded with each frame in the read-ahead thread) or always with each frame",
    )


class KittiSensor(RecordedFrames):
    """Frames from a KITTI-style folder, read lazily one frame at a time (a recorded sensor).

    A scan whose depth_2 PNG is missing while other scans have theirs is read without depth,
    with a warning in ``frame.warnings`` (so counted in ``summary.json``): its colour image
    and LiDAR scan are still usable, and a missing file is never silent.
    """

    def __init__(self, params: KittiParams):
        path, sequence, frame_period = params.path, params.sequence, params.frame_period
        root = Path(path)
        if not root.is_dir():
            raise InputError(f"{root}: expected a KITTI folder (with velodyne/ or velodyne_points/data/)")
        layout = find_layout(root, sequence)
        if layout is None and sequence:
            raise InputError(
                f"{root}: no LiDAR scans for sequence {sequence!r}: expected velodyne/{sequence}/"
                f"NNNNNN.bin (found: {', '.join(sorted(p.name for p in root.iterdir())) or 'nothing'})"
            )
        if layout is None:
            raise InputError(
                f"{root}: not a KITTI folder with LiDAR scans: expected velodyne/NNNNNN.bin or "
                f"velodyne_points/data/*.bin (found: "
                f"{', '.join(sorted(p.name for p in root.iterdir())) or 'nothing'})"
            )
        self.layout = layout
        self.camera_name = params.camera_name
        self.depth_scale = float(params.depth_scale)
        self.person_classes = tuple(params.person_classes)
        self.box_origin = params.box_origin
        self.decode_images = params.decode_images
        #: Set when any frame's image or depth has been used: from then on frames are decoded when read.
        self._decode_demand = DecodeDemand()

        self.stems = _stems(layout.scans, ".bin")
        if not self.stems:
            raise InputError(f"{layout.scans}: no .bin scans (expected float32 x y z intensity records)")

        self.image_paths: list[Path] | None = None
        if params.images and layout.images is not None:
            self.image_paths = self._matching_files(layout.images, (".png", ".jpg"), "image")
        self.depth_paths: list[Path | None] | None = None
        if self.image_paths is not None and layout.depth is not None:
            self.depth_paths = [layout.depth / f"{stem}.png" for stem in self.stems]
            self.depth_paths = [p if p.is_file() else None for p in self.depth_paths]

        self.calibrations = self._read_calibrations()
        # One calibration for the whole sequence is for one image size: that of the first image (from
        # its PNG header: a first image damaged behind it is that frame's corrupt frame, not the recording's).
        self.image_size: tuple[int, int] | None = None
        if self.image_paths is not None:
            self.image_size = png_size(self.image_paths[0]) or _image_size(self.image_paths[0])
            self._check_principal_point(self.calibrations[0], self.image_size, self.image_paths[0])
        self.timestamps = self._read_timestamps(frame_period)
        T_cam0_velo = self.calibrations[0].T_cam0_velo
        self.poses = self._read_pose_file(layout.poses, T_cam0_velo)
        self.odometry = self._read_pose_file(layout.odometry, T_cam0_velo)
        self.platform = GROUND_ROBOT if self.odometry is not None else None  # wheel odometry: a ground robot
        # Tracking labels: one file for the sequence, track ids stable across frames.
        self.tracking_labels = None if layout.tracking_labels is None else read_tracking_labels(layout.tracking_labels)

    # -- construction-time checks: everything that would fail for every frame fails here ------

    def _matching_files(self, folder: Path, suffixes: tuple[str, ...], what: str) -> list[Path]:
        # (a FIFO, a socket or a folder with a scan's name: named here, not counted as missing)
        files = {p.stem: readable_file(p, what) for p in sorted(folder.iterdir()) if p.suffix.lower() in suffixes}
        if sorted(files) != self.stems:
            raise InputError(
                f"{folder}: {len(files)} {what} files for {len(self.stems)} scans in "
                f"{self.layout.scans} ({_describe_difference(self.stems, sorted(files))}); "
                f"expected one {what} per scan with the same number"
            )
        return [files[stem] for stem in self.stems]

    def _read_calibrations(self) -> list[KittiCalibration]:
        layout = self.layout
        if layout.calib_folder is not None and layout.calib_file is None:
            paths = [layout.calib_folder / f"{stem}.txt" for stem in self.stems]
            missing = [p.name for p in paths if not present_file(p, "a KITTI calibration (P0-P3, Tr)")]
            if missing:
                raise InputError(
                    f"{layout.calib_folder}: no calibration for {len(missing)} scans "
                    f"({', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}); "
                    f"expected calib/NNNNNN.txt per scan or one calib.txt"
                )
            return [read_calibration(p) for p in paths]
        if layout.calib_file is not None:
            calibration = read_calibration(layout.calib_file)
        else:
            calibration = read_raw_calibration(layout.root)
            if calibration is None:
                raise InputError(
                    f"{layout.root}: no calibration: expected calib.txt (P2 and Tr or "
                    f"Tr_velo_to_cam), calib/NNNNNN.txt, or calib_cam_to_cam.txt + "
                    f"calib_velo_to_cam.txt"
                )
        return [calibration] * len(self.stems)

    @staticmethod
    def _check_principal_point(calibration: KittiCalibration, size: tuple[int, int], image: Path) -> None:
        """P2's principal point must lie in the image: else the calibration is for another image size."""
        width, height = size
        if not (0.0 <= calibration.cx <= width and 0.0 <= calibration.cy <= height):
            raise InputError(
                f"{calibration.source}: calibration 'P2' has its principal point at "
                f"({calibration.cx:g}, {calibration.cy:g}), outside the {width}x{height} image "
                f"{image}; expected the intrinsics of this image size"
            )

    def _read_timestamps(self, frame_period: float) -> np.ndarray:
        for path, reader in ((self.layout.times, read_times), (self.layout.raw_timestamps, read_raw_timestamps)):
            if path is not None:
                times = reader(path)
                if len(times) != len(self.stems):
                    raise InputError(
                        f"{path}: {len(times)} timestamps for {len(self.stems)} scans; expected one per scan"
                    )
                return times
        return np.arange(len(self.stems), dtype=np.float64) * float(frame_period)

    def _read_pose_file(self, path: Path | None, T_cam0_velo: np.ndarray) -> np.ndarray | None:
        if path is None:
            return None
        camera_poses = read_poses(path)
        if len(camera_poses) != len(self.stems):
            raise InputError(
                f"{path}: {len(camera_poses)} poses for {len(self.stems)} scans; expected one 3 x 4 pose per scan"
            )
        return lidar_poses_from_camera_poses(camera_poses, T_cam0_velo)

    # -- the Sensor interface ------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.stems)

    @frame_reader
    def read(self, index: int) -> Frame:
        """Frame ``index`` (position in the sorted scan list); CorruptFrame when it cannot be read."""
        stem = self.stems[index]
        points, intensity = read_velodyne_bin(self.layout.scans / f"{stem}.bin")
        calibration = self.calibrations[index]
        timestamp = float(self.timestamps[index])
        cameras = []
        if self.image_paths is not None:
            cameras.append(self._camera_view(index, calibration, timestamp))
        frame = Frame(
            index=index,
            timestamp=timestamp,
            points=points,
            cameras=cameras,
            intensity=intensity,
            odometry=None if self.odometry is None else self.odometry[index].copy(),
        )
        try:
            frame.ground_truth = self._ground_truth(index, stem, points, calibration, cameras)
        except InputError as error:  # labels are for evaluation: a damaged file must not cost the scan
            frame.ground_truth = None if self.poses is None else GroundTruth(pose=self.poses[index].copy())
            frame.warnings.append(f"{error}; the frame is read without its ground-truth labels")
        if self.depth_paths is not None and self.depth_paths[index] is None:
            frame.warnings.append(
                f"{self.layout.depth / (stem + '.png')}: no depth image for this scan (other scans have one); "
                f"the frame has no depth"
            )
        return frame

    def _camera_view(self, index: int, calibration: KittiCalibration, timestamp: float) -> CameraView:
        path = self.image_paths[index]
        size = None
        if self.decode_images == "on-demand" and not self._decode_demand.wanted:
            size = png_size(path)  # None: not a PNG, decoded now
            depth_path = None if self.depth_paths is None else self.depth_paths[index]
            if size is not None and depth_path is not None:
                # What decoding would check about the depth PNG, from its header (a bad one: decoded now,
                # so that the frame is reported as corrupt when it is read).
                header = png_header(depth_path)
                if header is None or header[2:] != (16, PNG_GREYSCALE) or header[:2] != size:
                    size = None
        image = depth = None
        if size is None:
            image, depth = self._decode_camera(index)
            size = image.shape[1], image.shape[0]
        width, height = size
        shared_calibration = self.layout.calib_folder is None or self.layout.calib_file is not None
        if shared_calibration and (width, height) != self.image_size:
            first_width, first_height = self.image_size
            raise InputError(
                f"{path}: image is {width}x{height}, expected {first_width}x{first_height} like "
                f"{self.image_paths[0].name} (the calibration's P2 is for one image size)"
            )
        self._check_principal_point(calibration, (width, height), path)
        intrinsics = CameraIntrinsics(width, height, calibration.fx, calibration.fy, calibration.cx, calibration.cy)
        fields = dict(
            name=self.camera_name,
            intrinsics=intrinsics,
            T_camera_lidar=calibration.T_camera_lidar.copy(),
            timestamp=timestamp,
        )
        if image is None:  # nothing has used an image yet: decode when something does
            return LazyCameraView(
                **fields,
                decode=functools.partial(self._decode_later, index, (width, height)),
                demand=self._decode_demand,
            )
        return CameraView(image=image, depth=depth, **fields)

    def _decode_later(self, index: int, expected_size: tuple[int, int]):
        """A lazy view's decode, when the run first uses its images: a damaged file makes the frame
        corrupt (skipped or fatal by ``[pipeline] on_corrupt_frame``), as when decoded with the read."""
        try:
            return self._decode_camera(index, expected_size)
        except InputError as error:
            raise CorruptFrame(str(error), index=index) from error

    def _decode_camera(self, index: int, expected_size: tuple[int, int] | None = None):
        """(RGB image, depth in metres or None) of frame ``index``; InputError naming a bad file."""
        path = self.image_paths[index]
        image = _read_rgb(path)
        if image is None:
            raise InputError(f"{path}: cannot decode the image (expected a PNG or JPEG)")
        height, width = image.shape[:2]
        if expected_size is not None and (width, height) != expected_size:
            raise InputError(
                f"{path}: decodes to {width}x{height}, its header says "
                f"{expected_size[0]}x{expected_size[1]} (corrupt PNG)"
            )
        depth = None
        if self.depth_paths is not None and self.depth_paths[index] is not None:
            depth_path = self.depth_paths[index]
            raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
                raise InputError(f"{depth_path}: expected a single-channel 16-bit PNG (depth in millimetres)")
            if raw.shape != (height, width):
                raise InputError(
                    f"{depth_path}: depth is {raw.shape[1]}x{raw.shape[0]}, its image "
                    f"{path.name} is {width}x{height}; expected the same size"
                )
            depth = raw.astype(np.float32) * np.float32(self.depth_scale)
        return image, depth

    def _ground_truth(
        self, index: int, stem: str, points: np.ndarray, calibration: KittiCalibration, cameras: list[CameraView]
    ) -> GroundTruth | None:
        labels_path = None if self.layout.labels is None else self.layout.labels / f"{stem}.txt"
        has_labels = (labels_path is not None and labels_path.is_file()) or self.tracking_labels is not None
        pose = None if self.poses is None else self.poses[index].copy()
        if pose is None and not has_labels:
            return None
        truth = GroundTruth(pose=pose)
        if not has_labels:
            return truth
        if self.tracking_labels is not None:
            labels = self.tracking_labels.get(int(stem), [])
        else:
            labels = read_object_labels(labels_path)
        people = [label for label in labels if label.is_person(self.person_classes)]
        # Instance ids: the track id + 1 for tracking labels (stable over frames), else the label's rank.
        numbered = [
            ((label.track_id + 1) if label.track_id is not None and label.track_id >= 0 else rank, label)
            for rank, label in enumerate(people, start=1)
        ]
        detections: list[Detection] = []
        for instance_id, label in numbered:
            truth.instance_classes[instance_id] = "person"
            if cameras and label.has_valid_box_2d:
                detections.append(_clipped_detection(cameras[0], label, instance_id))
        # All boxes at once; a point in two overlapping boxes keeps the first box's id.
        boxes = [(i, label.bottom_centred(self.box_origin)) for i, label in numbered if label.has_valid_box_3d]
        points_rect = transform_points(calibration.T_cam0_velo, points) if boxes else points[:0]
        truth.point_instance_ids = (
            label_points_in_boxes(points_rect, boxes, STATIC_ID)
            if boxes
            else np.full(len(points), STATIC_ID, dtype=np.int32)
        )
        truth.detections = detections if cameras else None
        return truth


def _read_rgb(path: Path) -> np.ndarray | None:
    """H x W x 3 uint8 RGB, decoded straight to RGB where OpenCV can (no BGR copy to convert)."""
    if _IMREAD_RGB is not None:
        return cv2.imread(str(path), _IMREAD_RGB)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV >= 4.10


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file; InputError when it cannot be decoded."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{path}: cannot decode the image (expected a PNG or JPEG)")
    return image.shape[1], image.shape[0]


def _clipped_detection(view: CameraView, label: ObjectLabel, instance_id: int) -> Detection:
    x1, y1, x2, y2 = label.box_2d
    width, height = view.intrinsics.width, view.intrinsics.height
    box = (
        float(np.clip(x1, 0, width)),
        float(np.clip(y1, 0, height)),
        float(np.clip(x2, 0, width)),
        float(np.clip(y2, 0, height)),
    )
    return Detection(camera=view.name, class_name="person", score=1.0, box=box, instance_id=instance_id)


def open_kitti_path(path: Path) -> dict | None:
    """``{"path": ...}`` when ``path`` is a KITTI folder with scans, otherwise None."""
    path = Path(path)
    if path.is_dir() and find_layout(path) is not None:
        return {"path": str(path)}
    return None


#: What ``dynfilter plugins`` says of this provider.
DESCRIPTION = "KITTI-style folders: velodyne/*.bin + image_2 + calib (odometry, object, tracking calib, raw layout)"


@hookimpl
def dynfilter_providers():
    """The sensor ``kitti``: its factory, description and options."""
    return [Provider("sensor", "kitti", KittiSensor, DESCRIPTION, KittiParams, open_path=open_kitti_path)]
