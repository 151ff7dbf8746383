"""Shared fixtures: where the shared models and data are, and small configs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_path() -> Path:
    """The shared folder: $DYNFILTER_SHARED, else ``shared`` beside the repository."""
    return Path(os.environ.get("DYNFILTER_SHARED", REPO.parent / "shared")).resolve()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    path = shared_path()
    if not path.is_dir():
        pytest.fail(f"shared data folder not found at {path}: set DYNFILTER_SHARED")
    return path


@pytest.fixture(autouse=True, scope="session")
def _model_dir_from_shared():
    """Detectors find the YOLOX-Nano model in the shared folder (never downloaded in tests)."""
    previous = os.environ.get("DYNFILTER_MODEL_DIR")
    os.environ.setdefault("DYNFILTER_MODEL_DIR", str(shared_path() / "models"))
    yield
    if previous is None:
        os.environ.pop("DYNFILTER_MODEL_DIR", None)
