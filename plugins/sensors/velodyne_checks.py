"""Sanity checks of VLP-16 data packets, before any reaches the decoder.

A packet is rejected (and counted) when it is not what a VLP-16 sends:

- not 1206 bytes, or any of its 12 data blocks without the flag 0xFFEE, or a product
  id other than 0x22 (VLP-16);
- block azimuths outside 0..35999, or not in firing order: each block's azimuth is
  0.00 to ``MAX_BLOCK_STEP`` degrees past the previous one (modulo 360; equal pairs
  only in dual-return mode, where each firing fills two blocks);
- a timestamp (microseconds past the hour) that repeats or goes back, or jumps more
  than ``max_time_jump_us`` ahead of the last accepted packet's (live: the idle
  timeout, since a longer silence ends the run anyway; a pcap: half an hour). After
  ``RESYNC_AFTER`` such rejections in a row the new time base is taken (the LiDAR was
  restarted).
"""

from __future__ import annotations

import struct

__all__ = ["PacketCheck", "BLOCK_FLAG", "MAX_BLOCK_STEP_CENTIDEG", "MAX_TIME_JUMP_US"]

PACKET_SIZE = 1206
BLOCK_FLAG = b"\xff\xee"
PRODUCT_VLP16 = 0x22
DUAL_RETURN = 0x39
_BLOCKS = 12
_BLOCK_BYTES = 100
_HOUR_US = 3_600_000_000
#: 2 degrees: a block holds two firings (110.6 us); at 1200 rpm, the VLP-16's fastest, that is 0.8 deg.
MAX_BLOCK_STEP_CENTIDEG = 200
#: The default forward jump accepted: half an hour (modulo the hour, anything more is a step back).
MAX_TIME_JUMP_US = _HOUR_US // 2
RESYNC_AFTER = 50
_AZIMUTHS = struct.Struct("<" + "2xH96x" * _BLOCKS)


class PacketCheck:
    """Checks packets in arrival order; ``rejected`` counts them by reason."""

    def __init__(self, max_time_jump_us: float = MAX_TIME_JUMP_US):
        self.max_time_jump_us = min(float(max_time_jump_us), MAX_TIME_JUMP_US)
        self.rejected: dict[str, int] = {}
        self._last_us: int | None = None
        self._out_of_time = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def accept(self, payload: bytes) -> bool:
        problem = self.problem(payload)
        if problem is None:
            return True
        self.rejected[problem] = self.rejected.get(problem, 0) + 1
        return False

    def problem(self, payload: bytes) -> str | None:
        if len(payload) != PACKET_SIZE:
            return "not 1206 bytes"
        if payload[-1] != PRODUCT_VLP16:
            return "not a VLP-16 product id"
        if any(payload[k * _BLOCK_BYTES : k * _BLOCK_BYTES + 2] != BLOCK_FLAG for k in range(_BLOCKS)):
            return "a data block without the 0xFFEE flag"
        azimuths = _AZIMUTHS.unpack_from(payload)
        if max(azimuths) >= 36000:
            return "azimuth out of range"
        smallest_step = 0 if payload[-2] == DUAL_RETURN else 1
        for previous, current in zip(azimuths, azimuths[1:]):
            if not smallest_step <= (current - previous) % 36000 <= MAX_BLOCK_STEP_CENTIDEG:
                return "block azimuths out of firing order"
        return self._time_problem(int.from_bytes(payload[1200:1204], "little"))

    def _time_problem(self, device_us: int) -> str | None:
        if device_us >= _HOUR_US:
            return "timestamp past the hour"
        if self._last_us is not None:
            step = (device_us - self._last_us) % _HOUR_US
            if step == 0 or step > self.max_time_jump_us:
                self._out_of_time += 1
                if self._out_of_time < RESYNC_AFTER:
                    return "timestamp not after the previous packet's"
        self._out_of_time = 0
        self._last_us = device_us
        return None
