"""The kitti reader decodes its PNGs only when something uses them (``decode_images = "on-demand"``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_sensor_kitti import make_sensor, write_kitti_folder

from dynfilter.errors import InputError
from dynfilter.frame_source import FrameSource
from dynfilter.types import CameraView


def test_images_decoded_on_first_use_then_with_each_frame(tmp_path):
    write_kitti_folder(tmp_path, 3, depth=True)
    eager = make_sensor(path=tmp_path, decode_images="eager")
    lazy = make_sensor(path=tmp_path)
    first = lazy.read(0).cameras[0]
    assert isinstance(first, CameraView) and not first.decoded  # read without decoding
    reference = eager.read(0).cameras[0]
    assert (first.intrinsics, first.timestamp) == (reference.intrinsics, reference.timestamp)
    assert not first.decoded  # intrinsics come from the PNG header
    assert np.array_equal(first.image, reference.image) and np.array_equal(first.depth, reference.depth)
    assert first.decoded and first.image[0, 0].tolist() == [0, 50, 200]
    # Something used an image: the next frames are decoded when read (in the read-ahead thread).
    second = lazy.read(1).cameras[0]
    assert getattr(second, "decoded", True)
    assert np.array_equal(second.image, eager.read(1).cameras[0].image)


def test_unused_images_are_never_decoded_and_replace_keeps_them_lazy_until_read(tmp_path):
    write_kitti_folder(tmp_path, 3, depth=True)
    frames = list(make_sensor(path=tmp_path).frames())
    assert [frame.cameras[0].decoded for frame in frames] == [False, False, False]
    copy = dataclasses.replace(frames[2].cameras[0], gt_instance_ids=None)  # reads image and depth
    assert copy.depth[5, 5] == pytest.approx(1.002) and frames[2].cameras[0].decoded


def test_corrupt_png_behind_a_valid_header_is_an_input_error_naming_it_when_used(tmp_path):
    write_kitti_folder(tmp_path, 2)
    bad = tmp_path / "image_2" / "000001.png"
    bad.write_bytes(bad.read_bytes()[:40])  # the header survives, the image data does not
    view = make_sensor(path=tmp_path).read(1).cameras[0]
    with pytest.raises(InputError, match="000001.png"):
        _ = view.image  # decoding on first use raises
    with pytest.raises(InputError, match="000001.png"):  # eagerly: when the frame is read
        make_sensor(path=tmp_path, decode_images="eager").read(1)


def test_a_depth_png_of_the_wrong_kind_is_found_when_the_frame_is_read(tmp_path):
    import cv2

    write_kitti_folder(tmp_path, 3, depth=True)
    cv2.imwrite(str(tmp_path / "depth_2" / "000001.png"), np.full((480, 640), 40, dtype=np.uint8))
    source = FrameSource(make_sensor(path=tmp_path))
    assert [frame.index for frame in source.frames()] == [0, 2]  # skipped at reading, as when eager
    assert "000001.png" in source.skipped[0][1] and "16-bit" in source.skipped[0][1]


@pytest.mark.parametrize("overlap", [True, False])
def test_a_run_skips_a_frame_whose_png_is_found_corrupt_on_first_use(tmp_path, overlap):
    """Frames read before anything used an image (those read ahead with the first) stay lazy: the
    detector decodes them. A PNG damaged behind its header is then that frame's corrupt frame (the
    default policy skips it), as when the reader decodes it, not an error that stops the run; with
    "error" it stops the run."""
    from dynfilter.pipeline import run_pipeline

    write_kitti_folder(tmp_path / "kitti", 4)
    bad = tmp_path / "kitti" / "image_2" / "000001.png"
    bad.write_bytes(bad.read_bytes()[:40])
    config = {
        "sensor": {"name": "kitti", "path": str(tmp_path / "kitti")},
        "detector": {"name": "yolo"},
        "removal": {"name": "frustum"},
        "backend": {"name": "simple-icp"},
        "pipeline": {"overlap": overlap},
        "rerun": {"enabled": False},
        "output": {"overview": False},
    }
    summary = run_pipeline(config, output_dir=tmp_path / "run")
    assert summary["complete"] and summary["frames"] == 3
    assert [(s["frame"], "000001.png" in s["reason"]) for s in summary["skipped_frames"]] == [(1, True)]
    config["pipeline"]["on_corrupt_frame"] = "error"
    with pytest.raises(InputError, match="000001.png"):
        run_pipeline(config, output_dir=tmp_path / "stopped")


def test_a_first_png_damaged_behind_its_header_is_that_frames_corrupt_frame(tmp_path):
    """The reader decoded the first image whole for the sequence's image size: damage behind its
    header refused the whole recording; the size is in the header."""
    write_kitti_folder(tmp_path, 3)
    bad = tmp_path / "image_2" / "000000.png"
    bad.write_bytes(bad.read_bytes()[:40])
    source = FrameSource(make_sensor(path=tmp_path, decode_images="eager"))
    assert [frame.index for frame in source.frames()] == [1, 2]
    assert "000000.png" in source.skipped[0][1]
