"""CAN physical layer: the exact length of a classical CAN frame, in bits.

A frame is built from its actual fields (ISO 11898-1 clause 10.4, classical
base and extended formats), dominant = 0, recessive = 1:

* base (11-bit):  SOF | ID[10..0] | RTR | IDE=0 | r0 | DLC[3..0] | data | CRC[14..0]
* extended (29):  SOF | ID[28..18] | SRR=1 | IDE=1 | ID[17..0] | RTR | r1 | r0 | DLC | data | CRC

The CRC-15 (generator 0x4599) is computed over SOF..data, unstuffed. Bit
stuffing covers SOF through the CRC sequence: after five equal bits a
complement bit is inserted, and that stuff bit counts as the first bit of the
next run. The fixed tail is never stuffed: CRC delimiter, ACK slot, ACK
delimiter, 7 EOF bits, then 3 intermission bits.

"Frame length on the bus" (``FrameBits.total_bits``), used for bus load and
cycle-time computations, INCLUDES the 3 intermission bits, because no other
frame can start during them; ``bits_without_intermission`` is SOF..EOF.

The per-frame cost matters (the link layer runs thousands of frames per
simulated second), so :func:`frame_bits` uses table-driven CRC and stuffing
over the data bytes and an LRU cache, and the link's :func:`stuffed_bits` the
same loop compiled (:mod:`fieldbus.can.bits_kernel`); :func:`frame_bit_sequence`,
:func:`crc15` and :func:`stuff` are the plain bit-by-bit reference, and the
tests check the two agree.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache

CRC15_POLY = 0x4599
# ACK delimiter, ACK slot, CRC delimiter ... counted separately so callers can locate errors.
CRC_DELIMITER_BITS = 1
ACK_SLOT_BITS = 1
ACK_DELIMITER_BITS = 1
EOF_BITS = 7
INTERMISSION_BITS = 3
TAIL_BITS = CRC_DELIMITER_BITS + ACK_SLOT_BITS + ACK_DELIMITER_BITS + EOF_BITS  # 10, unstuffed
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFF_FFFF


@dataclass(frozen=True, slots=True)
class FrameBits:
    """Bit counts of one classical CAN frame on the bus.

    ``total_bits`` includes the 3 intermission bits (frame length on the bus);
    ``stuffed_bits`` is the stuffed region SOF..CRC sequence with its stuff
    bits, so bit index ``stuffed_bits`` is the CRC delimiter, ``+1`` the ACK
    slot, ``+2`` the ACK delimiter and ``+3..+9`` the EOF.
    """

    total_bits: int
    stuff_bits: int
    bits_without_intermission: int
    unstuffed_bits: int  # SOF..CRC sequence, before stuffing
    stuffed_bits: int  # SOF..CRC sequence, after stuffing
    crc: int
    dlc: int
    extended: bool
    remote: bool


def crc15(bits: Iterable[int]) -> int:
    """CAN CRC-15 (generator x^15+x^14+x^10+x^8+x^7+x^4+x^3+1 = 0x4599), MSB first, init 0."""
    crc = 0
    for bit in bits:
        crc_next = (bit & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if crc_next:
            crc ^= CRC15_POLY
    return crc


def _int_bits(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def _check(can_id: int, data: bytes, extended: bool, remote: bool, dlc: int | None) -> int:
    limit = MAX_EXTENDED_ID if extended else MAX_STANDARD_ID
    if not 0 <= can_id <= limit:
        kind = "extended (29-bit)" if extended else "base (11-bit)"
        raise ValueError(f"CAN ID 0x{can_id:X} does not fit a {kind} identifier")
    if len(data) > 8:
        raise ValueError(f"classical CAN carries at most 8 data bytes, got {len(data)}")
    if remote and data:
        raise ValueError("a remote frame carries no data field; give its length as dlc")
    if dlc is None:
        dlc = len(data)
    if not 0 <= dlc <= 8:
        raise ValueError(f"DLC {dlc} is outside 0..8")
    if not remote and dlc != len(data):
        raise ValueError(f"DLC {dlc} does not match the {len(data)} data bytes of a data frame")
    return dlc


def header_bits(can_id: int, *, extended: bool, remote: bool, dlc: int) -> list[int]:
    """SOF through DLC (unstuffed)."""
    rtr = 1 if remote else 0
    if extended:
        return (
            [0]
            + _int_bits(can_id >> 18, 11)
            + [1, 1]  # SRR recessive, IDE recessive
            + _int_bits(can_id & 0x3FFFF, 18)
            + [rtr, 0, 0]  # RTR, r1, r0
            + _int_bits(dlc, 4)
        )
    return [0] + _int_bits(can_id, 11) + [rtr, 0, 0] + _int_bits(dlc, 4)  # RTR, IDE, r0


def frame_bit_sequence(
    can_id: int, data: bytes = b"", *, extended: bool = False, remote: bool = False, dlc: int | None = None
) -> list[int]:
    """SOF..CRC sequence, unstuffed (the reference construction)."""
    data = bytes(data)
    dlc = _check(can_id, data, extended, remote, dlc)
    bits = header_bits(can_id, extended=extended, remote=remote, dlc=dlc)
    for byte in data:
        bits += _int_bits(byte, 8)
    return bits + _int_bits(crc15(bits), 15)


def stuff(bits: Sequence[int]) -> list[int]:
    """Insert stuff bits: after 5 equal bits, one complement bit (which starts the next run)."""
    out: list[int] = []
    prev = -1
    run = 0
    for bit in bits:
        out.append(bit)
        if bit == prev:
            run += 1
        else:
            prev, run = bit, 1
        if run == 5:
            prev = 1 - bit
            out.append(prev)
            run = 1
    return out


def worst_case_bits(dlc: int, *, extended: bool = False, intermission: bool = False) -> int:
    """Upper bound on the frame length (SOF..EOF) for ``dlc`` data bytes.

    base: 8n + 44 + floor((34 + 8n - 1) / 4); extended: 8n + 64 + floor((54 + 8n - 1) / 4).
    The floor term is the most stuff bits a stuffed region of 34 + 8n (54 + 8n)
    bits can hold: the first after 5 bits, then one every 4. With
    ``intermission=True`` the 3 intermission bits are added (frame length on the bus).
    """
    n = dlc
    if extended:
        bits = 8 * n + 64 + (54 + 8 * n - 1) // 4
    else:
        bits = 8 * n + 44 + (34 + 8 * n - 1) // 4
    return bits + (INTERMISSION_BITS if intermission else 0)


# --- fast path -------------------------------------------------------------------------------
# Stuffing state = (last bit, run length 1..4) -> index last*4 + run-1; 8 states plus "start".
# For each state and byte, precompute (stuff bits inserted, state after): the stuff rule is a
# finite automaton, so byte-wise tables give exactly the bit-by-bit count.


def _step(state: int, bit: int) -> tuple[int, int]:
    last, run = divmod(state, 4)
    run += 1
    if bit == last:
        run += 1
        if run == 5:
            return 1, (1 - bit) * 4 + 0  # stuff bit of the complement, run 1
        return 0, last * 4 + run - 1
    return 0, bit * 4 + 0


def _build_stuff_table(width: int = 8) -> list[tuple[int, int]]:
    table = []
    for state in range(8):
        for value in range(1 << width):
            stuffed, s = 0, state
            for i in range(width - 1, -1, -1):
                k, s = _step(s, (value >> i) & 1)
                stuffed += k
            table.append((stuffed, s))
    return table


def _build_crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLY) if crc & 0x4000 else (crc << 1)
            crc &= 0x7FFF
        table.append(crc)
    return table


_STUFF_TABLE = _build_stuff_table()
_STUFF_TABLE_7 = _build_stuff_table(7)  # the top 7 bits of the CRC sequence
_CRC_TABLE = _build_crc_table()
# The same tables with the state already scaled to a row offset (state * 256), so the
# per-byte step is one index and one tuple unpack (this loop runs for every data frame
# whose payload has not been seen: with changing set-points and actual values, most).
_STUFF_ROWS = [(k, s * 256) for k, s in _STUFF_TABLE]
_STUFF_ROWS_7 = [(k, s * 256) for k, s in _STUFF_TABLE_7]


@lru_cache(maxsize=4096)
def _header_state(can_id: int, extended: bool, remote: bool, dlc: int) -> tuple[int, int, int, int]:
    """(stuff bits, stuffing state, crc, unstuffed length) after SOF..DLC."""
    bits = header_bits(can_id, extended=extended, remote=remote, dlc=dlc)
    stuffed = 0
    state = 0  # SOF is dominant: last=0, run=1
    for bit in bits[1:]:
        k, state = _step(state, bit)
        stuffed += k
    return stuffed, state, crc15(bits), len(bits)


def _stuff_and_crc(can_id: int, data: bytes, extended: bool, remote: bool, dlc: int) -> tuple[int, int, int]:
    """(stuff bits, CRC, unstuffed length) of SOF..CRC sequence, by the byte-wise tables."""
    stuffed, state, crc, n_header = _header_state(can_id, extended, remote, dlc)
    rows = _STUFF_ROWS
    crc_table = _CRC_TABLE
    row = state * 256
    for byte in data:
        k, row = rows[row + byte]
        stuffed += k
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[((crc >> 7) ^ byte) & 0xFF]
    # CRC sequence: 15 bits = the 7 high bits, then the low byte.
    k, row = _STUFF_ROWS_7[(row >> 1) + (crc >> 8)]  # row >> 1 = state * 128
    stuffed += k
    k, row = rows[row + (crc & 0xFF)]
    return stuffed + k, crc, n_header + 8 * len(data) + 15


@lru_cache(maxsize=8192)
def _frame_bits_cached(can_id: int, data: bytes, extended: bool, remote: bool, dlc: int) -> FrameBits:
    stuffed, crc, n_unstuffed = _stuff_and_crc(can_id, data, extended, remote, dlc)
    n_stuffed = n_unstuffed + stuffed
    without = n_stuffed + TAIL_BITS
    return FrameBits(
        total_bits=without + INTERMISSION_BITS,
        stuff_bits=stuffed,
        bits_without_intermission=without,
        unstuffed_bits=n_unstuffed,
        stuffed_bits=n_stuffed,
        crc=crc,
        dlc=dlc,
        extended=extended,
        remote=remote,
    )


def frame_bits(
    can_id: int, data: bytes = b"", *, extended: bool = False, remote: bool = False, dlc: int | None = None
) -> FrameBits:
    """Exact bit counts of a classical CAN data or remote frame."""
    data = bytes(data)
    dlc = _check(can_id, data, extended, remote, dlc)
    return _frame_bits_cached(can_id, data, extended, remote, dlc)


def frame_bits_reference(
    can_id: int, data: bytes = b"", *, extended: bool = False, remote: bool = False, dlc: int | None = None
) -> FrameBits:
    """The same as :func:`frame_bits`, computed bit by bit from the field sequence."""
    data = bytes(data)
    dlc = _check(can_id, data, extended, remote, dlc)
    raw = frame_bit_sequence(can_id, data, extended=extended, remote=remote, dlc=dlc)
    stuffed = stuff(raw)
    without = len(stuffed) + TAIL_BITS
    return FrameBits(
        total_bits=without + INTERMISSION_BITS,
        stuff_bits=len(stuffed) - len(raw),
        bits_without_intermission=without,
        unstuffed_bits=len(raw),
        stuffed_bits=len(stuffed),
        crc=int("".join(map(str, raw[-15:])), 2),
        dlc=dlc,
        extended=extended,
        remote=remote,
    )


@lru_cache(maxsize=8192)
def stuffed_bits(can_id: int, data: bytes, extended: bool, remote: bool, dlc: int) -> int:
    """``FrameBits.stuffed_bits`` (SOF..CRC sequence after stuffing) of a frame, validated.

    The link layer's per-frame entry: everything else about a frame's length follows
    from this one number (+ :data:`TAIL_BITS`, + :data:`INTERMISSION_BITS`), and an int
    is much cheaper to make than a :class:`FrameBits`. ``data`` is b"" for a remote
    frame. Raises ValueError like :func:`frame_bits` (errors are never cached).
    """
    # The checks of _check(), for the usual valid base data frame inline; anything else gets
    # the full check (and its error).
    if extended or remote or not 0 <= can_id <= MAX_STANDARD_ID or dlc != len(data) or dlc > 8:
        dlc = _check(can_id, data, extended, remote, dlc)
    stuffed, state, crc, n_header = _header_state(can_id, extended, remote, dlc)
    loop = _compiled_loop
    if loop is None:
        loop = _load_compiled_loop()
    stuffed, _ = loop(data, stuffed, state, crc)
    return n_header + 8 * len(data) + 15 + stuffed


_DataLoop = Callable[[bytes, int, int, int], tuple[int, int]]
_compiled_loop: _DataLoop | None = None


def _load_compiled_loop() -> _DataLoop:
    """fieldbus.can.bits_kernel's loop, imported at the first frame (not with this module: see
    that module's doc)."""
    global _compiled_loop
    from fieldbus.can.bits_kernel import data_stuff_and_crc

    loop: _DataLoop = data_stuff_and_crc
    _compiled_loop = loop
    return loop
