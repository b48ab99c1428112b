"""The stuffing and CRC-15 byte loop of :mod:`fieldbus.can.bits`, compiled (numba).

:func:`fieldbus.can.bits.stuffed_bits` asks it for every frame of the bit-exact link and of the
daemon's bus statistics, most payloads new to its LRU cache (set-points and actual values
change every cycle); the byte loop is most of a frame's cost there (3.65 -> 1.79 us a frame on a
cache miss). Kept apart from ``bits``, which ``servonet bus frame-bits`` loads without numpy or
numba (issue 11's start-up): that one frame takes ``bits``' own table loop, the same automaton
on the same tables (``tests/can/test_bits.py`` holds both to the bit-by-bit reference).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from fieldbus.can.bits import _CRC_TABLE, _STUFF_TABLE, _STUFF_TABLE_7

# stuff bits and next state by state * 256 + byte (by state * 128 + the CRC sequence's top 7
# bits for the _7 tables), the CRC step by byte
_STUFF_BITS = np.array([k for k, _ in _STUFF_TABLE], dtype=np.int64)
_STUFF_NEXT = np.array([s for _, s in _STUFF_TABLE], dtype=np.int64)
_STUFF_BITS_7 = np.array([k for k, _ in _STUFF_TABLE_7], dtype=np.int64)
_STUFF_NEXT_7 = np.array([s for _, s in _STUFF_TABLE_7], dtype=np.int64)
_CRC_STEP = np.array(_CRC_TABLE, dtype=np.int64)


@njit(cache=True)
def data_stuff_and_crc(data: bytes, stuffed: int, state: int, crc: int) -> tuple[int, int]:
    """The data bytes and the CRC sequence stuffed after the header's (stuff bits, state, CRC):
    (stuff bits, CRC)."""
    for j in range(len(data)):
        byte = data[j]
        i = state * 256 + byte
        stuffed += _STUFF_BITS[i]
        state = _STUFF_NEXT[i]
        crc = ((crc << 8) & 0x7FFF) ^ _CRC_STEP[((crc >> 7) ^ byte) & 0xFF]
    # the CRC sequence: 15 bits, the 7 high ones, then the low byte
    i = state * 128 + (crc >> 8)
    stuffed += _STUFF_BITS_7[i]
    state = _STUFF_NEXT_7[i]
    stuffed += _STUFF_BITS[state * 256 + (crc & 0xFF)]
    return stuffed, crc
