"""What the folder writers (KITTI, PLY/PCD) share: claiming the folder and appending text lines.

A scan file is written whole (a temporary beside it, renamed into place) before its line is
appended to ``times.txt`` (and ``poses.txt``): a killed run leaves every listed scan
readable, and at most one scan file more than the lists name. A run resumed with
``--resume`` rewrites the folder from its first frame (the frames replayed from the
interrupted run, then the new ones): the lists are truncated, and the files are rewritten
with the same content.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from ..errors import UserError

__all__ = ["claim_folder", "present_scans", "AppendedLines"]

#: atomic_path's temporaries of per-frame files (``.000012.k3j2_x.bin``) and list files.
_TEMPORARY = re.compile(r"^\.(\d{6}|times|poses|calib)\.[A-Za-z0-9_]+\.(bin|label|ply|pcd|txt)$")


def present_scans(path: Path, own: list[str], *, resuming: bool, overwrite: bool) -> list[str]:
    """The names of ``own`` at ``path`` that a run replaces (with ``overwrite``); a UserError when another
    run's are there and neither ``resuming`` nor ``overwrite``."""
    path = Path(path)
    if os.path.lexists(path) and not path.is_dir():
        raise UserError(f"[output.scans] path {path} is a file; expected a folder (or nothing at that name)")
    present = [name for name in own if os.path.lexists(path / name)]
    if present and not resuming and not overwrite:
        raise UserError(
            f"[output.scans] path {path} holds scans of another run ({', '.join(present)}); use --overwrite "
            f"to replace them, --resume to continue that run, or another path"
        )
    return [] if resuming else present


def claim_folder(path: Path, own: list[str], *, resuming: bool, overwrite: bool) -> None:
    """Make ``path`` ready: created; a folder with another run's scans refused, unless resumed or overwritten.

    ``own`` are the names (files or sub-folders) this writer writes; ``overwrite`` removes
    only those, nothing else the folder holds.
    """
    path = Path(path)
    if path.is_symlink():
        raise UserError(f"[output.scans] path {path} is a symbolic link (dynfilter never writes through one)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"[output.scans] path {path}: cannot create it: {error.strerror or error}") from None
    for folder in [path, *(path / name for name in own if (path / name).is_dir())]:
        for entry in os.scandir(folder):
            if _TEMPORARY.match(entry.name):
                os.unlink(entry.path)
    for name in present_scans(path, own, resuming=resuming, overwrite=overwrite):
        target = path / name
        if target.is_dir() and not target.is_symlink():
            for entry in os.scandir(target):
                os.unlink(entry.path)
            target.rmdir()
        else:
            target.unlink()


class AppendedLines:
    """A text file grown by one line per frame, each line flushed and fsynced as it is added."""

    def __init__(self, path: Path):
        self.path = Path(path)
        if self.path.is_symlink():
            raise UserError(f"could not write {self.path}: it is a symbolic link (dynfilter never writes through one)")
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC
        # Truncated: a resumed run rewrites the lists from its first frame, as it rewrites every scan file.
        descriptor = os.open(self.path, flags | os.O_TRUNC, 0o666)
        self._stream = os.fdopen(descriptor, "w", encoding="ascii")

    def add(self, line: str) -> None:
        self._stream.write(line + "\n")
        self._stream.flush()
        os.fsync(self._stream.fileno())

    def close(self) -> None:
        self._stream.close()
