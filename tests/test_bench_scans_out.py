"""examples/bench_scans_out.py's KISS-ICP config: what KISS-ICP's own loader reads from it is what
dynfilter's kiss-icp backend runs KISS-ICP with (the rule it was chosen by)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from dynfilter.config import build_provider

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import bench_scans_out  # noqa: E402  (examples/ is not a package)


def test_indoor_config_is_read_by_kiss_icp_as_the_backends_config(tmp_path):
    from kiss_icp.config import load_config

    loaded = load_config(bench_scans_out.kiss_config_file("indoor", tmp_path)).model_dump()
    backend = build_provider("backend", "kiss-icp").config.model_dump()
    loaded.pop("out_dir"), backend.pop("out_dir")
    assert loaded == backend
    assert loaded["mapping"]["voxel_size"] == 0.25 and loaded["data"]["max_range"] == 30.0
    assert bench_scans_out.kiss_config_file("default", tmp_path) is None  # KISS-ICP's own defaults


def test_height_band_copy_keeps_the_band_points_of_every_scan(tmp_path):
    source = tmp_path / "in"
    (source / "velodyne").mkdir(parents=True)
    rng = np.random.default_rng(0)
    scans = [rng.uniform(-2.0, 2.0, size=(500, 4)).astype(np.float32) for _ in range(3)]
    for index, scan in enumerate(scans):
        scan.tofile(source / "velodyne" / f"{index:06d}.bin")
    copy = bench_scans_out.height_band_copy(source, tmp_path / "band", (-0.5, 1.3))
    read = bench_scans_out.exported_scans("kitti-band", copy)
    assert len(read) == len(scans)
    for scan, kept in zip(scans, read):
        inside = scan[(scan[:, 2] >= -0.5) & (scan[:, 2] <= 1.3), :3]
        assert 0 < len(inside) < len(scan)
        np.testing.assert_array_equal(kept, inside)
