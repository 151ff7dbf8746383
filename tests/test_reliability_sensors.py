"""Issue 15, items 6 and 8: recordings that are present but unreadable, and forged LiDAR packets.

Item 6: a camera folder, a times file or a pcap that exists but cannot be read is an
error (exit 2, the file named), never a silent drop. Item 8: the live ``vlp16`` sensor
on real UDP packets over the loopback: packets from another sender than ``sensor_ip``
and malformed ones are rejected and counted, and the scans are those of the real
packets alone.
"""

from __future__ import annotations

import json
import os
import shutil
import threading

import cv2
import numpy as np
from reliability_helpers import free_udp_port, invoke, kitti_config, wait_until_bound, write_kitti_folder
from test_bad_input import assert_user_error

from dynfilter.pipeline import run_pipeline


def run_kitti(tmp_path, folder, **tables):
    config = kitti_config(folder, tmp_path / "pipeline.toml", **tables)
    return invoke("run", config, "--output", tmp_path / "run", "--no-progress")


# -- 6. present but unreadable --------------------------------------------------------------------


def test_a_camera_folder_that_is_a_broken_link_is_an_error(tmp_path):
    kitti = write_kitti_folder(tmp_path / "kitti", 4, images=False)
    (kitti / "image_2").symlink_to(tmp_path / "unmounted-disk" / "image_2")
    assert_user_error(
        run_kitti(tmp_path, kitti),
        str(kitti / "image_2"),
        "exists but is not a readable folder",
        "broken symbolic link",
    )


def test_a_times_file_that_cannot_be_read_is_an_error(tmp_path):
    kitti = write_kitti_folder(tmp_path / "kitti", 4)
    (kitti / "times.txt").unlink()
    (kitti / "times.txt").mkdir()
    assert_user_error(run_kitti(tmp_path, kitti), str(kitti / "times.txt"), "exists but is not a readable file")


def test_folder_sensor_images_that_cannot_be_read_are_an_error(tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    for index in range(3):
        (folder / f"{index:06d}.pcd").write_text(
            "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 3\n"
        )
    (folder / "images").write_text("not a folder")
    config = tmp_path / "pipeline.toml"
    config.write_text(f'[sensor]\nname = "folder"\npath = "{folder}"\n[rerun]\nenabled = false\n')
    result = invoke("run", config, "--output", tmp_path / "run", "--no-progress")
    assert_user_error(result, str(folder / "images"), "exists but is not a readable folder (a file)")


def test_folder_sensor_calibration_that_is_not_a_file_is_named_not_called_missing(tmp_path):
    folder = tmp_path / "scans"
    (folder / "images").mkdir(parents=True)
    (folder / "000000.pcd").write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 3\n"
    )
    (folder / "images" / "000000.png").write_bytes(b"")
    (folder / "calibration.toml").mkdir()
    config = tmp_path / "pipeline.toml"
    config.write_text(f'[sensor]\nname = "folder"\npath = "{folder}"\n[rerun]\nenabled = false\n')
    result = invoke("run", config, "--output", tmp_path / "run", "--no-progress")
    assert_user_error(result, str(folder / "calibration.toml"), "exists but is not a readable file (a folder)")


def _pcd_folder(folder, frames: int = 3):
    folder.mkdir(parents=True, exist_ok=True)
    for index in range(frames):
        (folder / f"{index:06d}.pcd").write_text(
            "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3\n2 3 4\n"
        )
    return folder


def test_a_fifo_among_the_inputs_is_an_error_not_a_run_that_hangs(tmp_path):
    """Opening a FIFO blocks until someone writes to it: a scan that is one hung the run for ever."""
    folder = _pcd_folder(tmp_path / "scans")
    (folder / "000001.pcd").unlink()
    os.mkfifo(folder / "000001.pcd")
    result = invoke("run", "--input", folder, "--output", tmp_path / "run", "--no-progress")
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    [(index, reason)] = [(s["frame"], s["reason"]) for s in summary["skipped_frames"]]
    assert index == 1 and reason.endswith("000001.pcd: the point file is a named pipe (FIFO), not a regular file")
    # A configured calibration file that is a FIFO: an error naming it.
    (folder / "000001.pcd").unlink()
    _pcd_folder(folder)
    (folder / "images").mkdir()
    for index in range(3):
        cv2.imwrite(str(folder / "images" / f"{index:06d}.png"), np.zeros((8, 8, 3), np.uint8))
    os.mkfifo(tmp_path / "calibration.toml")
    config = tmp_path / "pipeline.toml"
    config.write_text(
        f'[sensor]\nname = "folder"\npath = "{folder}"\ncalibration = "{tmp_path / "calibration.toml"}"\n'
        "[rerun]\nenabled = false\n"
    )
    result = invoke("run", config, "--output", tmp_path / "run2", "--no-progress")
    assert_user_error(result, "calibration.toml: the calibration file is a named pipe (FIFO), not a regular file")


def test_a_kitti_calibration_or_image_that_is_a_fifo_is_named_not_called_missing(tmp_path, shared_dir):
    folder = shutil.copytree(shared_dir / "data" / "argoverse_kitti_peds", tmp_path / "argoverse")
    calibration = folder / "calib" / "000000.txt"
    calibration.unlink()
    os.mkfifo(calibration)
    result = invoke("run", "--input", folder, "--output", tmp_path / "run", "--no-progress")
    assert_user_error(result, f"{calibration}: exists but is not a readable file (a named pipe (FIFO))")
    calibration.unlink()
    shutil.copy(shared_dir / "data" / "argoverse_kitti_peds" / "calib" / "000000.txt", calibration)
    image = sorted((folder / "image_2").iterdir())[1]
    image.unlink()
    os.mkfifo(image)
    result = invoke("run", "--input", folder, "--output", tmp_path / "run2", "--no-progress")
    assert_user_error(result, f"{image}: the image is a named pipe (FIFO), not a regular file")


