"""The core's frame source: one policy for corrupt frames, read-ahead, max_frames, live sensors."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from test_sensor_kitti import make_sensor, write_kitti_folder

from dynfilter.config import validate_config
from dynfilter.errors import ConfigError, CorruptFrame, InputError
from dynfilter.frame_source import FrameSource, is_recorded
from dynfilter.providers import LiveSensor, RecordedSensor
from dynfilter.types import Frame


def truncate(path, count: int = 6) -> None:
    path.write_bytes(path.read_bytes()[:-count])


def kitti_with_corrupt_scans(root, frames: int, corrupt: tuple[int, ...]):
    write_kitti_folder(root, frames, depth=True)
    for index in corrupt:
        truncate(root / "velodyne" / f"{index:06d}.bin")
    return make_sensor(path=root)


def reading_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("dynfilter-read-")]


def test_skip_counts_corrupt_frames_and_error_stops_at_the_first(tmp_path):
    sensor = kitti_with_corrupt_scans(tmp_path, 6, (1, 4))
    assert isinstance(sensor, RecordedSensor) and is_recorded(sensor)
    source = FrameSource(sensor)
    assert [frame.index for frame in source.frames()] == [0, 2, 3, 5]
    assert [index for index, _ in source.skipped] == [1, 4]
    assert all("truncated scan" in reason for _, reason in source.skipped)
    assert "000004.bin" in source.skipped[1][1]
    seen = []
    strict = FrameSource(sensor, on_corrupt_frame="error")
    with pytest.raises(CorruptFrame, match="000001.bin") as raised:
        for frame in strict.frames():
            seen.append(frame.index)
    assert seen == [0] and raised.value.index == 1 and strict.skipped == []
    with pytest.raises(ValueError, match="on_corrupt_frame"):
        FrameSource(sensor, on_corrupt_frame="ignore")


def test_every_frame_corrupt_is_an_input_error(tmp_path):
    sensor = kitti_with_corrupt_scans(tmp_path, 3, (0, 1, 2))
    source = FrameSource(sensor, name="the recording")
    with pytest.raises(InputError, match="the recording: every frame is corrupt; first: .*000000.bin"):
        list(source.frames())
    assert len(source.skipped) == 3


def test_max_frames_counts_frames_given_not_frames_skipped(tmp_path):
    sensor = kitti_with_corrupt_scans(tmp_path, 6, (1,))
    source = FrameSource(sensor, max_frames=3)
    assert len(source) == 3
    timed = list(source)
    assert [frame.index for frame, _ in timed] == [0, 2, 3]
    assert all(read_ms >= 0.0 for _, read_ms in timed)
    assert source.skipped == [(1, source.skipped[0][1])]
    assert not reading_threads()  # stopping at max_frames stopped the read-ahead thread
    assert len(FrameSource(sensor, max_frames=100)) == 6


def test_read_ahead_gives_the_frames_of_inline_reading_in_order(tmp_path):
    sensor = kitti_with_corrupt_scans(tmp_path, 5, (3,))
    ahead = list(FrameSource(sensor, read_ahead=2).frames())
    inline = list(FrameSource(sensor, read_ahead=0).frames())
    assert [f.index for f in ahead] == [f.index for f in inline] == [0, 1, 2, 4]
    for a, b in zip(ahead, inline):
        assert np.array_equal(a.points, b.points) and np.array_equal(a.cameras[0].image, b.cameras[0].image)
        assert np.array_equal(a.cameras[0].depth, b.cameras[0].depth)
    # The reading runs in a thread of its own, a few frames ahead of the consumer.
    frames = FrameSource(sensor, read_ahead=2).frames()
    next(frames)
    names = reading_threads()
    frames.close()  # a consumer that stops early stops the reading thread
    assert names == ["dynfilter-read-KittiSensor"] and not reading_threads()


def test_read_ahead_setting_comes_from_the_environment(tmp_path, monkeypatch):
    sensor = kitti_with_corrupt_scans(tmp_path, 2, ())
    monkeypatch.setenv("DYNFILTER_READ_AHEAD", "0")
    assert FrameSource(sensor).read_ahead == 0
    monkeypatch.setenv("DYNFILTER_READ_AHEAD", "lots")
    with pytest.raises(Exception, match="DYNFILTER_READ_AHEAD='lots': expected a whole number"):
        FrameSource(sensor)


class CountingLiveSensor:
    """A live sensor as a third-party plugin writes one: frames as they come, a CorruptFrame in the
    place of one it could not read."""

    def __init__(self, frames: int, corrupt: tuple[int, ...]):
        self.count, self.corrupt = frames, corrupt
        self.threads: list[str] = []

    def frames(self):
        for index in range(self.count):
            self.threads.append(threading.current_thread().name)
            if index in self.corrupt:
                yield CorruptFrame(f"packet {index}: checksum mismatch", index=index)
                continue
            yield Frame(index=index, timestamp=0.1 * index, points=np.ones((4, 3), np.float32) * index)


def test_a_live_sensor_is_read_in_the_callers_thread_by_the_same_policy():
    sensor = CountingLiveSensor(5, corrupt=(2,))
    assert isinstance(sensor, LiveSensor) and not is_recorded(sensor)
    source = FrameSource(sensor)
    assert [frame.index for frame in source.frames()] == [0, 1, 3, 4]
    assert source.skipped == [(2, "packet 2: checksum mismatch")]
    assert set(sensor.threads) == {threading.current_thread().name}
    with pytest.raises(CorruptFrame, match="checksum"):
        list(FrameSource(CountingLiveSensor(5, corrupt=(2,)), on_corrupt_frame="error").frames())
    with pytest.raises(InputError, match="every frame is corrupt"):
        list(FrameSource(CountingLiveSensor(2, corrupt=(0, 1))).frames())
    assert [f.index for f in FrameSource(CountingLiveSensor(5, ()), max_frames=2).frames()] == [0, 1]


def test_on_corrupt_frame_is_a_pipeline_option_and_moved_out_of_sensor(tmp_path):
    write_kitti_folder(tmp_path, 2)
    config = validate_config({"sensor": {"name": "kitti", "path": str(tmp_path)}})
    assert config.pipeline["on_corrupt_frame"] == "skip"
    strict = validate_config(
        {"sensor": {"name": "kitti", "path": str(tmp_path)}, "pipeline": {"on_corrupt_frame": "error"}}
    )
    assert strict.pipeline["on_corrupt_frame"] == "error"
    with pytest.raises(ConfigError, match=r"\[sensor\] on_corrupt_frame: on_corrupt_frame moved to the \[pipeline\]"):
        validate_config({"sensor": {"name": "kitti", "path": str(tmp_path), "on_corrupt_frame": "error"}})
