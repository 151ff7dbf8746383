"""A folder of PLY or PCD files, one per frame (``NNNNNN.ply``/``.pcd``, NNNNNN the frame's index),
with ``times.txt`` (each file's frame timestamp, s, one line a file, in order). Fields: :mod:`.cloud_files`."""

from __future__ import annotations

import os
import re
from pathlib import Path

from ..outputs import frame_key
from ..types import FrameResult
from .cloud_files import write_cloud_file
from .columns import scan_columns
from .folders import AppendedLines, claim_folder

__all__ = ["CloudFolderWriter", "cloud_folder_names"]


def cloud_folder_names(path: Path, suffix: str) -> list[str]:
    """What a writer of ``suffix`` files writes in the folder at ``path``: its scans there now (named by
    their frame's index, six digits or more: ``2024_site_map.ply`` is a user's), and times.txt."""
    path = Path(path)
    own = re.compile(r"^\d{6,}" + re.escape(suffix) + "$")
    scans = sorted(entry.name for entry in os.scandir(path) if own.match(entry.name)) if path.is_dir() else []
    return [*scans, "times.txt"]


class CloudFolderWriter:
    def __init__(self, path: Path, *, suffix: str, mode: str, resuming: bool, overwrite: bool):
        self.path, self.suffix, self.mode = Path(path), suffix, mode
        claim_folder(self.path, cloud_folder_names(self.path, suffix), resuming=resuming, overwrite=overwrite)
        self.times = AppendedLines(self.path / "times.txt")

    def write(self, result: FrameResult) -> None:
        frame = result.frame
        write_cloud_file(self.path / f"{frame_key(frame.index)}{self.suffix}", scan_columns(result, self.mode).columns)
        self.times.add(f"{float(frame.timestamp):.9f}")

    def flush(self) -> None:
        """Nothing to do: each frame's file is on disk, whole, once it is written."""

    def close(self) -> None:
        self.times.close()
