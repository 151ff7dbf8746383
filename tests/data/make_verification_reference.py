"""Writes tests/data/verification_reference.npz: what the LiDAR verification (``PersonVerifier.apply``,
``[removal.verify]``) keeps and rejects, per detection, on

* ``eight_people_K``: the 8-person scene of examples/bench_pipeline.py's ``removal_timings`` with its
  first K ground-truth boxes (K = 0..8), after ``rgbd-cluster-nn``;
* ``walkers``: 30 frames of the simulated ``walkers`` run with ground-truth detections, after
  ``rgbd-cluster-nn``;
* ``argoverse``: the 3 Argoverse frames ($DYNFILTER_SHARED/data/argoverse_kitti_peds, kitti sensor,
  ground-truth detector, ``frustum``; left out when the data is missing);

each with the default options, with ``thickness_tolerance = 0.3`` (suffix ``@thick``) and with
``whole_object = true`` (suffix ``@whole``).

Generated once from the per-detection code (commit 9b06dd5, main) so that the batched verification can
be compared against it; the ``argoverse`` cases were re-recorded when their input changed (the
``frustum`` strategy's separation of crowds; the other cases came out identical). Re-run only to
deliberately change the reference:

    cd tests && python data/make_verification_reference.py
"""

from __future__ import annotations

import os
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
#: The options of each variant (``[removal.verify]``), by the suffix of its cases' names.
VARIANTS = {"": {}, "@thick": {"thickness_tolerance": 0.3}, "@whole": {"whole_object": True}}
SCENES = tuple(f"eight_people_{k}" for k in range(9)) + ("walkers", "argoverse")
CASES = tuple(scene + suffix for scene in SCENES for suffix in VARIANTS)


def argoverse_dir() -> Path | None:
    """The shared Argoverse frames, or None when they are not here."""
    shared = os.environ.get("DYNFILTER_SHARED")
    data = Path(shared) / "data" / "argoverse_kitti_peds" if shared else None
    return data if data is not None and (data / "velodyne").is_dir() else None


def scene(name: str) -> tuple[str, list] | None:
    """The strategy and sequence ``[(frame, detections), ...]`` of scene ``name``; None when its data is missing."""
    if name == "walkers":
        return "rgbd-cluster-nn", list(simulated_frames("walkers", frames=WALKERS_FRAMES))
    if name == "argoverse":
        data = argoverse_dir()
        if data is None:
            return None
        sensor = registry_factory("sensor", "kitti", path=str(data))
        detector = registry_factory("detector", "ground-truth")
        return "frustum", [(frame, detector.detect(frame)) for frame in sensor.frames()]
    count = int(name.rsplit("_", 1)[1])
    frame = eight_people_frame()
    return "rgbd-cluster-nn", [(frame, truth_detections(frame)[:count])]


def strategy_results(strategy_name: str, sequence: list) -> list:
    """The strategy's result of every frame (the verification's input)."""
    strategy = registry_factory("removal", strategy_name)
    return strategy, [strategy.remove(frame, detections) for frame, detections in sequence]


def verification_outputs(strategy, sequence: list, results: list, options: dict) -> dict[str, np.ndarray]:
    """Per frame: the removed indices; per detection its kept indices; every rejection (frame, detection
    index, points, reason): flattened with offsets."""
    from dynfilter.removal.person_verification import PersonVerifier, VerifyParams

    verifier = PersonVerifier(VerifyParams(**options), getattr(strategy, "sizes", None))
    removed, removed_offsets, kept, kept_offsets = [], [0], [], [0]
    rejected_rows, reasons = [], []
    for number, ((frame, detections), result) in enumerate(zip(sequence, results)):
        verified = verifier.apply(frame, detections, result)
        removed.append(verified.removed)
        removed_offsets.append(removed_offsets[-1] + len(verified.removed))
        for index in range(len(detections)):
            chosen = np.asarray(verified.per_detection.get(index, np.empty(0, dtype=np.int64)), dtype=np.int64)
            kept.append(chosen)
            kept_offsets.append(kept_offsets[-1] + len(chosen))
        for rejection in verified.rejected:
            rejected_rows.append((number, rejection.index, rejection.points))
            reasons.append(rejection.reason)
    return {
        "removed": np.concatenate(removed).astype(np.int32),
        "removed_offsets": np.asarray(removed_offsets, dtype=np.int64),
        "kept": np.concatenate(kept).astype(np.int32) if kept else np.empty(0, dtype=np.int32),
        "kept_offsets": np.asarray(kept_offsets, dtype=np.int64),
        "rejected": np.asarray(rejected_rows, dtype=np.int64).reshape(-1, 3),
        "reasons": np.asarray(reasons, dtype=str),
    }


def all_outputs(scenes=SCENES) -> dict[str, dict[str, np.ndarray]]:
    """``verification_outputs`` of every case whose data is here, by case name."""
    outputs = {}
    for name in scenes:
        found = scene(name)
        if found is None:
            continue
        strategy_name, sequence = found
        strategy, results = strategy_results(strategy_name, sequence)
        for suffix, options in VARIANTS.items():
            outputs[name + suffix] = verification_outputs(strategy, sequence, results, options)
    return outputs


#: The arrays of every case, concatenated in CASES order (sorted index lists stored as differences: small).
KEYS = ("removed", "removed_offsets", "kept", "kept_offsets", "rejected", "reasons")


def deltas(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Each segment of sorted ``values`` as its first value and the differences after it."""
    out = np.diff(values, prepend=0)
    starts = offsets[:-1][offsets[:-1] < offsets[1:]]
    out[starts] = values[starts]
    return out


def undeltas(stored: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The inverse of :func:`deltas`."""
    out = stored.astype(np.int64)
    for start, end in zip(offsets[:-1].tolist(), offsets[1:].tolist()):
        out[start:end] = np.cumsum(out[start:end])
    return out


def pack(outputs: dict[str, dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One set of arrays for all cases (``cases``: their names; ``sizes``: each case's length of each key)."""
    arrays = {"cases": np.asarray(list(outputs), dtype=str)}
    sizes = []
    for key in KEYS:
        parts = []
        for case_outputs in outputs.values():
            value = case_outputs[key]
            if key in ("removed", "kept"):
                value = deltas(value.astype(np.int64), case_outputs[f"{key}_offsets"]).astype(np.int32)
            parts.append(value)
        arrays[key] = np.concatenate(parts)
    for case_outputs in outputs.values():
        sizes.append([len(case_outputs[key]) for key in KEYS])
    arrays["sizes"] = np.asarray(sizes, dtype=np.int64)
    return arrays


def unpack(arrays: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """The inverse of :func:`pack`."""
    outputs = {}
    starts = np.zeros(len(KEYS), dtype=np.int64)
    for name, sizes in zip(arrays["cases"].tolist(), arrays["sizes"]):
        case_outputs = {key: arrays[key][start : start + size] for key, start, size in zip(KEYS, starts, sizes)}
        for key in ("removed", "kept"):
            case_outputs[key] = undeltas(case_outputs[key], case_outputs[f"{key}_offsets"]).astype(np.int32)
        outputs[name] = case_outputs
        starts += sizes
    return outputs


def main() -> None:
    outputs = all_outputs()
    for name, case_outputs in outputs.items():
        print(name, len(case_outputs["removed"]), "removed,", len(case_outputs["rejected"]), "rejected")
    np.savez_compressed(HERE / "verification_reference.npz", **pack(outputs))


if __name__ == "__main__":
    main()
