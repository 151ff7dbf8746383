"""Run outputs in standard formats, written atomically so that nothing is lost.

In the run folder:

``map.ply`` (or ``map.pcd``)
    The map, in the map frame (the LiDAR frame of frame 0).
``trajectory.tum``
    One line per frame, ``timestamp tx ty tz qx qy qz qw``: the LiDAR pose in the
    map frame (readable by ``evo_traj tum``).
``removed.npz``
    Key: the 6-digit frame index (``"000012"``); value: int64 indices into that
    frame's input LiDAR points that were removed.
``summary.json``
    Frames, points in and removed, per-stage milliseconds, plugins, the resolved config.

Every file is written to a temporary name beside it and renamed into place, and
rewritten every ``flush_every`` frames, so a killed run leaves valid files for all
frames up to the last flush. ``trajectory.tum`` is written last at each flush, so the
frames it lists are always covered by ``removed.npz`` and the map.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import InputError, UserError
from .geometry import pose_to_tum, tum_to_pose
from .hookspecs import hookimpl

__all__ = [
    "atomic_path",
    "write_json",
    "write_trajectory",
    "read_trajectory",
    "write_map",
    "read_map",
    "RemovedWriter",
    "OutputWriter",
    "read_removed",
    "frame_key",
    "TRAJECTORY_FILE",
    "REMOVED_FILE",
    "SUMMARY_FILE",
    "METRICS_FILE",
    "RECORDING_FILE",
]

TRAJECTORY_FILE = "trajectory.tum"
REMOVED_FILE = "removed.npz"
SUMMARY_FILE = "summary.json"
METRICS_FILE = "metrics.json"
RECORDING_FILE = "recording.rrd"


_UMASK = os.umask(0)
os.umask(_UMASK)


def frame_key(index: int) -> str:
    return f"{index:06d}"


@contextmanager
def atomic_path(path: Path):
    """Yield a temporary path beside ``path`` (same suffix); rename it into place on success."""
    path = Path(path)
    try:
        handle, temporary = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    except OSError as error:
        raise UserError(f"could not write {path}: {error.strerror or error}") from error
    os.close(handle)
    temporary = Path(temporary)
    os.chmod(temporary, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are ordinary files
    try:
        yield temporary
        with open(temporary, "rb+") as stream:
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        raise UserError(f"could not write {path}: {error.strerror or error}") from error
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_json(path: Path, data: dict) -> None:
    with atomic_path(path) as temporary:
        temporary.write_text(json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8")


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def write_trajectory(path: Path, timestamps: list[float], poses: list[np.ndarray]) -> None:
    """TUM format: ``timestamp tx ty tz qx qy qz qw`` per line."""
    lines = [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in pose_to_tum(pose)) for t, pose in zip(timestamps, poses)]
    with atomic_path(path) as temporary:
        temporary.write_text("".join(line + "\n" for line in lines), encoding="utf-8")


def read_trajectory(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Read a TUM trajectory: (timestamps, poses). Comment lines (``#``) are skipped."""
    path = Path(path)
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        values = line.replace(",", " ").split()
        if len(values) != 8:
            raise InputError(f"{path}:{number}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {len(values)}")
        try:
            row = [float(v) for v in values]
        except ValueError:
            raise InputError(f"{path}:{number}: expected numbers, got {line!r}") from None
        if not all(map(math.isfinite, row)) or math.hypot(*row[4:8]) < 1e-9:
            raise InputError(f"{path}:{number}: expected finite numbers and a non-zero quaternion "
                             f"(qx qy qz qw), got {line!r}")
        rows.append(row)
    array = np.array(rows, dtype=np.float64).reshape(-1, 8)
    return array[:, 0], [tum_to_pose(row[1:]) for row in array]


def write_map(path: Path, points: np.ndarray) -> None:
    """The map as PLY or PCD (by the file's suffix), written with Open3D."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    with atomic_path(path) as temporary:
        if len(points) == 0:  # Open3D refuses to write an empty cloud; an empty map is still a valid file
            temporary.write_text(_EMPTY_CLOUD[Path(path).suffix.lower()], encoding="ascii")
            return
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if not o3d.io.write_point_cloud(str(temporary), cloud, write_ascii=False):
            raise UserError(f"could not write {path}")


_EMPTY_CLOUD = {
    ".ply": "ply\nformat ascii 1.0\nelement vertex 0\nproperty double x\nproperty double y\n"
            "property double z\nend_header\n",
    ".pcd": "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 0\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA ascii\n",
}


def read_map(path: Path) -> np.ndarray:
    import open3d as o3d

    if not Path(path).is_file():
        raise InputError(f"no map at {path}")
    return np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float32)


class RemovedWriter:
    """``removed.npz``, appended to at every flush.

    Each flush copies the current file, appends the new frames' arrays to the copy
    and renames it into place: the file on disk is always a complete archive. The
    members are deflated (as ``np.savez_compressed`` does): sorted indices shrink
    several-fold, and so does the copy each flush makes.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._pending: dict[str, np.ndarray] = {}
        self._written: set[str] = set()
        if self.path.exists():  # resuming: keep what is there
            with np.load(self.path) as archive:
                self._written = set(archive.files)

    def add(self, index: int, removed: np.ndarray) -> None:
        self._pending[frame_key(index)] = np.asarray(removed, dtype=np.int64)

    def flush(self) -> None:
        if not self._pending and self.path.exists():
            return
        added: list[str] = []
        with atomic_path(self.path) as temporary:
            if self.path.exists():
                shutil.copyfile(self.path, temporary)
                mode = "a"
            else:
                mode = "w"
            with zipfile.ZipFile(temporary, mode, compression=zipfile.ZIP_DEFLATED) as archive:
                for key, array in self._pending.items():
                    if key in self._written:
                        continue
                    with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                        np.lib.format.write_array(member, array, allow_pickle=False)
                    added.append(key)
        # Only once the archive is in place: a flush that failed (disk full, Ctrl-C) is retried whole.
        self._written.update(added)
        self._pending.clear()


def read_removed(path: Path) -> dict[int, np.ndarray]:
    """``removed.npz`` as {frame index: removed indices}."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no removed-points file at {path}")
    with np.load(path) as archive:
        return {int(key): archive[key] for key in archive.files}


class OutputWriter:
    """Observer writing the run's map, trajectory and removed indices (flushed every N frames)."""

    def __init__(self, output_dir: Path, options: dict):
        self.output_dir = Path(output_dir)
        self.flush_every = int(options["flush_every"])
        self.map_path = self.output_dir / f"map.{options['map_format']}"
        self.removed = RemovedWriter(self.output_dir / REMOVED_FILE)
        self.timestamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self._since_flush = 0

    def flush(self, run) -> None:
        # The trajectory goes last: it is the commit marker. A trajectory of N poses on
        # disk means removed.npz and the map already cover those N frames (or more).
        self.removed.flush()
        write_map(self.map_path, run.current_map())
        write_trajectory(self.output_dir / TRAJECTORY_FILE, self.timestamps, self.poses)
        self._since_flush = 0

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        self.timestamps.append(float(result.frame.timestamp))
        self.poses.append(np.array(result.pose))
        self.removed.add(result.frame.index, result.removal.removed)
        if result.removal.extra.get("replayed"):
            return  # resuming: the files on disk already cover this frame; flush once past them
        self._since_flush += 1
        if self.flush_every and self._since_flush >= self.flush_every:
            self.flush(run)

    @hookimpl
    def dynfilter_run_finished(self, run, summary, interrupted) -> None:
        self.flush(run)

