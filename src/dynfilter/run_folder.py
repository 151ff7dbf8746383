"""The run's output folder: made writable, locked for the run, never shared between runs;
and read back, by ``--resume`` and ``dynfilter eval``, through the same type.

- Writability is probed with a ``mkstemp`` file (``O_CREAT | O_EXCL``, so a symbolic
  link planted at any name is never followed, let alone truncated).
- An OS-level lock (``fcntl.flock`` on ``.dynfilter.lock``, released by the kernel when
  the process ends, even by SIGKILL) is held for the whole run; the lock file names
  its holder (pid, host, start time) for the run that is refused.
- A folder that holds another run's outputs is refused unless the run resumes it or
  is told ``overwrite`` (which removes dynfilter's own output files, nothing else).
- Temporary files left by a killed run's flush are removed.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import tempfile
from datetime import UTC, datetime
from pathlib import Path

from .errors import InputError, UserError
from .outputs import (
    OUTPUT_FILES,
    REMOVAL_STATE_FILE,
    REMOVED_FILE,
    SUMMARY_FILE,
    TRAJECTORY_FILE,
    is_output_temporary,
    open_no_follow,
    read_map,
    read_removal_state,
    read_removed,
    read_trajectory,
)

__all__ = ["RunFolder", "LOCK_FILE", "read_summary"]

log = logging.getLogger("dynfilter.pipeline")

LOCK_FILE = ".dynfilter.lock"


class RunFolder:
    """Open with :meth:`acquire` before the first write; :meth:`release` at the end of the run."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock_fd: int | None = None

    def acquire(self, *, overwrite: bool = False, resume: bool = False) -> None:
        self._make_writable()
        self._lock()
        try:
            self._remove_temporaries()
            existing = self.existing_outputs()
            links = [name for name in existing if (self.path / name).is_symlink()]
            if links and not overwrite:
                raise UserError(
                    f"output folder {self.path}: {', '.join(links)} is a symbolic link; dynfilter "
                    f"never writes through one (remove it, or use --overwrite to remove it)"
                )
            if existing and not resume:
                if not overwrite:
                    raise UserError(
                        f"output folder {self.path} holds another run's outputs "
                        f"({', '.join(existing)}); use --overwrite to replace them, --resume "
                        f"{self.path} to continue that run, or another --output folder"
                    )
                for name in existing:
                    (self.path / name).unlink()  # a link itself, never its target
                log.info("--overwrite: removed %s from %s", ", ".join(existing), self.path)
        except BaseException:
            self.release()
            raise

    def existing_outputs(self) -> list[str]:
        return [name for name in OUTPUT_FILES if os.path.lexists(self.path / name)]

    def release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = None

    # -- reading a run back ----------------------------------------------------------------
    def summary(self, purpose: str = "") -> dict:
        """The run's ``summary.json``; an InputError naming the folder when it is not a run folder."""
        path = self.path / SUMMARY_FILE
        if not path.is_file():
            raise InputError(f"{purpose}{self.path}: not a dynfilter run folder (no {SUMMARY_FILE})")
        return read_summary(path)

    def removed(self) -> dict:
        """Frame index -> removed indices, from ``removed.npz`` (empty when there is none yet)."""
        path = self.path / REMOVED_FILE
        return read_removed(path) if path.exists() else {}

    def trajectory(self) -> tuple[list[float], list]:
        """``(timestamps, poses)`` from ``trajectory.tum`` (empty when there is none yet)."""
        path = self.path / TRAJECTORY_FILE
        return read_trajectory(path) if path.exists() else ([], [])

    def removal_state(self, frames: int):
        """The tracker's and moving filter's state saved after ``frames`` frames, or None."""
        return read_removal_state(self.path / REMOVAL_STATE_FILE, frames)

    def map_points(self, map_format: str):
        """The written map (``map.ply`` or ``map.pcd``), N x 3."""
        return read_map(self.path / f"map.{map_format}")

    # -- steps -------------------------------------------------------------------------------
    def _make_writable(self) -> None:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            handle, probe = tempfile.mkstemp(prefix=".write-test.", dir=self.path)
            os.close(handle)
            os.unlink(probe)
        except OSError as error:
            raise UserError(f"output folder {self.path} is not writable: {error.strerror or error}") from None

    def _lock(self) -> None:
        path = self.path / LOCK_FILE
        try:
            # Held read-only: a file open for writing would keep its file system from being
            # remounted read-only (and the lock needs no write access).
            descriptor = os.open(path, os.O_RDONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as error:
            raise UserError(
                f"output folder {self.path}: cannot open the lock file {path}: {error.strerror or error}"
            ) from None
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(descriptor)
            os.close(descriptor)
            raise UserError(
                f"output folder {self.path} is in use by another dynfilter run ({holder}); "
                f"wait for it to end or choose another --output folder"
            ) from None
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        self._lock_fd = descriptor
        try:  # another descriptor: closing it does not release the flock of the first
            writer = os.open(path, os.O_WRONLY | os.O_TRUNC | os.O_NOFOLLOW | os.O_CLOEXEC)
            try:
                os.write(writer, (json.dumps(holder) + "\n").encode())
            finally:
                os.close(writer)
        except OSError as error:
            self.release()
            raise UserError(f"output folder {self.path} is not writable: {error.strerror or error}") from None

    def _remove_temporaries(self) -> None:
        for entry in os.scandir(self.path):
            if is_output_temporary(entry.name):
                os.unlink(entry.path)
                log.info("removed %s, left by an interrupted flush", entry.path)


def read_summary(path: Path) -> dict:
    """A run's ``summary.json``; an InputError naming the file when it is not one."""
    try:
        with open_no_follow(path) as stream:
            summary = json.loads(stream.read().decode("utf-8"))
    except OSError as error:
        raise InputError(f"{path}: cannot read it: {error.strerror or error}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not a readable run summary (invalid JSON: {error})") from None
    if not isinstance(summary, dict) or not isinstance(summary.get("config"), dict):
        raise InputError(f"{path}: not a dynfilter run summary (expected a JSON object with the run's 'config')")
    return summary


def _read_holder(descriptor: int) -> str:
    try:
        holder = json.loads(os.pread(descriptor, 4096, 0).decode() or "{}")
        return f"pid {holder['pid']} on {holder['host']}, started {holder['started']}"
    except (ValueError, KeyError, OSError):
        return "holder unknown"
