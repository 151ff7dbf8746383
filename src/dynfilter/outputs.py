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

Every file is written to a temporary name beside it, checked (the writer said it
succeeded and the file is as long as its header promises), fsynced and renamed into
place, and rewritten every ``flush_every`` frames, so a killed run or a full disk
leaves valid files for all frames up to the last good flush. ``trajectory.tum`` is
written last at each flush, so the frames it lists are always covered by
``removed.npz`` and the map. No output is ever opened through a symbolic link.
"""

from __future__ import annotations

import errno
import json
import math
import os
import pickle
import re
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
    "REMOVAL_STATE_FILE",
    "OVERVIEW_FILE",
    "GT_TRAJECTORY_FILE",
    "OUTPUT_FILES",
    "PLY_TYPE_BYTES",
    "open_no_follow",
    "is_output_temporary",
    "read_removal_state",
]

TRAJECTORY_FILE = "trajectory.tum"
REMOVED_FILE = "removed.npz"
SUMMARY_FILE = "summary.json"
METRICS_FILE = "metrics.json"
RECORDING_FILE = "recording.rrd"
#: The removal stage's state (tracks, moving clusters) at the last flushes, for a resume.
REMOVAL_STATE_FILE = "removal-state.pkl"
#: The pictures and the ground-truth trajectory written after a run (:mod:`dynfilter.overview`).
OVERVIEW_FILE = "overview.png"
GT_TRAJECTORY_FILE = "gt.tum"
#: Every file a run writes into its folder (``--overwrite`` removes these and nothing else).
#: The relay's report (``dynfilter relay``, :mod:`dynfilter.relay`).
RELAY_FILE = "relay.json"
OUTPUT_FILES = (
    "map.ply",
    "map.pcd",
    TRAJECTORY_FILE,
    REMOVED_FILE,
    SUMMARY_FILE,
    METRICS_FILE,
    RECORDING_FILE,
    REMOVAL_STATE_FILE,
    OVERVIEW_FILE,
    GT_TRAJECTORY_FILE,
    RELAY_FILE,
)
#: atomic_path's temporary names (``.map.k3j2_x.ply``): left behind only by a killed run.
_TEMPORARY = re.compile(
    r"^\.(map|trajectory|removed|summary|metrics|recording|removal-state|overview|gt|relay)"
    r"\.[A-Za-z0-9_]+\.(ply|pcd|tum|npz|json|rrd|pkl|png)$"
)


_UMASK = os.umask(0)
os.umask(_UMASK)


def frame_key(index: int) -> str:
    return f"{index:06d}"


def is_output_temporary(name: str) -> bool:
    """Whether ``name`` is one of :func:`atomic_path`'s temporary files."""
    return _TEMPORARY.match(name) is not None


def open_no_follow(path: Path, flags: int = os.O_RDONLY):
    """A binary file object of ``path`` opened without following a symbolic link (ELOOP otherwise)."""
    descriptor = os.open(path, flags | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0))
    return os.fdopen(descriptor, "rb" if flags == os.O_RDONLY else "rb+")


def _refuse_link(path: Path) -> None:
    if path.is_symlink():
        raise UserError(
            f"could not write {path}: it is a symbolic link (dynfilter never writes through one; remove it)"
        )


