"""``dynfilter run --input PATH``: pick the sensor from what PATH is, with a default pipeline.

Each sensor provider may declare ``open_path`` (see :class:`~dynfilter.providers.Provider`);
the first that recognises PATH wins, so a third-party format plugs in the same way.
A recording without cameras (e.g. a folder of PLY scans and nothing else) runs with no
detector and no removal: there is nothing to detect people in, and no model is needed.
"""

from __future__ import annotations

import logging
from pathlib import Path

from .errors import InputError
from .frame_source import FrameSource
from .plugins import load_registry

__all__ = ["config_for_input", "DEFAULT_PIPELINE", "has_cameras"]

log = logging.getLogger(__name__)

#: The pipeline used with --input: YOLO people, KISS-ICP. No [removal] table: naming a detector
#: gives the recommended removal (:func:`dynfilter.config.apply_defaults`).
DEFAULT_PIPELINE = {
    "detector": {"name": "yolo"},
    "backend": {"name": "kiss-icp"},
}


def config_for_input(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise InputError(f"--input {path}: no such file or folder")
    registry = load_registry()
    for entry in registry.all():
        if entry.kind != "sensor" or entry.provider.open_path is None:
            continue
        options = entry.provider.open_path(path)
        if options is not None:
            config = {table: dict(values) for table, values in DEFAULT_PIPELINE.items()}
            config["sensor"] = {"name": entry.name, **options}
            if not has_cameras(config["sensor"], registry):
                log.info("--input %s has no camera images: running without a detector", path)
                config["detector"] = {"name": "none"}
                config["removal"] = {"name": "none"}
            return config
    known = [e.name for e in registry.all() if e.kind == "sensor" and e.provider.open_path is not None]
    raise InputError(
        f"--input {path}: not a format any sensor recognises (tried: {', '.join(known) or 'none'}); "
        f"write a pipeline.toml with a [sensor] table instead"
    )


def has_cameras(sensor_table: dict, registry=None) -> bool:
    """Whether the sensor's first frame carries camera views (True when that cannot be told:
    a recording that fails to open is left for the run to report, with its own error)."""
    from .config import build_provider

    options = {key: value for key, value in sensor_table.items() if key != "name"}
    try:
        sensor = build_provider("sensor", sensor_table["name"], registry=registry, **options)
    except Exception:  # noqa: BLE001 -- the run itself reports why the recording does not open
        return True
    try:
        frame = next(FrameSource(sensor, read_ahead=0).frames(), None)
    except Exception:  # noqa: BLE001
        return True
    finally:
        getattr(sensor, "close", lambda: None)()
    return frame is None or bool(frame.cameras)
