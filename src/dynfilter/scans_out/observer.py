"""The observer that writes every frame's filtered scan (``[output.scans]``).

It picks the writer at the first frame, when it knows what the input is: ``format = "auto"``
gives a bag when the frames come from a bag (``Frame.source``), a KITTI folder otherwise.
Each frame is written as it is done; the bag's part is closed every ``[output] flush_every``
frames with the run's other outputs. A resumed run (``--resume``) rewrites the scans from its
first frame: the frames replayed from removed.npz come through here like new ones.
"""

from __future__ import annotations

from pathlib import Path

from ..hookspecs import hookimpl
from .bag_parts import ROS1, SQLITE3
from .bag_writer import BagScansWriter, input_storage
from .cloud_folder import CloudFolderWriter
from .kitti_folder import KittiFolderWriter

__all__ = ["ScansWriter", "scans_path"]


def scans_path(options: dict, run_dir: Path, format_: str, storage: str | None) -> Path:
    """Where the scans go: ``path``, or ``scans`` (``scans.bag`` for ROS 1) in the run folder."""
    if options.get("path") is not None:
        return Path(options["path"])
    return Path(run_dir) / ("scans.bag" if format_ == "rosbag" and storage == ROS1 else "scans")


class ScansWriter:
    def __init__(self, run_dir: Path, options: dict, *, flush_every: int, resuming: bool, overwrite: bool):
        self.run_dir, self.options = Path(run_dir), options
        self.flush_every = int(flush_every)
        self.resuming, self.overwrite = resuming, overwrite
        self.writer = None
        self.path: Path | None = None
        self._since_flush = 0

    def _open(self, result) -> None:
        options = self.options
        source = result.frame.source
        from_bag = source is not None and source.path is not None and source.message_time_ns is not None
        format_ = options["format"]
        if format_ == "auto":
            format_ = "rosbag" if from_bag else "kitti"
        common = {"mode": options["mode"], "resuming": self.resuming, "overwrite": self.overwrite}
        if format_ == "rosbag":
            storage = options["storage"]
            named = options.get("path")
            if storage == "auto" and named is not None and Path(named).suffix.lower() == ".bag":
                storage = ROS1  # a path ending in .bag is read as a ROS 1 bag by rosbags and ROS tools
            elif storage == "auto":
                storage = input_storage(Path(source.path)) if from_bag else SQLITE3
            self.path = scans_path(options, self.run_dir, format_, storage)
            self.writer = BagScansWriter(self.path, storage=storage, options=options, **common)
        elif format_ == "kitti":
            self.path = scans_path(options, self.run_dir, format_, None)
            self.writer = KittiFolderWriter(self.path, poses=options["poses"], **common)
        else:
            self.path = scans_path(options, self.run_dir, format_, None)
            self.writer = CloudFolderWriter(self.path, suffix=f".{format_}", **common)

    @hookimpl
    def dynfilter_frame_done(self, run, result) -> None:
        if self.writer is None:
            self._open(result)
        self.writer.write(result)
        self._since_flush += 1
        if self.flush_every and self._since_flush >= self.flush_every:
            self.writer.flush()
            self._since_flush = 0

    @hookimpl
    def dynfilter_run_finished(self, run, summary, interrupted) -> None:
        if self.writer is None:
            return
        if isinstance(self.writer, BagScansWriter):
            limit = summary.get("max_frames")
            stopped_early = interrupted or (limit is not None and summary.get("frames", 0) >= limit)
            self.writer.close(copy_rest=not stopped_early)
        else:
            self.writer.close()
