"""A folder of PLY or PCD files, one per frame (``NNNNNN.ply``/``.pcd``, NNNNNN the frame's index),
with ``times.txt`` (each file's frame timestamp, s, one line a file, in order). Fields: :mod:`.cloud_files`."""

from __future__ import annotations

from pathlib import Path

from ..outputs import frame_key
from ..types import FrameResult
from .cloud_files import write_cloud_file
from .columns import scan_columns
from .folders import AppendedLines, claim_folder

__all__ = ["CloudFolderWriter"]


class CloudFolderWriter:
    def __init__(self, path: Path, *, suffix: str, mode: str, resuming: bool, overwrite: bool):
        self.path, self.suffix, self.mode = Path(path), suffix, mode
        existing = sorted(p.name for p in self.path.glob(f"[0-9]*{suffix}")) if self.path.is_dir() else []
        claim_folder(self.path, [*existing, "times.txt"], resuming=resuming, overwrite=overwrite)
        self.times = AppendedLines(self.path / "times.txt")

    def write(self, result: FrameResult) -> None:
        frame = result.frame
        write_cloud_file(self.path / f"{frame_key(frame.index)}{self.suffix}", scan_columns(result, self.mode).columns)
        self.times.add(f"{float(frame.timestamp):.9f}")

    def flush(self) -> None:
        """Nothing to do: each frame's file is on disk, whole, once it is written."""

    def close(self) -> None:
        self.times.close()
