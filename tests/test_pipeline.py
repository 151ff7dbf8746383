"""The pipeline loop end to end on the simulated corridor."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pipeline_helpers import TamperingObserver, registry_with_test_plugins, removed_equal

from dynfilter.config import validate_config
from dynfilter.outputs import read_map, read_removed, read_trajectory
from dynfilter.pipeline import Pipeline, run_pipeline

EXPERIMENT_1 = {
    "sensor": {"name": "simulated-corridor", "preset": "experiment-1"},
    "detector": {"name": "ground-truth"},
    "removal": {"name": "frustum"},
    "backend": {"name": "simple-icp"},
    "rerun": {"enabled": False},
}
CONTINUOUS = {
    "sensor": {"name": "simulated-corridor", "preset": "continuous", "frames": 12},
    "detector": {"name": "ground-truth"},
    "removal": {"name": "frustum"},
    "backend": {"name": "simple-icp"},
    "output": {"flush_every": 4},
    "rerun": {"enabled": False},
}


def test_experiment_1_removes_people_and_writes_outputs(tmp_path):
    summary = run_pipeline(EXPERIMENT_1, output_dir=tmp_path)
    assert summary["complete"] and summary["frames"] == 7
    for name in ("map.ply", "trajectory.tum", "removed.npz", "summary.json", "metrics.json"):
        assert (tmp_path / name).is_file(), name
    removal = summary["metrics"]["removal"]["in_view"]
    assert removal["recall"] >= 0.95 and removal["static_preservation"] >= 0.99
    assert set(summary["timings_ms"]) >= {"read", "detect", "remove", "register", "map", "observe"}
    # A pass of the frame loop holds at least the main thread's stages (detection may overlap), and the
    # finish is counted apart.
    throughput = summary["throughput"]
    stage_sum = sum(summary["timings_ms"][stage]["mean"] for stage in ("remove", "register", "observe"))
    assert throughput["frame_wall_ms"]["mean"] >= stage_sum
    assert throughput["frames_per_s"] == pytest.approx(1000.0 / throughput["frame_wall_ms"]["mean"])
    assert throughput["finish_s"] > 0
    assert json.loads((tmp_path / "summary.json").read_text())["throughput"] == throughput
    removed = read_removed(tmp_path / "removed.npz")
    assert sorted(removed) == list(range(7))
    assert sum(len(v) for v in removed.values()) == summary["points_removed"]
    assert len(read_trajectory(tmp_path / "trajectory.tum")[1]) == 7
    assert len(read_map(tmp_path / "map.ply")) > 1000


def test_map_stage_is_the_time_observers_spend_getting_the_map(tmp_path):
    lidar_only = {
        **CONTINUOUS,
        "sensor": {**CONTINUOUS["sensor"], "render_images": False},
        "detector": {"name": "none"},
        "removal": {"name": "none"},
    }
    # flush_every = 4: the output writer takes the map every 4th frame, and only then.
    summary = run_pipeline(lidar_only, output_dir=tmp_path / "every4")
    pipeline_map = summary["timings_ms"]["map"]
    assert pipeline_map["median"] == 0.0 and pipeline_map["mean"] > 0.0
    never = run_pipeline({**lidar_only, "output": {"flush_every": 0}}, output_dir=tmp_path / "never")
    assert never["timings_ms"]["map"]["mean"] == 0.0


def test_the_map_is_fetched_once_per_frame_however_many_observers_want_it(tmp_path):
    # Every frame both the output writer (flush_every = 1) and rerun (map_every = 1) take
    # the map, and the end of the run takes it twice more.
    config = validate_config({**CONTINUOUS, "output": {"flush_every": 1}, "rerun": {"enabled": True, "map_every": 1}})
    pipeline = Pipeline(config, tmp_path)
    fetches = []
    backend_map = pipeline.backend.map_points
    pipeline.backend.map_points = lambda: fetches.append(1) or backend_map()
    summary = pipeline.run()
    assert summary["frames"] == 12 and len(fetches) == 12
    assert len(read_map(tmp_path / "map.ply")) == len(backend_map())


def test_baseline_removes_nothing(tmp_path):
    summary = run_pipeline(
        {**EXPERIMENT_1, "detector": {"name": "none"}, "removal": {"name": "none"}}, output_dir=tmp_path
    )
    assert summary["points_removed"] == 0
    assert summary["metrics"]["removal"]["overall"]["recall"] == 0.0


def test_rerun_and_overlap_do_not_change_results(tmp_path):
    plain = tmp_path / "plain"
    run_pipeline({**CONTINUOUS, "pipeline": {"overlap": False}}, output_dir=plain)
    variants = {
        "rerun": {**CONTINUOUS, "rerun": {"enabled": True, "map_every": 2}, "pipeline": {"overlap": False}},
        "overlap": {**CONTINUOUS, "pipeline": {"overlap": True}},
        "default": CONTINUOUS,  # overlapped when the machine has 2+ cores
    }
    for name, config in variants.items():
        run_pipeline(config, output_dir=tmp_path / name)
        assert removed_equal(read_removed(plain / "removed.npz"), read_removed(tmp_path / name / "removed.npz")), name
        _, a = read_trajectory(plain / "trajectory.tum")
        _, b = read_trajectory(tmp_path / name / "trajectory.tum")
        assert np.array_equal(np.stack(a), np.stack(b)), name
    assert (tmp_path / "rerun" / "recording.rrd").stat().st_size > 10_000


def test_observers_cannot_modify_the_data(tmp_path):
    config = validate_config(CONTINUOUS | {"sensor": {**CONTINUOUS["sensor"], "frames": 2}})
    observer = TamperingObserver()
    config.registry.manager.register(observer)
    try:
        Pipeline(config, tmp_path).run()
    finally:
        config.registry.manager.unregister(observer)
    assert len(observer.errors) == 6 and all("read-only" in e for e in observer.errors)


@pytest.mark.parametrize("error", ["interrupt", "exception"])
def test_an_interrupted_run_keeps_valid_outputs(tmp_path, error):
    registry = registry_with_test_plugins()
    config = validate_config(
        {**CONTINUOUS, "sensor": {"name": "interrupting-corridor", "fail_at": 6, "error": error}}, registry=registry
    )
    expected = KeyboardInterrupt if error == "interrupt" else RuntimeError
    with pytest.raises(expected):
        Pipeline(config, tmp_path).run()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] is False and summary["frames"] == 6
    assert sorted(read_removed(tmp_path / "removed.npz")) == list(range(6))
    assert len(read_trajectory(tmp_path / "trajectory.tum")[1]) == 6
    assert len(read_map(tmp_path / "map.ply")) > 0


def test_non_finite_points_are_ignored_and_indices_stay_full_scan(tmp_path):
    from dynfilter.engine import Engine, EngineState
    from dynfilter.removal import NoRemoval, RemovalStage

    config = validate_config(EXPERIMENT_1)
    sensor = config.stages["sensor"].build()
    frame = next(iter(sensor.frames()))
    detections = config.stages["detector"].build().detect(frame)

    def removed(frame, strategy):
        engine = Engine(config.stages["backend"].build(), removal=RemovalStage(strategy))
        return engine.step(frame, EngineState(), detections).removal.removed

    clean = removed(frame, config.stages["removal"].build())
    frame.points = frame.points.copy()
    frame.points[::50] = np.nan  # every 50th point corrupt
    dirty = removed(frame, config.stages["removal"].build())
    assert not np.isin(np.arange(0, len(frame.points), 50), dirty).any()
    assert set(dirty) <= set(clean) and len(dirty) >= 0.9 * len(clean)
    assert "non-finite" in frame.warnings[-1]
    assert len(removed(frame, NoRemoval())) == 0


def test_the_default_thread_plan_follows_the_cores():
    from dynfilter.thread_plan import available_cores, thread_plan

    yolo = validate_config({**CONTINUOUS, "detector": {"name": "yolo"}, "backend": {"name": "kiss-icp"}})
    # Two cores, overlapped: one for the backend's registration, the other for the detector.
    plan = thread_plan(yolo, cores=2)
    assert plan.overlap
    assert plan.detector_threads == 1
    assert thread_plan(yolo, cores=8).detector_threads == 7
    # One core: nothing to overlap with, and onnxruntime keeps its own thread choice.
    single = thread_plan(yolo, cores=1)
    assert not single.overlap and single.detector_threads is None
    # What the config says is kept: overlap off, or the detector's threads set.
    off = validate_config({**CONTINUOUS, "detector": {"name": "yolo"}, "pipeline": {"overlap": False}})
    assert not thread_plan(off, cores=2).overlap
    pinned = validate_config({**CONTINUOUS, "detector": {"name": "yolo", "intra_op_threads": 2}})
    assert thread_plan(pinned, cores=2).overlap and thread_plan(pinned, cores=2).detector_threads is None
    # A detector without the option (ground truth) is overlapped all the same.
    assert thread_plan(validate_config(CONTINUOUS), cores=2).detector_threads is None
    assert available_cores() >= 1


def test_a_default_run_reports_its_thread_plan(tmp_path):
    from dynfilter.thread_plan import available_cores

    summary = run_pipeline({**CONTINUOUS, "sensor": {**CONTINUOUS["sensor"], "frames": 3}}, output_dir=tmp_path)
    assert summary["threads"]["overlap"] == (available_cores() >= 2)
    assert summary["threads"]["cores"] == available_cores()


def test_two_runs_at_once_in_one_process_see_only_their_own_observers(tmp_path):
    """Observers live on a plugin manager per run: a batch worker or a notebook running two
    pipelines at once gets two folders that each hold exactly their own run."""
    import threading

    lidar_only = {
        **CONTINUOUS,
        "sensor": {**CONTINUOUS["sensor"], "render_images": False},
        "detector": {"name": "none"},
        "removal": {"name": "none"},
        "output": {"flush_every": 1},
    }
    frames = {"short": 6, "long": 12}
    pipelines = {
        name: Pipeline(validate_config(lidar_only), tmp_path / name, max_frames=count) for name, count in frames.items()
    }
    summaries, errors = {}, []
    start = threading.Barrier(len(pipelines))

    def run(name):
        try:
            start.wait(timeout=60)  # both runs are in their frame loops at the same time
            summaries[name] = pipelines[name].run()
        except Exception as error:  # reported by the assertion below
            errors.append(error)

    threads = [threading.Thread(target=run, args=(name,)) for name in frames]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=300)
    assert not errors, errors
    for name, count in frames.items():
        assert summaries[name]["frames"] == count
        assert sorted(read_removed(tmp_path / name / "removed.npz")) == list(range(count))
        assert len(read_trajectory(tmp_path / name / "trajectory.tum")[1]) == count


def test_every_observer_finishes_when_one_fails_and_the_first_error_is_raised():
    """A bad backend map stopped the overview first, and the observers after it (the output writer,
    the scans) never flushed."""
    from dynfilter.hookspecs import hookimpl
    from dynfilter.observers import RunObservers

    finished = []

    class Failing:
        def __init__(self, name):
            self.name = name

        @hookimpl
        def dynfilter_run_finished(self, run, summary, interrupted):
            finished.append(self.name)
            raise RuntimeError(f"{self.name} failed")

    class Writer:
        @hookimpl
        def dynfilter_run_finished(self, run, summary, interrupted):
            finished.append("writer")

    observers = RunObservers([Writer(), Failing("first"), Failing("second")])  # pluggy: last registered first
    with pytest.raises(RuntimeError, match="second failed"):
        observers.finished(None, {}, False)
    assert finished == ["second", "first", "writer"]


def test_a_third_party_wrapper_of_the_finish_hook_still_wraps_it():
    """A plugin's ``hookwrapper`` is a generator only pluggy can drive: with one, pluggy runs the hook."""
    from dynfilter.hookspecs import hookimpl
    from dynfilter.observers import RunObservers

    seen = []

    class Wrapper:
        @hookimpl(hookwrapper=True)
        def dynfilter_run_finished(self, run, summary, interrupted):
            seen.append("before")
            yield
            seen.append("after")

    class Writer:
        @hookimpl
        def dynfilter_run_finished(self, run, summary, interrupted):
            seen.append("writer")

    RunObservers([Writer(), Wrapper()]).finished(None, {}, False)
    assert seen == ["before", "writer", "after"]
