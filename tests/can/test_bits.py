"""Classical CAN frame length, ISO 11898-1 clause 10.4 (frame format) and 10.5 (bit stuffing).

References used below (bits on the bus include the 3 intermission bits;
"SOF..EOF" excludes them):

=========================  =====  ==========  ===========  =====  ======
frame                      DLC    bits (bus)  SOF..EOF     stuff  CRC
=========================  =====  ==========  ===========  =====  ======
SYNC 0x080, no data          0       51          48          4    0x1C05
0x085 AA AA AA AA            4       79          76          0    0x62B6
0x181 37 02 10 27            4       82          79          3    0x4528
0x02F 3C x 8                 8      131         128         20
0x1FFFFFFF ext, no data      0       74          71          7
=========================  =====  ==========  ===========  =====  ======

0x085 AA.. has no stuff bit at all: its 66-bit SOF..CRC field never holds 5
equal bits in a row, so it is the shortest possible 4-byte frame:
1+11+3+4+32+15 = 66, + 10 tail + 3 intermission = 79.

0x02F 3C.. is a worst-case stuffing pattern: 0x3C = 0011 1100 makes runs of 4
that, with the stuff bit before each run, become runs of 5, so one stuff bit
follows every 4 data bits (16 in the data field alone). The bound
8n + 44 + floor((34 + 8n - 1) / 4) = 64 + 44 + 24 = 132 (+3 = 135) is not
reached by this frame (128 < 132) because the fixed RTR/IDE/r0/DLC bits and
the CRC break the pattern; that no frame exceeds it is checked by hypothesis below.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldbus.can.bits import (
    crc15,
    frame_bit_sequence,
    frame_bits,
    frame_bits_reference,
    stuff,
    stuffed_bits,
    worst_case_bits,
)


def _bits(text: str) -> list[int]:
    """Bits written with spaces between fields; [x] marks a stuff bit."""
    return [int(c) for c in text if c in "01"]


def test_crc15_catalogue_check_value() -> None:
    """CRC-15/CAN (poly 0x4599, init 0, no reflection): check value of ASCII '123456789' is 0x059E."""
    bits = [(b >> i) & 1 for b in b"123456789" for i in range(7, -1, -1)]
    assert crc15(bits) == 0x059E


def test_sync_frame_derived_by_hand() -> None:
    """ISO 11898-1 10.4.2: the CANopen SYNC (COB-ID 0x080, DLC 0), built field by field.

    SOF  ID (0x080)     RTR IDE r0  DLC
    0    000 1000 0000  0   0   0   0000       -> 19 bits, CRC-15 computed over them:

    #  bit  crc_next  register (crc_next = bit XOR reg[14]; reg = reg<<1, XOR 0x4599 if crc_next)
    #    0  0  0  000000000000000
    #    1  0  0  000000000000000
    #    2  0  0  000000000000000
    #    3  0  0  000000000000000
    #    4  1  1  100010110011001
    #    5  0  1  100111010101011
    #    6  0  1  101100011001111
    #    7  0  1  111010000000111
    #    8  0  1  010110110010111
    #    9  0  0  101101100101110
    #   10  0  1  111001111000101
    #   11  0  1  010001000010011
    #   12  0  0  100010000100110
    #   13  0  1  100110111010101
    #   14  0  1  101111000110011
    #   15  0  1  111100111111111
    #   16  0  1  011011001100111
    #   17  0  0  110110011001110
    #   18  0  1  001110000000101   -> CRC = 0x1C05

    Stuffing over SOF..CRC = 0000 1 0000000 000 0000 00 111 0000000 101 (34 bits):
    4 zeros, a 1, then 16 zeros: stuff bits after the 5th, 10th, 15th zero (each
    stuff '1' is a run of 1, so the zeros start a new run) -> 3; one zero, 111,
    then 7 zeros: a stuff bit after the 5th -> 1; then 101. 4 stuff bits.
    Length: 34 + 4 + 1 (CRC delim) + 1 (ACK) + 1 (ACK delim) + 7 (EOF) = 48, +3 intermission = 51.
    """
    seq = frame_bit_sequence(0x080)
    assert seq == _bits("0 00010000000 0 0 0 0000 001110000000101")
    assert crc15(seq[:19]) == 0x1C05
    assert stuff(seq) == _bits("0000 1 00000 [1] 00000 [1] 00000 [1] 0 111 00000 [1] 00 101")
    fb = frame_bits(0x080)
    assert (fb.total_bits, fb.bits_without_intermission, fb.stuff_bits, fb.crc) == (51, 48, 4, 0x1C05)


def test_zero_stuff_frame() -> None:
    """ISO 11898-1 10.5: a field with no run of 5 equal bits gets no stuff bit (0x085, AA AA AA AA)."""
    seq = frame_bit_sequence(0x085, bytes.fromhex("AAAAAAAA"))
    assert seq == _bits("0 00010000101 0 0 0 0100" + "10101010" * 4 + "110001010110110")
    assert stuff(seq) == seq
    fb = frame_bits(0x085, bytes.fromhex("AAAAAAAA"))
    assert (fb.total_bits, fb.bits_without_intermission, fb.stuff_bits, fb.crc) == (79, 76, 0, 0x62B6)


def test_worst_case_stuffing_pattern() -> None:
    """ISO 11898-1 10.5: data 0x3C.. gives one stuff bit per 4 data bits (0x02F, DLC 8: 20 stuff bits)."""
    fb = frame_bits(0x02F, bytes([0x3C] * 8))
    assert (fb.total_bits, fb.bits_without_intermission, fb.stuff_bits) == (131, 128, 20)
    assert worst_case_bits(8) == 132
    assert worst_case_bits(8, intermission=True) == 135
    assert fb.bits_without_intermission <= worst_case_bits(8)


@pytest.mark.parametrize(
    ("can_id", "data", "extended", "bits", "stuff_bits"),
    [
        (0x181, bytes.fromhex("37021027"), False, 82, 3),
        (0x1FFFFFFF, b"", True, 74, 7),
        (0x000, bytes(8), False, 127, 16),
        (0x7FF, bytes([0xFF] * 8), False, 126, 15),
    ],
)
def test_reference_frames(can_id: int, data: bytes, extended: bool, bits: int, stuff_bits: int) -> None:
    fb = frame_bits(can_id, data, extended=extended)
    assert (fb.total_bits, fb.stuff_bits) == (bits, stuff_bits)


def test_extended_frame_fields() -> None:
    """ISO 11898-1 10.4.2.2: extended format = base ID, SRR=1, IDE=1, 18-bit ID extension, RTR, r1, r0."""
    seq = frame_bit_sequence(0x12345678 & 0x1FFFFFFF, b"", extended=True)
    can_id = 0x12345678 & 0x1FFFFFFF
    assert seq[1:12] == [(can_id >> (28 - i)) & 1 for i in range(11)]
    assert seq[12:14] == [1, 1]
    assert seq[14:32] == [(can_id >> (17 - i)) & 1 for i in range(18)]
    assert seq[32:35] == [0, 0, 0]  # RTR (data frame), r1, r0
    assert len(seq) == 1 + 11 + 2 + 18 + 3 + 4 + 15


def test_remote_frame_has_no_data_field() -> None:
    """ISO 11898-1 10.4.3: remote frame: RTR recessive, DLC as requested, no data field."""
    seq = frame_bit_sequence(0x701, b"", remote=True, dlc=1)
    assert seq[12] == 1
    assert seq[15:19] == [0, 0, 0, 1]
    assert len(seq) == 19 + 15
    assert frame_bits(0x701, remote=True, dlc=1).total_bits == 51


def test_invalid_frames_name_the_field() -> None:
    with pytest.raises(ValueError, match="0x800"):
        frame_bits(0x800)
    with pytest.raises(ValueError, match="at most 8"):
        frame_bits(0x100, bytes(9))
    with pytest.raises(ValueError, match="DLC 3"):
        frame_bits(0x100, b"\x01", dlc=3)


frames = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.just(False), st.just(False)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.just(True), st.just(False)),
    st.tuples(st.integers(0, 0x7FF), st.integers(0, 8), st.just(False), st.just(True)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.integers(0, 8), st.just(True), st.just(True)),
)


@settings(max_examples=400, deadline=None)
@given(frames)
def test_every_frame_within_worst_case_bound(frame: tuple) -> None:
    """The stuffing bound 8n+44+floor((34+8n-1)/4) (base) / 8n+64+floor((54+8n-1)/4) (ext) holds.

    For a remote frame the data field is empty, so the bound for n = 0 applies.
    The fast table-driven count, and the link's compiled one, must equal the bit-by-bit reference.
    """
    can_id, payload, extended, remote = frame
    if remote:
        fb = frame_bits(can_id, remote=True, extended=extended, dlc=payload)
        ref = frame_bits_reference(can_id, remote=True, extended=extended, dlc=payload)
        n = 0
    else:
        fb = frame_bits(can_id, payload, extended=extended)
        ref = frame_bits_reference(can_id, payload, extended=extended)
        n = len(payload)
    assert fb == ref
    # the link's per-frame count, its loop compiled (fieldbus.can.bits_kernel): the same number
    data = b"" if remote else payload
    assert stuffed_bits(can_id, data, extended, remote, payload if remote else len(payload)) == ref.stuffed_bits
    assert fb.bits_without_intermission <= worst_case_bits(n, extended=extended)
    assert fb.total_bits == fb.bits_without_intermission + 3
    unstuffed = (34 if not extended else 54) + 8 * n
    assert fb.unstuffed_bits == unstuffed
    assert fb.bits_without_intermission == unstuffed + fb.stuff_bits + 10


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_crc_residue_is_zero(can_id: int, data: bytes) -> None:
    """The CRC register run over SOF..data followed by the CRC sequence ends at 0 (receiver check)."""
    assert crc15(frame_bit_sequence(can_id, data)) == 0
