"""Nothing we hand to a native library may abort the process (issue 14, item 1).

Priors as real recordings carry them -- KITTI pose text at 6 and at 10 significant
digits read through ``calib.txt``'s ``Tr`` by the ``kitti`` sensor, rotations from
quaternions normalised only to 1e-6 -- and a deliberately non-rigid one go through
every backend. Sophus (inside KISS-ICP and GenZ-ICP) aborts with SIGABRT (exit 134)
on a rotation off by 1e-10, which would take pytest down with it, so every native
call runs in a subprocess and an abort is a failed test.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from backend_scenes import corridor_sequence

from dynfilter.backend_guard import GuardedBackend
from dynfilter.geometry import invert, rigid_transform, rigidity_error
from dynfilter.types import Frame

TESTS = Path(__file__).resolve().parent
BACKENDS = ("simple-icp", "kiss-icp", "open3d", "small-gicp", "genz-icp", "odometry")
FRAMES = 6

#: KITTI's velodyne -> camera 0 axes (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo) with a small
#: mounting rotation and offset, as in a real calib.txt.
_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _mounting() -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = _AXES @ Rotation.from_euler("xyz", [0.4, -0.7, 0.3], degrees=True).as_matrix()
    T[:3, 3] = [-0.004, -0.076, -0.27]
    return T


def _text(matrix: np.ndarray, digits: int) -> str:
    return " ".join(f"{value:.{digits}g}" for value in matrix[:3].ravel())


def write_kitti_folder(root: Path, digits: int, odometry_scale_frame: int | None = None) -> Path:
    """A KITTI odometry-style folder of the test corridor: velodyne/*.bin, calib.txt (P2, Tr), and
    odometry.txt / poses.txt as camera-0 poses written with ``digits`` significant digits.
    ``odometry_scale_frame``: that frame's odometry pose gets a 2.5x scaled rotation (not rigid)."""
    sequence = corridor_sequence(FRAMES)
    (root / "velodyne").mkdir(parents=True)
    for k, scan in enumerate(sequence.scans):
        intensity = np.zeros((len(scan), 1), dtype=np.float32)
        np.hstack([scan, intensity]).astype(np.float32).tofile(root / "velodyne" / f"{k:06d}.bin")
    Tr = _mounting()
    (root / "calib.txt").write_text(
        f"P2: 718.856 0 607.1928 45.38225 0 718.856 185.2157 -0.1130887 0 0 1 0.003779761\nTr: {_text(Tr, digits)}\n"
    )
    odometry, truth, pose = [], [], np.eye(4)
    for k in range(FRAMES):
        pose = pose @ sequence.odometry_deltas[k]
        camera = Tr @ pose @ invert(Tr)
        if k == odometry_scale_frame:
            camera = camera.copy()
            camera[:3, :3] *= 2.5
        odometry.append(_text(camera, digits))
        truth.append(_text(Tr @ sequence.poses[k] @ invert(Tr), digits))
    (root / "odometry.txt").write_text("\n".join(odometry) + "\n")
    (root / "poses.txt").write_text("\n".join(truth) + "\n")
    return root


def quaternion_rotation(q: np.ndarray) -> np.ndarray:
    """The quaternion (x, y, z, w) as a matrix in the homogeneous form, as a reader that trusts its
    input's normalisation computes it: off a rotation by about twice the norm's error."""
    x, y, z, w = q
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), w * w - x * x + y * y - z * z, 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), w * w - x * x - y * y + z * z],
        ]
    )


def quaternion_priors() -> list[np.ndarray]:
    """The test corridor's odometry motions with rotations from quaternions normalised to 1e-6 only."""
    from scipy.spatial.transform import Rotation

    priors = []
    for delta in corridor_sequence(FRAMES).odometry_deltas:
        q = Rotation.from_matrix(delta[:3, :3]).as_quat() * (1.0 + 1e-6)
        prior = delta.copy()
        prior[:3, :3] = quaternion_rotation(q)
        priors.append(prior)
    return priors


#: Run in a subprocess: one backend, every prior source, each frame's prior exactly as
#: today's pipeline computes it from the sensor's raw odometry (no conditioning of ours).
_CHILD = r"""
import json, sys
import numpy as np
from dynfilter.config import build_provider
from dynfilter.errors import InputError
backend_name, folders, quaternion_file = sys.argv[1], sys.argv[2].split(","), sys.argv[3]
def ate(poses, truth):
    return float(np.sqrt(np.mean([np.sum((p[:3, 3] - t[:3, 3]) ** 2) for p, t in zip(poses, truth)])))
results = {}
for folder in folders:
    frames = list(build_provider("sensor", "kitti", path=folder, images=False).frames())
    backend = build_provider("backend", backend_name)
    poses = []
    for k, frame in enumerate(frames):
        prior = None if k == 0 else np.linalg.inv(frames[k - 1].odometry) @ frame.odometry
        print(f"{folder}: frame {k}, prior off a rotation by "
              f"{0 if prior is None else np.abs(prior[:3, :3].T @ prior[:3, :3] - np.eye(3)).max():.2g}",
              file=sys.stderr, flush=True)
        poses.append(backend.register(frame.points, motion_prior=prior))
    results[folder] = ate(poses, [f.ground_truth.pose for f in frames])
quaternion = np.load(quaternion_file, allow_pickle=True)
backend = build_provider("backend", backend_name)
poses = [backend.register(scan, motion_prior=None if k == 0 else quaternion["priors"][k])
         for k, scan in enumerate(quaternion["scans"])]
results["quaternion"] = ate(poses, quaternion["truth"])
try:
    backend.register(quaternion["scans"][-1], motion_prior=np.diag([2.5, 2.5, 2.5, 1.0]))
    results["non-rigid"] = "accepted"
except InputError as error:
    results["non-rigid"] = str(error)
print(json.dumps(results))
"""


@pytest.fixture(scope="module")
def prior_sources(tmp_path_factory) -> tuple[list[Path], Path]:
    root = tmp_path_factory.mktemp("native")
    folders = [write_kitti_folder(root / f"kitti-{digits}", digits) for digits in (6, 10)]
    sequence = corridor_sequence(FRAMES)
    quaternion = root / "quaternion.npz"
    np.savez(
        quaternion,
        scans=np.array(sequence.scans, dtype=object),
        priors=np.array(quaternion_priors()),
        truth=np.array(sequence.poses),
    )
    return folders, quaternion


def test_the_prior_sources_are_as_real_ones_are(prior_sources):
    """The inputs are what the issue describes: close to a rotation, not exactly one."""
    from dynfilter.config import build_provider

    folders, _ = prior_sources
    for folder, low, high in ((folders[0], 1e-8, 1e-4), (folders[1], 1e-13, 1e-8)):
        frames = list(build_provider("sensor", "kitti", path=folder, images=False).frames())
        errors = [rigidity_error(np.linalg.inv(a.odometry) @ b.odometry) for a, b in zip(frames, frames[1:])]
        assert low < max(errors) < high, (folder.name, errors)
    assert 1e-7 < max(rigidity_error(prior) for prior in quaternion_priors()) < 1e-5


@pytest.mark.parametrize("backend", BACKENDS)
def test_real_priors_never_abort_a_backend(backend, prior_sources):
    folders, quaternion = prior_sources
    child = subprocess.run(
        [sys.executable, "-c", _CHILD, backend, ",".join(map(str, folders)), str(quaternion)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=TESTS,
    )
    assert child.returncode == 0, (
        f"{backend}: exit {child.returncode} (134: SIGABRT, a native assertion); last output:\n"
        + "\n".join(child.stderr.splitlines()[-6:])
    )
    results = json.loads(child.stdout.splitlines()[-1])
    # Conditioned, not thrown away: each registration tracks the corridor (odometry alone: 1.4 cm).
    for source in [str(f) for f in folders] + ["quaternion"]:
        assert results[source] < 0.05, (backend, source, results[source])
    # A matrix that is not a rotation is refused with an InputError naming the backend, not fixed.
    assert "not a rigid transform" in results["non-rigid"] and backend in results["non-rigid"]


_PIPELINE_CHILD = r"""
import sys
from dynfilter.errors import InputError
from dynfilter.pipeline import run_pipeline
try:
    summary = run_pipeline({"sensor": {"name": "kitti", "path": sys.argv[1], "images": False},
                            "backend": {"name": sys.argv[2]}, "rerun": {"enabled": False}},
                           output_dir=sys.argv[3])
    print("ran", summary["frames"], summary["planar"], summary["gate_rejections"], summary["backend_fallbacks"])
except InputError as error:
    print("InputError:", error)
"""


def _run_pipeline(folder: Path, backend: str, out: Path) -> str:
    child = subprocess.run(
        [sys.executable, "-c", _PIPELINE_CHILD, str(folder), backend, str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert child.returncode == 0, f"exit {child.returncode}:\n" + "\n".join(child.stderr.splitlines()[-6:])
    return child.stdout.strip().splitlines()[-1]


def test_pipeline_runs_a_10_digit_kitti_folder_with_the_default_backend(tmp_path):
    folder = write_kitti_folder(tmp_path / "corridor", 10)
    # KITTI-style folder with odometry.txt: a ground robot, so planar resolves to true; summary.json
    # counts the gate's rejections and the backend's fallbacks (none here).
    assert _run_pipeline(folder, "kiss-icp", tmp_path / "run") == f"ran {FRAMES} True 0 0"


def test_non_rigid_odometry_is_an_input_error_naming_frame_and_file(tmp_path):
    folder = write_kitti_folder(tmp_path / "scaled", 10, odometry_scale_frame=3)
    line = _run_pipeline(folder, "kiss-icp", tmp_path / "run")
    assert line.startswith("InputError:"), line
    assert "frame 3" in line and "kitti" in line and str(folder) in line and "not a rigid transform" in line


class _FailingOnFrame:
    """A real backend whose library fails on one frame (as a C++ exception surfaces in Python)."""

    def __init__(self, backend, failing_call: int):
        self.backend, self.failing_call, self.calls = backend, failing_call, 0

    def register(self, points, *, point_times=None, motion_prior=None):
        self.calls += 1
        if self.calls == self.failing_call:
            raise RuntimeError("small_gicp: too few correspondences")
        return self.backend.register(points, point_times=point_times, motion_prior=motion_prior)

    @property
    def last_registration(self):
        return getattr(self.backend, "last_registration", None)


def test_a_backend_failing_on_one_frame_falls_back_to_the_prior_and_the_run_goes_on():
    from backend_scenes import ate_rmse, make_backend

    sequence = corridor_sequence(FRAMES)
    from dynfilter.plugins import load_registry

    guarded = GuardedBackend(
        _FailingOnFrame(make_backend("small-gicp", planar=True), failing_call=3),
        load_registry().get("backend", "small-gicp"),
    )
    poses, reports = [], []
    for k, scan in enumerate(sequence.scans):
        frame = Frame(k, 0.1 * k, scan)
        prior = sequence.odometry_deltas[k] if k else None
        pose, report = guarded.register(frame, scan, None, prior)
        poses.append(pose)
        reports.append(report)
        if k == 2:
            assert report.status == "fallback" and "too few correspondences" in frame.warnings[0]
            assert np.allclose(pose, poses[1] @ prior)
    summary = guarded.summary()
    assert summary["backend_fallbacks"] == 1 and summary["backend_fallback_frames"] == [2]
    # The frame after gets the motion of both frames as its prior: tracking goes on.
    assert reports[3].status == "registered"
    assert ate_rmse(poses, sequence.poses) < 0.03


def test_rigid_transform_tolerance():
    rotation = rigid_transform(
        np.vstack(
            [
                np.hstack([quaternion_rotation(np.array([0.1, 0.2, 0.3, 0.927362]) * (1 + 1e-6)), np.zeros((3, 1))]),
                [0, 0, 0, 1],
            ]
        )
    )
    assert rigidity_error(rotation) < 1e-12
    for bad in (
        np.diag([2.5, 2.5, 2.5, 1.0]),
        np.array([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
        np.diag([1.0, 1.0, -1.0, 1.0]),
        np.full((4, 4), np.nan),
    ):
        with pytest.raises(ValueError):
            rigid_transform(bad)
