"""The observer that writes every frame's filtered scan (``[output.scans]``).

It picks the writer at the first frame, when it knows what the input is: ``format = "auto"``
gives a bag when the frames come from a bag (``Frame.source``), a KITTI folder otherwise.
Before the run starts, :func:`check_scans_target` makes the same choice from the sensor's
``recording_bag`` and refuses a path another run's scans hold, or a bag copied out of its
family: before any model is loaded or any output written, not at the first frame.
Each frame is written as it is done; the bag's part is closed every ``[output] flush_every``
frames with the run's other outputs. A resumed run (``--resume``) rewrites the scans from its
first frame: the frames replayed from removed.npz come through here like new ones.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import UserError
from ..hookspecs import hookimpl
from .bag_parts import ROS1, SQLITE3
from .bag_writer import BagScansWriter, check_bag_family, input_storage, present_bag
from .cloud_folder import CloudFolderWriter, cloud_folder_names
from .folders import present_scans
from .kitti_folder import KITTI_NAMES, KittiFolderWriter

__all__ = ["ScansWriter", "scans_path", "planned_scans", "check_scans_target"]


def scans_path(options: dict, run_dir: Path, format_: str, storage: str | None) -> Path:
    """Where the scans go: ``path``, or ``scans`` (``scans.bag`` for ROS 1) in the run folder."""
    if options.get("path") is not None:
        return Path(options["path"])
    return Path(run_dir) / ("scans.bag" if format_ == "rosbag" and storage == ROS1 else "scans")


def planned_scans(options: dict, run_dir: Path, input_bag: Path | None) -> tuple[str, str | None, Path]:
    """The format, storage (bags; None otherwise) and path of the scans, for frames read from the bag
    ``input_bag`` (None: not from a bag)."""
    format_ = options["format"]
    if format_ == "auto":
        format_ = "rosbag" if input_bag is not None else "kitti"
    storage = None
    if format_ == "rosbag":
        storage = options["storage"]
        named = options.get("path")
        if storage == "auto" and named is not None and Path(named).suffix.lower() == ".bag":
            storage = ROS1  # a path ending in .bag is read as a ROS 1 bag by rosbags and ROS tools
        elif storage == "auto":
            storage = input_storage(input_bag) if input_bag is not None else SQLITE3
    return format_, storage, scans_path(options, run_dir, format_, storage)


def check_scans_target(
    options: dict, run_dir: Path, input_bag: Path | None, *, resuming: bool, overwrite: bool
) -> Path:
    """Before the run starts, the refusals the writer would make at the first frame: another run's scans
    at the path (unless resumed or overwritten), a bag copied out of its family. Nothing is written.
    Returns the scans' path."""
    format_, storage, path = planned_scans(options, run_dir, input_bag)
    run, target = Path(run_dir).resolve(), path.resolve()
    if target == run or target in run.parents:  # --overwrite would delete the run's own folder with the scans
        raise UserError(
            f"[output.scans] path {path} holds the run folder {run_dir}: the scans and the run's outputs must be "
            f"apart (leave path unset for scans/ in the run folder, or choose another --output/--run-dir)"
        )
    above = next((parent for parent in path.absolute().parents if os.path.lexists(parent)), None)
    if above is not None and not above.is_dir():
        raise UserError(f"[output.scans] path {path}: cannot create it: {above} is a file, not a folder")
    if format_ == "rosbag":
        present_bag(path, resuming=resuming, overwrite=overwrite)
        if input_bag is not None:
            by_suffix = options["storage"] == "auto" and path.suffix.lower() == ".bag"
            check_bag_family(storage, input_bag, path if by_suffix else None)
    else:
        own = KITTI_NAMES if format_ == "kitti" else cloud_folder_names(path, f".{format_}")
        present_scans(path, own, resuming=resuming, overwrite=overwrite)
    return path


class ScansWriter:
    def __init__(self, run_dir: Path, options: dict, *, flush_every: int, resuming: bool, overwrite: bool):
        self.run_dir, self.options = Path(run_dir), options
        self.flush_every = int(flush_every)
        self.resuming, self.overwrite = resuming, overwrite
        self.writer = None
        self.path: Path | None = None
        self._since_flush = 0

    def _open(self, result) -> None:
        source = result.frame.source
        from_bag = source is not None and source.path is not None and source.message_time_ns is not None
        format_, storage, self.path = planned_scans(self.options, self.run_dir, Path(source.path) if from_bag else None)
        common = {"mode": self.options["mode"], "resuming": self.resuming, "overwrite": self.overwrite}
        if format_ == "rosbag":
            self.writer = BagScansWriter(self.path, storage=storage, options=self.options, **common)
        elif format_ == "kitti":
            self.writer = KittiFolderWriter(self.path, poses=self.options["poses"], **common)
        else:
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
