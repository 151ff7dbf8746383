"""Which raw packets made each VLP-16 scan, and where each decoded point's distance bytes are in them.

``velodyne-decoder``'s ``StreamDecoder`` batches whole packets into scans (ScanBatcher, v3):
a packet joins the current scan, and the scan is complete when the packet's (last block's)
azimuth wraps past the cut angle; the packet that completes a scan belongs to it. One
exception: a packet arriving more than ``SCAN_DURATION_LIMIT_S`` (host clock) after the
scan's first packet completes the scan *without* joining it and starts the next one (a
restarted sender, a long gap). :class:`ScanPackets` follows the same rule, so each frame
carries exactly the packets it was decoded from.

Decoded points carry ``column`` (the firing sequence's index within the scan: 24 per packet,
two per block) and ``ring`` (0 = lowest laser), which give the packet, block and laser of
each return; its 2-byte distance field sits at ``100 * block + 4 + 3 * (16 * firing + laser)``
within the packet (the layout in :mod:`.velodyne_packets`). Zeroing those two bytes makes
every Velodyne driver read "no return" there.
"""

from __future__ import annotations

import numpy as np

from dynfilter.api import ScanSource

from .velodyne_packets import (
    FIRINGS_PER_BLOCK,
    FIRINGS_PER_PACKET,
    LASERS,
    PACKET_SIZE,
    VLP16_ELEVATIONS_DEG,
)

__all__ = ["ScanPackets", "point_offsets", "SCAN_DURATION_LIMIT_S", "SINGLE_RETURN_MODES"]

#: velodyne-decoder's ScanBatcher ``duration_threshold_``: a scan spans at most this long (host clock, s).
SCAN_DURATION_LIMIT_S = 0.3
#: Return-mode bytes (VLP-16 manual 9.3.1.5): 0x37 strongest, 0x38 last. Dual return (0x39)
#: puts two blocks per azimuth, a layout these offsets do not describe.
SINGLE_RETURN_MODES = (0x37, 0x38)
_BLOCK_SIZE = 4 + FIRINGS_PER_BLOCK * LASERS * 3  # 2 flag + 2 azimuth bytes + 32 returns of 3 bytes
_HOUR_US = 3_600_000_000
#: Laser firing index (0..15, firing order) of each ring (0 = lowest elevation).
_LASER_OF_RING = np.argsort(VLP16_ELEVATIONS_DEG).astype(np.int64)


def point_offsets(columns: np.ndarray, rings: np.ndarray) -> np.ndarray:
    """Byte offset (int64) of each point's distance field within the scan's joined packets.

    ``columns``: the points' firing-sequence index within the scan (velodyne-decoder's
    ``column``); ``rings``: their ring (0 = lowest laser).
    """
    columns = np.asarray(columns).astype(np.int64)
    lasers = _LASER_OF_RING[np.asarray(rings).astype(np.int64)]
    packet, firing_in_packet = np.divmod(columns, FIRINGS_PER_PACKET)
    block, firing_in_block = np.divmod(firing_in_packet, FIRINGS_PER_BLOCK)
    return packet * PACKET_SIZE + block * _BLOCK_SIZE + 4 + 3 * (LASERS * firing_in_block + lasers)


class ScanPackets:
    """The packets given to a ``StreamDecoder``, handed out with the scan they ended up in.

    Call :meth:`pushed` with every packet just before ``decoder.decode``, and
    :meth:`scan_done` when decode returned a scan (``last_pushed=True``) or when
    ``decoder.finish`` did (``last_pushed=False``: every pending packet is in it).
    """

    def __init__(self):
        self._pending: list[tuple[float, bytes]] = []

    def pushed(self, host_stamp: float, payload: bytes) -> None:
        self._pending.append((host_stamp, payload))

    def dropped_last(self) -> None:
        """The last pushed packet did not decode (velodyne-decoder raised): it is in no scan."""
        if self._pending:
            self._pending.pop()

    def scan_done(self, cloud: np.ndarray, fields, *, on_decode: bool, device_start: float | None) -> ScanSource:
        """The :class:`ScanSource` of the scan velodyne-decoder just returned (``cloud``, its N x 8 points).

        ``packet_times`` are in the frame's clock: the host stamps, or with ``device_start`` (the
        frame's timestamp on the LiDAR's clock) that plus each packet's own microseconds since the first.
        """
        pending = self._pending
        if on_decode and len(pending) > 1 and pending[-1][0] - pending[0][0] > SCAN_DURATION_LIMIT_S:
            scan, self._pending = pending[:-1], pending[-1:]  # the late packet starts the next scan
        else:
            scan, self._pending = pending, []
        packets = tuple(payload for _, payload in scan)
        times = np.array([stamp for stamp, _ in scan], dtype=np.float64)
        if device_start is not None and packets:
            device_us = np.array([int.from_bytes(payload[1200:1204], "little") for payload in packets], dtype=np.int64)
            times = device_start + ((device_us - device_us[0]) % _HOUR_US) * 1e-6
        offsets = None
        if packets and all(payload[-2] in SINGLE_RETURN_MODES for payload in packets):
            columns = cloud[:, fields.column]
            if len(columns) and int(columns.max()) >= FIRINGS_PER_PACKET * len(packets):
                raise RuntimeError(  # a velodyne-decoder whose batching differs from the rule above
                    f"vlp16: a scan has firing column {int(columns.max())} but only {len(packets)} packets"
                )
            offsets = point_offsets(columns, cloud[:, fields.ring])
        return ScanSource(packets=packets, packet_times=times, point_offsets=offsets)
