"""Our ``kiss-icp`` backend against KISS-ICP's own API on the same scans (issue 14, item 3).

KISS-ICP's own: ``kiss_icp.kiss_icp.KissICP`` with ``KISSConfig`` defaults (voxel size
max_range / 100 as its pipeline sets it, every scan into its local map, adaptive
threshold, constant-velocity prediction). Ours: the backend's defaults with ``planar``
as the pipeline resolves it on the simulator (a ground robot), without the odometry
prior (the same information as KISS-ICP's own) and with it (the pipeline's default).
Both get the same scans and point times of the held-out worlds (``--seeds``: tuning
seeds 0-11 only, see examples/bench_heldout.py), cached by examples/bench_backend_worlds.py.

    python examples/compare_kiss_icp_own.py --seeds 0 1 2 3 --first 200 --out bench_results/kiss_icp_own.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dynfilter.config import build_provider
from dynfilter.evaluation import trajectory_errors
from dynfilter.geometry import invert

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from backend_scenes import kiss_icp_own_poses  # noqa: E402
from bench_backend_worlds import CACHE, world_frames  # noqa: E402


def ours(world: dict, use_prior: bool) -> list:
    backend = build_provider("backend", "kiss-icp", planar=True, use_prior=use_prior)
    odometry = world["odometry"]
    return [
        backend.register(
            points,
            point_times=world["times"][k],
            motion_prior=None if k == 0 else invert(odometry[k - 1]) @ odometry[k],
        )
        for k, points in enumerate(world["points"])
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--first", type=int, default=200)
    parser.add_argument("--cache", type=Path, default=CACHE)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    rows = {}
    for seed in args.seeds:
        world = world_frames(seed, args.frames, args.cache)
        world = {key: value[: args.first] if isinstance(value, list) else value for key, value in world.items()}
        truth = world["truth"]
        row = {
            "kind": world["world"]["kind"],
            "kiss_icp_own_ate_m": trajectory_errors(kiss_icp_own_poses(world["points"], world["times"]), truth)[
                "ate_rmse_m"
            ],
            "ours_without_prior_ate_m": trajectory_errors(ours(world, False), truth)["ate_rmse_m"],
            "ours_default_ate_m": trajectory_errors(ours(world, True), truth)["ate_rmse_m"],
        }
        rows[seed] = {key: round(value, 4) if isinstance(value, float) else value for key, value in row.items()}
        print(seed, rows[seed], flush=True)
    if args.out:
        args.out.write_text(json.dumps({"seeds": args.seeds, "frames": args.first, "runs": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
