"""Per-person diagnostic of person removal on the Argoverse frames: where recall is lost, where false points come from.

For every labelled person within ``--max-range`` metres (median horizontal range of
their points) with points in the camera's view: the in-view points of their 3D box,
how many were removed, and why the others were not -- stage by stage of the removal
(the detector's boxes, default the ``ground-truth`` ones):

* ``no detection``: no box of this person;
* ``outside box``: the point projects outside the person's box (arms, head, the image edge);
* ``depth/side``: in the box, but not among the strategy's seeds (outside the depth range
  chosen for the box, or sideways beyond the class's radius);
* ``floor cut``: a seed, dropped as floor (below the local floor + ``floor_clearance``);
* ``verification``: kept by the strategy, then rejected or cut by ``[removal.verify]``.

And the points the person's detection removed that are no person's (``false``), by kind:
``ground`` (less than 0.2 m above the floor the strategy found under the person),
``behind`` / ``front`` (more than 0.5 m past / before the person's median depth),
``beside`` (the rest: at the person's depth -- a car door, a neighbour's unlabelled part).

``--labels centre`` reads each 3D box's ``location`` as its centre (see
``eval_real_data.argoverse_label_check``: the labels' 2D boxes sit exactly half a box
height below the 3D boxes read as bottom-centred).

Run: ``python examples/diagnose_real_removal.py [--frames 0,1,2] [--labels centre]
[--removal '{"floor_clearance": 0.2}'] [--verify '{"enabled": false}'] [--detector yolo]
[--detector-options '{"tiles": "2x1"}']``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_real_data as evaluation  # noqa: E402

from dynfilter.config import build_provider as build  # noqa: E402
from dynfilter.projection import project_points  # noqa: E402
from dynfilter.removal.camera_inputs import detection_region  # noqa: E402
from dynfilter.removal.detection_removal import DetectionItem  # noqa: E402
from dynfilter.removal.floor import local_floor_height  # noqa: E402
from dynfilter.removal.person_verification import PersonVerifier, VerifyParams  # noqa: E402

MISSED = ("no detection", "outside box", "depth/side", "floor cut", "verification")
FALSE = ("ground", "behind", "front", "beside")
#: A false point this close above the person's floor is ground; this far off their depth is behind / in front, m.
GROUND_HEIGHT, DEPTH_SLACK = 0.2, 0.5


def diagnose_frame(frame, detections, strategy, verifier, ids, max_range):
    """Per-person rows of one frame (see the module docstring)."""
    points = frame.points
    view = frame.cameras[0]
    projection = project_points(points, view.T_camera_lidar, view.intrinsics)
    in_view = projection.in_image
    ranges = np.hypot(points[:, 0], points[:, 1])
    items = [
        DetectionItem(i, d, view, detection_region(d, view, frame.index), strategy.sizes[d.class_name])
        for i, d in enumerate(detections)
    ]
    items = [item for item in items if item.region is not None]
    after_strategy = strategy.remove(frame, detections)
    seeded = strategy.seeds(items) if items else {}  # after remove(): the frame's projections are set up
    final = verifier.apply(frame, detections, after_strategy) if verifier else after_strategy
    removed = np.zeros(len(points), dtype=bool)
    removed[final.removed] = True
    mask = lambda indices: np.isin(np.arange(len(points)), np.asarray(indices, dtype=np.int64))  # noqa: E731
    people = [i for i, c in frame.ground_truth.instance_classes.items() if c == evaluation.PERSON]
    by_instance = {d.instance_id: i for i, d in enumerate(detections) if d.instance_id is not None}
    if not by_instance:  # a real detector: the box holding most of the person's in-view points
        by_instance = _boxes_by_share(detections, people, ids, projection)
    rejected = {r.index: r.reason for r in final.rejected}
    rows = []
    for instance in people:
        mine = ids == instance
        visible = mine & in_view
        if not visible.any() or float(np.median(ranges[mine])) > max_range:
            continue
        index = by_instance.get(instance)
        missed = dict.fromkeys(MISSED, 0)
        false = dict.fromkeys(FALSE, 0)
        lost = visible & ~removed
        if index is None:
            missed["no detection"] = int(lost.sum())
        else:
            x1, y1, x2, y2 = detections[index].box
            uv = projection.uv
            in_box = in_view & (uv[:, 0] >= x1) & (uv[:, 0] < x2) & (uv[:, 1] >= y1) & (uv[:, 1] < y2)
            seeds = mask(seeded.get(index, []))
            kept = mask(after_strategy.per_detection.get(index, []))
            missed["outside box"] = int((lost & ~in_box).sum())
            missed["depth/side"] = int((lost & in_box & ~seeds).sum())
            missed["floor cut"] = int((lost & in_box & seeds & ~kept).sum())
            missed["verification"] = int((lost & in_box & kept).sum())
            taken = np.asarray(final.per_detection.get(index, []), dtype=np.int64)
            taken = taken[in_view[taken] & (ranges[taken] <= max_range) & (ids[taken] <= 0)]
            centre = np.median(points[mine, :2], axis=0)
            floor = local_floor_height(
                points, centre, inner_radius=0.4, outer_radius=2.5, ceiling=float(points[mine, 2].min()) + 0.1
            )
            depth = float(np.median(projection.depth[visible]))
            for p in taken:
                if floor is not None and points[p, 2] < floor + GROUND_HEIGHT:
                    false["ground"] += 1
                elif projection.depth[p] > depth + DEPTH_SLACK:
                    false["behind"] += 1
                elif projection.depth[p] < depth - DEPTH_SLACK:
                    false["front"] += 1
                else:
                    false["beside"] += 1
        rows.append(
            {
                "frame": frame.index,
                "id": int(instance),
                "distance_m": round(float(np.median(ranges[mine])), 1),
                "points": int(visible.sum()),
                "removed": int((visible & removed).sum()),
                **{f"missed {k}": v for k, v in missed.items()},
                **{f"false {k}": v for k, v in false.items()},
                "verification says": rejected.get(index, ""),
            }
        )
    evaluated = in_view & (ranges <= max_range)
    return rows, int((evaluated & removed & (ids <= 0)).sum())


def _boxes_by_share(detections, people, ids, projection) -> dict[int, int]:
    found = {}
    for instance in people:
        visible = (ids == instance) & projection.in_image
        if not visible.any():
            continue
        uv = projection.uv[visible]
        shares = [
            float(np.mean((uv[:, 0] >= x1) & (uv[:, 0] < x2) & (uv[:, 1] >= y1) & (uv[:, 1] < y2)))
            for x1, y1, x2, y2 in (d.box for d in detections)
        ]
        if shares and max(shares) >= evaluation.DETECTED_SHARE:
            found[instance] = int(np.argmax(shares))
    return found


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="0,1,2")
    parser.add_argument("--labels", choices=evaluation.LABEL_ORIGINS, default="bottom")
    parser.add_argument("--detector", default="ground-truth")
    parser.add_argument("--detector-options", default="{}", help="the detector's options (JSON)")
    parser.add_argument("--strategy", default="frustum")
    parser.add_argument("--removal", default="{}", help="the strategy's options (JSON)")
    parser.add_argument("--verify", default="{}", help="[removal.verify] options (JSON)")
    parser.add_argument("--max-range", type=float, default=40.0)
    args = parser.parse_args(argv)
    evaluation._ensure_model_dir()
    data = evaluation.shared_dir() / "data" / "argoverse_kitti_peds"
    frames = {int(f) for f in args.frames.split(",")}
    verify = json.loads(args.verify)
    detector = build("detector", args.detector, **json.loads(args.detector_options))
    rows, false_points = [], 0
    for frame in build("sensor", "kitti", path=data).frames():
        if frame.index not in frames:
            continue
        strategy = build("removal", args.strategy, **json.loads(args.removal))
        verifier = PersonVerifier(VerifyParams(**verify), strategy.sizes) if verify.get("enabled", True) else None
        ids = evaluation.argoverse_person_ids(frame, data, args.labels)
        frame_rows, other = diagnose_frame(frame, detector.detect(frame), strategy, verifier, ids, args.max_range)
        rows += frame_rows
        false_points += other
    rows.sort(key=lambda r: (r["frame"], r["distance_m"]))
    columns = list(rows[0]) if rows else []
    print(evaluation.format_rows(rows, columns))
    total = {k: sum(r[k] for r in rows) for k in columns if k not in ("frame", "id", "distance_m", "verification says")}
    print(f"\ntotal: {total} (a false point two people's detections removed counts for both)")
    removed_person = total["removed"]
    print(
        f"recall {removed_person / max(total['points'], 1):.3f}; points removed in view within {args.max_range:g} m "
        f"that are no person's: {false_points} (precision counts other people's points as right, so it is at least "
        f"{removed_person / max(removed_person + false_points, 1):.3f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
