"""``dynfilter run --input PATH``: pick the sensor from what PATH is, with a default pipeline.

Each sensor provider may declare ``open_path`` (see :class:`~dynfilter.providers.Provider`);
the first that recognises PATH wins, so a third-party format plugs in the same way.
"""

from __future__ import annotations

from pathlib import Path

from .errors import InputError
from .plugins import load_registry

__all__ = ["config_for_input", "DEFAULT_PIPELINE"]

#: The pipeline used with --input: YOLO people, the paper's removal, KISS-ICP.
DEFAULT_PIPELINE = {
    "detector": {"name": "yolo"},
    "removal": {"name": "frustum"},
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
            if "rgbd-cluster-nn" in registry.names("removal"):
                config["removal"] = {"name": "rgbd-cluster-nn"}
            config["sensor"] = {"name": entry.name, **options}
            return config
    known = [e.name for e in registry.all() if e.kind == "sensor" and e.provider.open_path is not None]
    raise InputError(f"--input {path}: not a format any sensor recognises (tried: {', '.join(known) or 'none'}); "
                     f"write a pipeline.toml with a [sensor] table instead")
