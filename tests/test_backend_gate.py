"""The consistency gate (plugins/backends/_gate.py): a registration that disagrees with the odometry
prior by more than the odometry can be wrong is rejected, and the backend carries on from the prior."""

import numpy as np
import pytest
from backend_scenes import ate_rmse, corridor_sequence, make_backend

from dynfilter.geometry import make_transform, transform_points
from dynfilter_backends._gate import ConsistencyGate, GateParams

SCAN_MATCHERS = ("simple-icp", "kiss-icp", "open3d", "small-gicp", "genz-icp")
BAD_FRAME = 8


def _with_one_displaced_scan(backend, sequence):
    """Feed the sequence, frame BAD_FRAME's scan displaced 1 m forward and turned 8 deg (as if the
    robot had been somewhere else): registration follows the scan, the odometry does not."""
    from scipy.spatial.transform import Rotation

    wrong = make_transform(Rotation.from_euler("z", 8, degrees=True).as_matrix(), [1.0, 0.0, 0.0])
    poses, reports = [], []
    for k, scan in enumerate(sequence.scans):
        if k == BAD_FRAME:
            scan = transform_points(wrong, scan)
        poses.append(backend.register(scan, motion_prior=sequence.odometry_deltas[k] if k else None))
        reports.append(backend.last_registration)
    return poses, reports


@pytest.mark.parametrize("name", SCAN_MATCHERS)
def test_gate_rejects_a_registration_the_odometry_contradicts(name):
    sequence = corridor_sequence(16)
    poses, reports = _with_one_displaced_scan(make_backend(name, planar=True), sequence)
    assert reports[BAD_FRAME].status == "gate-rejected"
    assert reports[BAD_FRAME].correction_m > reports[BAD_FRAME].bound_m
    # The frame keeps the prior's pose ...
    assert np.allclose(poses[BAD_FRAME], poses[BAD_FRAME - 1] @ sequence.odometry_deltas[BAD_FRAME], atol=1e-6)
    # ... no other frame is rejected, and tracking goes on as if the bad scan had been a good one.
    assert [k for k, r in enumerate(reports) if r is not None and r.status == "gate-rejected"] == [BAD_FRAME]
    assert ate_rmse(poses, sequence.poses) < 0.05
    # Without the gate the displaced scan is believed: the frame is off by about a metre.
    ungated, _ = _with_one_displaced_scan(make_backend(name, planar=True, gate=False), sequence)
    assert np.linalg.norm(ungated[BAD_FRAME][:3, 3] - sequence.poses[BAD_FRAME][:3, 3]) > 0.5


def test_bounds_grow_with_the_step_and_over_consecutive_rejections():
    gate = ConsistencyGate(
        GateParams(
            gate_translation_m=0.1,
            gate_translation_fraction=0.2,
            gate_rotation_deg=1.0,
            gate_rotation_fraction=0.1,
            gate_rotation_deg_per_m=2.0,
        )
    )
    step = make_transform(None, [2.0, 0.0, 0.0])
    assert gate.bounds(step) == pytest.approx((0.1 + 0.4, 1.0 + 4.0))
    predicted = np.eye(4)
    off = make_transform(None, [0.7, 0.0, 0.0])
    _, first = gate.judge(predicted, off, step)
    _, second = gate.judge(predicted, off, step)  # odometry over two steps may be off by twice as much
    assert first.status == "gate-rejected" and second.status == "registered"
    assert second.bound_m == pytest.approx(2 * first.bound_m)
    assert gate.rejections == 1
    # Without a prior there is nothing to compare with.
    pose, report = gate.judge(predicted, make_transform(None, [5.0, 0, 0]), None)
    assert report.status == "registered" and pose[0, 3] == 5.0
