"""Writes tests/data/removal_reference.npz: what the default ``rgbd-cluster-nn`` removes, per detection,
on the frames of tests/test_removal_batched.py (the 8-person scene of examples/bench_pipeline.py
--components, with boxes and with masks, and 30 frames of the simulated ``walkers`` run with its
ground-truth detections).

Generated once from the per-detection code (commit 8ba99d2, branch speed) so that the batched code can be
compared against it; re-run only to deliberately change the reference:

    cd tests && python data/make_removal_reference.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from removal_scenes import (  # noqa: E402 (the tests folder is put on the path first)
    eight_people_frame,
    registry_factory,
    simulated_frames,
    truth_detections,
)

WALKERS_FRAMES = 30


CASES = ("eight_boxes", "eight_masks", "walkers")


def case(name: str) -> list:
    """The sequence ``name`` of the reference: [(frame, detections), ...]."""
    if name == "walkers":
        return list(simulated_frames("walkers", frames=WALKERS_FRAMES))
    frame = eight_people_frame()
    return [(frame, truth_detections(frame, masks=name == "eight_masks"))]


def removal_outputs(sequence) -> dict[str, np.ndarray]:
    """Per frame: the removed indices, and per detection its indices (flattened with offsets)."""
    strategy = registry_factory("removal", "rgbd-cluster-nn")
    removed, removed_offsets, per_detection, detection_offsets = [], [0], [], [0]
    for frame, detections in sequence:
        result = strategy.remove(frame, detections)
        removed.append(result.removed)
        removed_offsets.append(removed_offsets[-1] + len(result.removed))
        for index in range(len(detections)):
            chosen = np.asarray(result.per_detection.get(index, np.empty(0, dtype=np.int64)), dtype=np.int64)
            per_detection.append(chosen)
            detection_offsets.append(detection_offsets[-1] + len(chosen))
    return {
        "removed": np.concatenate(removed).astype(np.int32),
        "removed_offsets": np.asarray(removed_offsets, dtype=np.int64),
        "per_detection": np.concatenate(per_detection).astype(np.int32),
        "detection_offsets": np.asarray(detection_offsets, dtype=np.int64),
    }


def main() -> None:
    arrays = {}
    for name in CASES:
        sequence = case(name)
        for key, value in removal_outputs(sequence).items():
            arrays[f"{name}/{key}"] = value
        print(name, len(sequence), "frames,", len(arrays[f"{name}/removed"]), "removed")
    np.savez_compressed(HERE / "removal_reference.npz", **arrays)


if __name__ == "__main__":
    main()
