"""The EtherCAT frame and datagram encoding (ETG.1000.4, 5.x: frame structure, datagram header)."""

from __future__ import annotations

import random
import struct

import pytest

from fieldbus.ethercat.frame import (
    ETH_MIN_FRAME_BYTES,
    ETHERTYPE_ETHERCAT,
    MAX_DATAGRAM_DATA_BYTES,
    Command,
    Datagram,
    EthercatFrame,
    auto_increment_address,
    wire_bytes,
    wire_time_ns,
)


def test_ethernet_ii_header_with_ethertype_0x88a4_and_ecat_header_type_1() -> None:
    """ETG.1000.4: EtherType 0x88A4; EtherCAT header = length (11 bits) | type 1 << 12."""
    raw = EthercatFrame([Datagram.physical(Command.BRD, 0, 0x0000, 2)]).encode()
    assert struct.unpack_from(">H", raw, 12)[0] == ETHERTYPE_ETHERCAT
    (hdr,) = struct.unpack_from("<H", raw, 14)
    assert hdr & 0x07FF == 10 + 2 + 2  # one datagram: header 10, data 2, WKC 2
    assert hdr >> 12 == 1
    assert len(raw) == ETH_MIN_FRAME_BYTES  # padded to the Ethernet minimum (FCS not stored)


def test_datagram_header_fields_and_more_follows_bit() -> None:
    """Datagram: cmd, idx, ADP, ADO, len word (bit 14 circulating, bit 15 more follows), IRQ, data, WKC."""
    a = Datagram.physical(Command.FPWR, 0x1001, 0x0120, b"\x02\x00", idx=7)
    b = Datagram.logical(Command.LRW, 0x00010000, bytes(range(20)), idx=8)
    b.wkc = 9
    b.circulating = True
    raw = EthercatFrame([a, b]).encode()
    cmd, idx, adp, ado, word, irq = struct.unpack_from("<BBHHHH", raw, 16)
    assert (cmd, idx, adp, ado, irq) == (5, 7, 0x1001, 0x0120, 0)
    assert word & 0x07FF == 2 and word & 0x8000 and not word & 0x4000
    second = 16 + 12 + 2
    cmd, idx, laddr, word = struct.unpack_from("<BBIH", raw, second)
    assert (cmd, idx, laddr) == (12, 8, 0x00010000)
    assert word & 0x07FF == 20 and not word & 0x8000 and word & 0x4000
    assert struct.unpack_from("<H", raw, second + 10 + 20)[0] == 9


def test_encode_decode_round_trip() -> None:
    frame = EthercatFrame([
        Datagram.physical(Command.APRD, auto_increment_address(2), 0x0130, 2, idx=1),
        Datagram.physical(Command.ARMW, 0, 0x0910, 8, idx=2),
        Datagram.logical(Command.LRD, 0x12345678, b"\xaa" * 30, idx=3),
    ])
    frame.datagrams[2].wkc = 4
    back = EthercatFrame.decode(frame.encode())
    assert back == frame
    assert back.datagrams[0].adp == 0xFFFE and back.datagrams[0].ado == 0x0130


def test_auto_increment_address_is_minus_position() -> None:
    """APxx addresses the slave at position p with ADP = -p (each slave increments ADP)."""
    assert [auto_increment_address(p) for p in (0, 1, 2)] == [0x0000, 0xFFFF, 0xFFFE]
    with pytest.raises(ValueError, match="negative"):
        auto_increment_address(-1)


def test_decode_errors_name_the_field() -> None:
    raw = bytearray(EthercatFrame([Datagram.physical(Command.BRD, 0, 0, 2)]).encode())
    bad_type = bytearray(raw)
    bad_type[12:14] = b"\x08\x00"
    with pytest.raises(ValueError, match="EtherType"):
        EthercatFrame.decode(bad_type)
    bad_len = bytearray(raw)
    struct.pack_into("<H", bad_len, 14, 0x1000 | 0x7FF)
    with pytest.raises(ValueError, match="length"):
        EthercatFrame.decode(bad_len)
    bad_cmd = bytearray(raw)
    bad_cmd[16] = 0x33
    with pytest.raises(ValueError, match="command"):
        EthercatFrame.decode(bad_cmd)


def test_datagram_too_long_for_a_frame_is_refused() -> None:
    with pytest.raises(ValueError, match="datagram data"):
        Datagram.logical(Command.LRW, 0, MAX_DATAGRAM_DATA_BYTES + 1)
    Datagram.logical(Command.LRW, 0, MAX_DATAGRAM_DATA_BYTES)  # 1486 bytes still fit


def test_wire_time_includes_preamble_fcs_and_ifg() -> None:
    """IEEE 802.3: a minimum frame is 8 + 60 + 4 + 12 = 84 bytes on the wire: 6.72 us at 100 Mbit/s."""
    assert wire_bytes(60) == 84
    assert wire_bytes(20) == 84  # padded
    assert wire_time_ns(60) == 6720
    assert wire_time_ns(1514) == (8 + 1514 + 4 + 12) * 80


def _random_frames(seed: int, n: int) -> list[EthercatFrame]:
    rng = random.Random(seed)
    commands = list(Command)
    frames = []
    for _ in range(n):
        dgs = [Datagram(rng.choice(commands), rng.getrandbits(32),
                        bytes(rng.getrandbits(8) for _ in range(rng.choice([0, 1, 2, 4, 8, rng.randint(0, 300)]))),
                        idx=rng.randint(0, 300), wkc=rng.randint(0, 70_000), irq=rng.randint(0, 70_000),
                        circulating=rng.random() < 0.2)
               for _ in range(rng.randint(1, 5))]
        frames.append(EthercatFrame(dgs, src=bytes(rng.getrandbits(8) for _ in range(6))))
    return frames


def test_the_frame_packed_at_once_is_the_datagrams_packed_one_by_one() -> None:
    """ETG.1000.4 5.3: the one-pack encoder (a layout per frame shape) against the datagram-by-
    datagram reference, on frames of 1-5 datagrams of 0-300 bytes, short ones padded to 60
    bytes; the index, IRQ and working counter cut to their widths."""
    for frame in _random_frames(3, 2000):
        raw = frame.encode()
        assert raw == frame.encode_by_datagram()
        assert len(raw) == frame.length


def test_the_copy_on_the_wire_is_what_the_bytes_decode_to() -> None:
    """The bus hands the slaves EthercatFrame.copy_on_wire(): the frame decode() makes of the
    bytes, with data buffers of its own (a slave writes into them; the master's stay)."""
    for frame in _random_frames(4, 1000):
        copy = frame.copy_on_wire()
        assert copy == EthercatFrame.decode(frame.encode())
        assert all(c.data is not d.data for c, d in zip(copy.datagrams, frame.datagrams, strict=True))