@contextmanager
def atomic_path(path: Path, check=None):
    """Yield a temporary path beside ``path`` (same suffix); rename it into place on success.

    ``check(temporary)`` (if given) raises when the written file is not whole; the file
    is then removed and the one at ``path`` (the last good one) stays.
    """
    path = Path(path)
    _refuse_link(path)
    try:
        handle, temporary = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    except OSError as error:
        raise UserError(f"could not write {path}: {error.strerror or error}") from error
    os.close(handle)
    temporary = Path(temporary)
    os.chmod(temporary, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are ordinary files
    try:
        yield temporary
        if check is not None:
            check(temporary)
        with open_no_follow(temporary, os.O_RDWR) as stream:
            os.fsync(stream.fileno())
        # No fsync of the folder after the rename (4.4 ms each here): a rename lost to a power
        # cut leaves the previous file, whole, in place: consistent, one flush older.
        os.replace(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        raise UserError(f"could not write {path}: {_write_error_cause(error, path)}") from error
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
            raise InputError(
                f"{path}:{number}: expected finite numbers and a non-zero quaternion (qx qy qz qw), got {line!r}"
            )
        rows.append(row)
    array = np.array(rows, dtype=np.float64).reshape(-1, 8)
    return array[:, 0], [tum_to_pose(row[1:]) for row in array]


def write_map(path: Path, points: np.ndarray) -> None:
    """The map as a binary little-endian PLY or PCD (by the file's suffix), ``x y z``.

    Written by :func:`.scans_out.cloud_files.write_cloud_file` (the formats' standard layouts, which
    Open3D, PCL and CloudCompare read): importing Open3D to write a file cost a run 0.7 s.
    """
    from .scans_out.cloud_files import write_cloud_file  # it writes through this module's atomic_path

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)

    def whole(temporary: Path) -> None:
        # A write cut short (disk full, file size limit) must not replace the last good map.
        problem = _cloud_file_problem(temporary, len(points))
        if problem:
            raise UserError(
                f"could not write {path}: {problem} ({_short_write_cause(temporary)}); "
                f"the previous {Path(path).name} is kept"
            )

    if len(points) == 0:  # an empty map is still a valid file, in the simplest form readers accept
        with atomic_path(path) as temporary:
            temporary.write_text(_EMPTY_CLOUD[Path(path).suffix.lower()], encoding="ascii")
        return
    # Doubles in PLY; float32 in PCD, as Open3D writes them (its PCD reader reads 8-byte floats as zeros).
    columns = points if Path(path).suffix.lower() == ".ply" else points.astype(np.float32)
    write_cloud_file(path, {"x": columns[:, 0], "y": columns[:, 1], "z": columns[:, 2]}, check=whole)


def _write_error_cause(error: OSError, path: Path) -> str:
    """The OS's reason, with the limit hit (free bytes, ``ulimit -f``) and that the last good file stays."""
    cause = _limit_hit(error.errno, path.parent) or error.strerror or str(error)
    if error.errno is None:  # NumPy's tofile says only "N requested and M written": say why
        cause += f" ({_short_write_cause(path)})"
    if error.errno in (errno.ENOSPC, errno.EFBIG) and path.exists():
        cause += f"; the previous {path.name} is kept"
    return cause


def _short_write_cause(path: Path) -> str:
    """Why a writer that reported no error may have written a short file: the disk or the size limit."""
    free = os.statvfs(path.parent)
    if free.f_bavail * free.f_frsize < 1 << 20:
        return _limit_hit(errno.ENOSPC, path.parent)
    return _limit_hit(errno.EFBIG, path.parent) or "a short write"


def _limit_hit(code: int | None, folder: Path) -> str | None:
    """For a full disk (ENOSPC) the bytes free in ``folder``; for a file too large (EFBIG) the process's
    file size limit, when it has one; else None."""
    import resource

    if code == errno.ENOSPC:
        free = os.statvfs(folder)
        return f"{os.strerror(code)}: {free.f_bavail * free.f_frsize} bytes free"
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if code == errno.EFBIG and limit != resource.RLIM_INFINITY:
        return f"{os.strerror(code)}: the file size limit (ulimit -f) is {limit} bytes"
    return None


#: Bytes of each PLY property type (the header check of a written map, and a reader's truncation check).
PLY_TYPE_BYTES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def _cloud_file_problem(path: Path, points: int) -> str | None:
    """Why the PLY/PCD file at ``path`` is not a whole cloud of ``points`` points, or None."""
    with open_no_follow(path) as stream:
        head = stream.read(4096)
        size = os.fstat(stream.fileno()).st_size
    is_ply = Path(path).suffix.lower() == ".ply"
    marker = b"end_header\n" if is_ply else b"\nDATA "
    position = head.find(marker)
    if position < 0:
        return f"no complete header ({size} bytes written)"
    header_end = position + len(marker) if is_ply else head.index(b"\n", position + 1) + 1
    lines = head[:header_end].decode("ascii", errors="replace").splitlines()
    if is_ply:
        count = next((int(line.split()[2]) for line in lines if line.startswith("element vertex ")), -1)
        binary = any(line.startswith("format binary") for line in lines)
        record = sum(PLY_TYPE_BYTES.get(line.split()[1], 0) for line in lines if line.startswith("property "))
    else:
        fields = {line.split()[0]: line.split()[1:] for line in lines if line.split()}
        count = int(fields.get("POINTS", ["-1"])[0])
        binary = fields.get("DATA", ["ascii"])[0] == "binary"
        record = sum(int(s) * int(c) for s, c in zip(fields.get("SIZE", []), fields.get("COUNT", [])))
    if count != points:
        return f"its header says {count} points, expected {points}"
    if binary and size != header_end + count * record:
        return f"{size} bytes, expected {header_end + count * record} for {count} points"
    return None


_EMPTY_CLOUD = {
    ".ply": "ply\nformat ascii 1.0\nelement vertex 0\nproperty double x\nproperty double y\n"
    "property double z\nend_header\n",
    ".pcd": "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 0\nHEIGHT 1\n"
    "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA ascii\n",
}


def read_map(path: Path) -> np.ndarray:
    from .open3d_loader import load_open3d

    o3d = load_open3d()

    if not Path(path).is_file():
        raise InputError(f"no map at {path}")
    problem = _cloud_file_problem(Path(path), -1) if Path(path).suffix.lower() in (".ply", ".pcd") else None
    if problem and "expected -1" not in problem:
        raise InputError(f"{path}: not a whole point cloud: {problem}")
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
        if os.path.lexists(self.path):  # resuming: keep what is there
            self._written = {frame_key(index) for index in _read_removed_archive(self.path, arrays=False)}

    def add(self, index: int, removed: np.ndarray) -> None:
        self._pending[frame_key(index)] = np.asarray(removed, dtype=np.int64)

    def flush(self) -> None:
        if not self._pending and self.path.exists():
            return
        added: list[str] = []
        with atomic_path(self.path) as temporary:
            if os.path.lexists(self.path):
                with open_no_follow(self.path) as source, open(temporary, "wb") as target:
                    while chunk := source.read(1 << 20):
                        target.write(chunk)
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
    if not os.path.lexists(path):
        raise InputError(f"no removed-points file at {path}")
    return _read_removed_archive(path)


def _read_removed_archive(path: Path, arrays: bool = True) -> dict:
    """{frame index: indices (or None without ``arrays``)}, read without following a link."""
    try:
        with open_no_follow(path) as stream, zipfile.ZipFile(stream) as archive:
            result = {}
            for name in archive.namelist():
                if not name.endswith(".npy") or not name[:-4].isdigit():
                    raise ValueError(f"unexpected member {name!r}")
                if not arrays:
                    result[int(name[:-4])] = None
                    continue
                with archive.open(name) as member:
                    result[int(name[:-4])] = np.lib.format.read_array(member, allow_pickle=False)
            return result
    except OSError as error:
        reason = "it is a symbolic link (never followed)" if os.path.islink(path) else (error.strerror or error)
        raise InputError(f"{path}: cannot read it: {reason}") from None
    except (zipfile.BadZipFile, ValueError, EOFError, KeyError) as error:
        raise InputError(
            f"{path}: not a readable removed.npz archive ({error}); expected frame keys "
            f"'NNNNNN' holding int64 index arrays"
        ) from None


class OutputWriter:
    """Observer writing the run's map, trajectory and removed indices (flushed every N frames)."""

    def __init__(self, output_dir: Path, options: dict, removal_state=None):
        self.output_dir = Path(output_dir)
        #: A callable giving the removal stage's state as bytes (None: a stateless removal).
        self.removal_state = removal_state
        self._states: dict[int, bytes] = {}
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
        if self.removal_state is not None:
            self._write_removal_state()
        write_trajectory(self.output_dir / TRAJECTORY_FILE, self.timestamps, self.poses)
        self._since_flush = 0

    def _write_removal_state(self) -> None:
        """The removal's state after the last frame, keyed by the number of frames it has seen.

        The previous flush's state is kept too: a run killed after this file but before the
        trajectory (the commit marker) resumes from the previous flush, and finds its state.
        """
        frames = len(self.poses)
        self._states = {key: value for key, value in self._states.items() if key != frames}
        self._states = dict(list(self._states.items())[-1:])
        self._states[frames] = self.removal_state()
        with atomic_path(self.output_dir / REMOVAL_STATE_FILE) as temporary:
            with open(temporary, "wb") as stream:
                pickle.dump(self._states, stream, protocol=pickle.HIGHEST_PROTOCOL)

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        self.timestamps.append(float(result.frame.timestamp))
        self.poses.append(np.array(result.pose))
        self.removed.add(result.frame.index, result.removal.removed)
        if result.removal.replayed:
            return  # resuming: the files on disk already cover this frame; flush once past them
        self._since_flush += 1
        if self.flush_every and self._since_flush >= self.flush_every:
            self.flush(run)

    @hookimpl
    def dynfilter_run_finished(self, run, summary, interrupted) -> None:
        self.flush(run)


def read_removal_state(path: Path, frames: int) -> bytes | None:
    """The removal state saved after ``frames`` frames, or None when the file has none for that count."""
    path = Path(path)
    if not os.path.lexists(path):
        return None
    try:
        with open_no_follow(path) as stream:
            states = pickle.load(stream)
    except OSError as error:
        raise InputError(f"{path}: cannot read it: {error.strerror or error}") from None
    except Exception as error:  # noqa: BLE001 - any unpickling failure is a corrupt file
        raise InputError(f"{path}: not a readable removal-state file ({type(error).__name__}: {error})") from None
    if not isinstance(states, dict):
        raise InputError(f"{path}: not a removal-state file (expected a table of states by frame count)")
    return states.get(frames)