def test_a_pcap_corrupt_from_some_packet_on_is_an_error(tmp_path):
    from dynfilter_sensors import velodyne_packets as vp

    packets = vp.simulated_packets(6)
    pcap = vp.write_pcap(tmp_path / "run.pcap", packets)
    data = bytearray(pcap.read_bytes())
    record = 16 + 42 + 1206  # pcap record header + Ethernet/IP/UDP headers + payload
    start = 24 + 80 * record
    data[start : start + 16] = np.random.default_rng(0).integers(0, 256, 16, dtype=np.uint8).tobytes()
    pcap.write_bytes(bytes(data))
    config = tmp_path / "pipeline.toml"
    config.write_text(f'[sensor]\nname = "vlp16"\npath = "{pcap}"\n[rerun]\nenabled = false\n')
    result = invoke("run", config, "--output", tmp_path / "run", "--no-progress")
    assert_user_error(result, str(pcap), "packet record 81", "is corrupt", "cannot be read past packet 80")


# -- 8. forged packets on the live sensor --------------------------------------------------------


def _live_run(tmp_path, port: int, senders, **options) -> dict:
    """Run the live vlp16 sensor on ``port`` while ``senders`` (threads, started here) send."""
    for sender in senders:
        sender.start()
    try:
        return run_pipeline(
            {
                "sensor": {
                    "name": "vlp16",
                    "address": "127.0.0.1",
                    "port": port,
                    "start_timeout": 30.0,
                    "idle_timeout": 1.5,
                    **options,
                },
                "backend": {"name": "simple-icp"},
                "rerun": {"enabled": False},
            },
            output_dir=tmp_path / f"run-{port}",
        )
    finally:
        for sender in senders:
            sender.join(timeout=60)


def _forgeries(real: list[tuple[float, bytes]]) -> tuple[list, list]:
    """(well-formed packets of another room, to come from another address; malformed copies of real ones)."""
    from dynfilter_sensors import velodyne_packets as vp

    other_room = vp.encode_packets(vp.simulate_rotation(90.0, 600.0, 24 * 63), 2_000_000.0)[:63]
    malformed = []
    for k, (stamp, payload) in enumerate(real[5::40]):
        broken = bytearray(payload)
        if k % 3 == 0:
            broken[300:302] = b"\x00\x00"  # a block without its 0xFFEE flag
        elif k % 3 == 1:
            broken[2:4], broken[102:104] = payload[102:104], payload[2:4]  # two block azimuths swapped
        else:
            broken[1200:1204] = (int.from_bytes(payload[1200:1204], "little") - 500_000).to_bytes(4, "little")
        malformed.append((stamp, bytes(broken)))
    return other_room, malformed


def _sender(packets, port, source, ready: threading.Barrier):
    """A thread sending ``packets`` from ``source`` once the sensor listens (all senders together)."""
    from dynfilter_sensors import velodyne_packets as vp

    def send():
        assert wait_until_bound(port)
        ready.wait(timeout=60)
        vp.send_packets(packets, port, speed=1.0, source=source)

    return threading.Thread(target=send, daemon=True)


def test_forged_packets_are_rejected_counted_and_change_no_scan(tmp_path):
    from dynfilter_sensors import velodyne_packets as vp

    real = vp.simulated_packets(10)
    other_room, malformed = _forgeries(real)
    # The reference: the same real packets, alone.
    port = free_udp_port()
    clean = _live_run(tmp_path, port, [_sender(real, port, "127.0.0.1", threading.Barrier(1))], sensor_ip="127.0.0.1")
    # Interleaved with the real ones: the other room from 127.0.0.2 (spread over the same second),
    # malformed copies of real packets from the sensor's own address.
    spread = real[0][0] + (real[-1][0] - real[0][0]) * np.linspace(0.05, 0.95, len(other_room))
    forged_other = [(float(t), payload) for t, (_, payload) in zip(spread, other_room)]
    port = free_udp_port()
    together = threading.Barrier(2)
    attacked = _live_run(
        tmp_path,
        port,
        [
            _sender(sorted(real + malformed, key=lambda p: p[0]), port, "127.0.0.1", together),
            _sender(forged_other, port, "127.0.0.2", together),
        ],
        sensor_ip="127.0.0.1",
    )
    assert clean["frames"] >= 9 and attacked["frames"] == clean["frames"]
    assert attacked["points_in"] == clean["points_in"]
    warnings = [w["warning"] for w in attacked["warnings"]]
    ignored = sum(int(w.split()[0]) for w in warnings if "from another address than sensor_ip 127.0.0.1" in w)
    rejected = sum(int(w.split()[0]) for w in warnings if "VLP-16 packets rejected" in w)
    assert ignored == len(forged_other)
    assert rejected == len(malformed)
    assert any("a data block without the 0xFFEE flag" in w for w in warnings)
    assert any("block azimuths out of firing order" in w for w in warnings)
    assert any("timestamp not after the previous packet's" in w for w in warnings)
