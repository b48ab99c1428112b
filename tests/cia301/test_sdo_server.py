"""SdoServer against crafted request frames (CiA 301, 7.2.4: SDO protocols; table 22: abort codes).

Pure: no bus, no threads; time is the ``now_ns`` argument.
"""

from __future__ import annotations

import struct
from typing import Any

import pytest

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, Variable
from fieldbus.cia301.sdo_server import SdoServer, add_sdo_server_objects, sdo_crc
from fieldbus.cia301.service import frame

NODE = 5
RX = 0x600 + NODE
TX = 0x580 + NODE
DOMAIN = bytes(range(256)) * 4 + b"tail"  # 1028 bytes


def _refuse(var: Variable, value: Any) -> None:
    raise SdoAbortError(SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE, var.ref())


def _buggy(var: Variable, value: Any) -> None:
    raise ZeroDivisionError("application bug")


def make_od() -> ObjectDictionary:
    od = ObjectDictionary(NODE)
    add_sdo_server_objects(od, NODE)
    od.add_variable(0x1000, "Device type", DataType.UNSIGNED32, access=AccessType.RO, default=0x00020192)
    od.add_variable(0x2000, "u8", DataType.UNSIGNED8, default=0x11)
    od.add_variable(0x2001, "i16", DataType.INTEGER16, default=0, low_limit=-100, high_limit=100)
    od.add_variable(0x2002, "wo", DataType.UNSIGNED32, access=AccessType.WO)
    od.add_variable(0x2003, "name", DataType.VISIBLE_STRING, default="hello world")
    od.add_variable(0x2004, "domain", DataType.DOMAIN, default=DOMAIN)
    od.add_variable(0x2005, "locked", DataType.UNSIGNED16).write_hooks.append(_refuse)
    od.add_variable(0x2006, "flag", DataType.BOOLEAN, default=False)
    od.add_variable(0x2007, "u64", DataType.UNSIGNED64, default=7)
    od.add_variable(0x2008, "buggy", DataType.UNSIGNED8).write_hooks.append(_buggy)
    return od


@pytest.fixture
def od() -> ObjectDictionary:
    return make_od()


@pytest.fixture
def srv(od: ObjectDictionary) -> SdoServer:
    return SdoServer(od, NODE, timeout_s=1.0)


def req(srv: SdoServer, data: bytes, now_ns: int = 0) -> list[bytes]:
    """Send one request; every answer must be an eight-byte frame on 0x580 + node."""
    out = srv.on_frame(frame(RX, data.ljust(8, b"\x00")), now_ns)
    for msg in out:
        assert msg.arbitration_id == TX and msg.dlc == 8 and not msg.is_extended_id
    return [bytes(m.data) for m in out]


def mux(cmd: int, index: int, sub: int = 0, tail: bytes = b"") -> bytes:
    return (struct.pack("<BHB", cmd, index, sub) + tail).ljust(8, b"\x00")


def aborted(resp: list[bytes], index: int | None = None, sub: int = 0) -> int:
    assert len(resp) == 1 and resp[0][0] == 0x80, resp
    cmd, idx, s, code = struct.unpack("<BHBI", resp[0])
    if index is not None:
        assert (idx, s) == (index, sub)
    return code


# --- 0x1200 ------------------------------------------------------------------------------


def test_0x1200_sdo_server_parameter_defaults(od: ObjectDictionary) -> None:
    """CiA 301 7.5.2.33: 0x1200 sub0 = 2, COB-IDs 0x600 + node and 0x580 + node."""
    assert od.get(0x1200, 0) == 2
    assert od.get(0x1200, 1) == 0x605
    assert od.get(0x1200, 2) == 0x585


def test_0x1200_server_reads_its_cob_ids_from_the_od(od: ObjectDictionary, srv: SdoServer) -> None:
    """The server listens and answers on the COB-IDs held in 0x1200, and is silent while they are invalid."""
    od.find(0x1200, 1).value = 0x640
    od.find(0x1200, 2).value = 0x5C0
    assert req(srv, mux(0x40, 0x2000)) == []  # 0x605 is no longer the server's
    out = srv.on_frame(frame(0x640, mux(0x40, 0x2000).ljust(8, b"\x00")), 0)
    assert [m.arbitration_id for m in out] == [0x5C0]
    od.find(0x1200, 1).value = 0x80000000 | 0x640
    assert srv.on_frame(frame(0x640, mux(0x40, 0x2000).ljust(8, b"\x00")), 0) == []


def test_server_needs_0x1200_in_the_od() -> None:
    with pytest.raises(ValueError, match="0x1200"):
        SdoServer(ObjectDictionary(NODE), NODE)


# --- expedited and segmented upload ------------------------------------------------------


def test_7_2_4_3_6_expedited_upload(srv: SdoServer) -> None:
    """Initiate upload response with e=1, s=1 and n = 4 - size."""
    assert req(srv, mux(0x40, 0x1000)) == [mux(0x43, 0x1000, 0, struct.pack("<I", 0x00020192))]
    assert req(srv, mux(0x40, 0x2000)) == [mux(0x4F, 0x2000, 0, b"\x11\x00\x00\x00")]
    assert req(srv, mux(0x40, 0x1200, 2)) == [mux(0x43, 0x1200, 2, struct.pack("<I", 0x585))]


def test_7_2_4_3_7_segmented_upload_with_toggle_and_last_segment(srv: SdoServer) -> None:
    """Segmented upload: size indicated, toggle alternates from 0, c marks the last segment, n its padding."""
    assert req(srv, mux(0x40, 0x2003)) == [mux(0x41, 0x2003, 0, struct.pack("<I", 11))]
    assert req(srv, b"\x60") == [b"\x00hello w"]
    assert req(srv, b"\x70") == [bytes([0x10 | (3 << 1) | 1]) + b"orld\x00\x00\x00"]
    assert not srv.busy


def test_7_2_4_3_7_segmented_upload_of_empty_string(od: ObjectDictionary, srv: SdoServer) -> None:
    """An empty VISIBLE_STRING is a segmented upload of size 0 with one empty last segment (n=7, c=1)."""
    od.find(0x2003).value = ""
    assert req(srv, mux(0x40, 0x2003)) == [mux(0x41, 0x2003, 0, struct.pack("<I", 0))]
    assert req(srv, b"\x60") == [bytes([0x0F]) + bytes(7)]


def test_7_2_4_3_7_segmented_upload_of_domain(srv: SdoServer) -> None:
    out = req(srv, mux(0x40, 0x2004))
    assert struct.unpack_from("<I", out[0], 4)[0] == len(DOMAIN)
    got = bytearray()
    toggle = 0
    while True:
        (seg,) = req(srv, bytes([0x60 | toggle << 4]))
        assert (seg[0] >> 4) & 1 == toggle
        got += seg[1:8 - ((seg[0] >> 1) & 7)]
        toggle ^= 1
        if seg[0] & 1:
            break
    assert bytes(got) == DOMAIN


def test_0x05030000_toggle_bit_not_alternated_in_upload(srv: SdoServer) -> None:
    req(srv, mux(0x40, 0x2004))
    req(srv, b"\x60")
    assert aborted(req(srv, b"\x60"), 0x2004) == 0x05030000
    assert not srv.busy


# --- expedited and segmented download ----------------------------------------------------


def test_7_2_4_3_3_expedited_download(od: ObjectDictionary, srv: SdoServer) -> None:
    assert req(srv, mux(0x2F, 0x2000, 0, b"\x42")) == [mux(0x60, 0x2000)]
    assert od.get(0x2000) == 0x42
    assert req(srv, mux(0x2B, 0x2001, 0, struct.pack("<h", -7))) == [mux(0x60, 0x2001)]
    assert od.get(0x2001) == -7


def test_7_2_4_3_3_expedited_download_size_not_indicated(od: ObjectDictionary, srv: SdoServer) -> None:
    """e=1, s=0: a fixed-size object takes its own length from the four data bytes."""
    assert req(srv, mux(0x22, 0x2000, 0, b"\x09\xAA\xBB\xCC")) == [mux(0x60, 0x2000)]
    assert od.get(0x2000) == 9


def test_7_2_4_3_4_segmented_download_writes_only_when_complete(od: ObjectDictionary, srv: SdoServer) -> None:
    text = b"gantry axis Y1"
    assert req(srv, mux(0x21, 0x2003, 0, struct.pack("<I", len(text)))) == [mux(0x60, 0x2003)]
    assert req(srv, b"\x00" + text[:7]) == [b"\x20" + bytes(7)]
    assert od.get(0x2003) == "hello world"  # no partially written value
    assert req(srv, b"\x11" + text[7:]) == [b"\x30" + bytes(7)]
    assert od.get(0x2003) == "gantry axis Y1"


def test_7_2_4_3_4_segmented_download_size_not_indicated(od: ObjectDictionary, srv: SdoServer) -> None:
    assert req(srv, mux(0x20, 0x2004)) == [mux(0x60, 0x2004)]
    req(srv, b"\x00abcdefg")
    req(srv, bytes([0x10 | (5 << 1) | 1]) + b"hi")
    assert od.get(0x2004) == b"abcdefghi"


def test_0x05030000_toggle_bit_not_alternated_in_download(od: ObjectDictionary, srv: SdoServer) -> None:
    req(srv, mux(0x21, 0x2003, 0, struct.pack("<I", 14)))
    assert aborted(req(srv, b"\x10abcdefg"), 0x2003) == 0x05030000
    assert od.get(0x2003) == "hello world"


def test_0x06070010_indicated_size_not_matched_at_end_of_download(od: ObjectDictionary, srv: SdoServer) -> None:
    req(srv, mux(0x21, 0x2004, 0, struct.pack("<I", 20)))
    assert aborted(req(srv, bytes([0x01]) + b"1234567")) == 0x06070010
    assert od.get(0x2004) == DOMAIN


def test_0x06070012_download_longer_than_indicated(srv: SdoServer) -> None:
    req(srv, mux(0x21, 0x2004, 0, struct.pack("<I", 5)))
    assert aborted(req(srv, b"\x001234567")) == 0x06070012


def test_0x06070012_and_0x06070013_fixed_size_length_checked(od: ObjectDictionary, srv: SdoServer) -> None:
    """A fixed-size object checks both the expedited length and the size indicated for a segmented download."""
    assert aborted(req(srv, mux(0x2B, 0x2000, 0, b"\x01\x02")), 0x2000) == 0x06070012
    assert aborted(req(srv, mux(0x2F, 0x2001, 0, b"\x01")), 0x2001) == 0x06070013
    assert aborted(req(srv, mux(0x21, 0x2007, 0, struct.pack("<I", 9)))) == 0x06070012
    assert aborted(req(srv, mux(0x21, 0x2007, 0, struct.pack("<I", 3)))) == 0x06070013
    assert od.get(0x2000) == 0x11


# --- OD access errors mapped to abort codes ----------------------------------------------


def test_0x06020000_object_does_not_exist(srv: SdoServer) -> None:
    assert aborted(req(srv, mux(0x40, 0x3000)), 0x3000) == 0x06020000
    assert aborted(req(srv, mux(0x2F, 0x3000, 0, b"\x01")), 0x3000) == 0x06020000
    assert aborted(req(srv, mux(0xA4, 0x3000, 0, bytes([127, 0]))), 0x3000) == 0x06020000


def test_0x06090011_sub_index_does_not_exist(srv: SdoServer) -> None:
    assert aborted(req(srv, mux(0x40, 0x1200, 3)), 0x1200, 3) == 0x06090011
    assert aborted(req(srv, mux(0xC6, 0x1200, 9, struct.pack("<I", 4))), 0x1200, 9) == 0x06090011


def test_0x06010002_write_of_read_only(srv: SdoServer) -> None:
    """Read-only is refused at initiate, for expedited, segmented and block downloads alike."""
    assert aborted(req(srv, mux(0x23, 0x1000, 0, b"\0\0\0\0"))) == 0x06010002
    assert aborted(req(srv, mux(0x21, 0x1000, 0, struct.pack("<I", 4)))) == 0x06010002
    assert aborted(req(srv, mux(0xC6, 0x1200, 1, struct.pack("<I", 4)))) == 0x06010002


def test_0x06010001_read_of_write_only(srv: SdoServer) -> None:
    assert aborted(req(srv, mux(0x40, 0x2002)), 0x2002) == 0x06010001
    assert aborted(req(srv, mux(0xA4, 0x2002, 0, bytes([127, 0])))) == 0x06010001


def test_0x06090030_invalid_value(srv: SdoServer) -> None:
    assert aborted(req(srv, mux(0x2F, 0x2006, 0, b"\x02"))) == 0x06090030


def test_0x06090031_and_0x06090032_value_range(od: ObjectDictionary, srv: SdoServer) -> None:
    assert aborted(req(srv, mux(0x2B, 0x2001, 0, struct.pack("<h", 101)))) == 0x06090031
    assert aborted(req(srv, mux(0x2B, 0x2001, 0, struct.pack("<h", -101)))) == 0x06090032
    assert od.get(0x2001) == 0


def test_0x08000022_device_state_from_a_write_hook(od: ObjectDictionary, srv: SdoServer) -> None:
    assert aborted(req(srv, mux(0x2B, 0x2005, 0, b"\x01\x00")), 0x2005) == 0x08000022
    assert od.get(0x2005) == 0


def test_0x08000000_application_bug_in_a_hook_is_a_general_error(srv: SdoServer) -> None:
    """An unexpected exception in a hook never escapes the node."""
    assert aborted(req(srv, mux(0x2F, 0x2008, 0, b"\x01"))) == 0x08000000


def test_0x05040005_out_of_memory(od: ObjectDictionary) -> None:
    srv = SdoServer(od, NODE, max_transfer_bytes=100)
    assert aborted(req(srv, mux(0x21, 0x2004, 0, struct.pack("<I", 101)))) == 0x05040005
    assert aborted(req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", 101)))) == 0x05040005
    req(srv, mux(0x20, 0x2004))  # size not indicated: caught as the bytes arrive
    out: list[bytes] = []
    for k in range(15):
        out = req(srv, bytes([(k & 1) << 4]) + b"x" * 7)
    assert aborted(out) == 0x05040005


# --- command specifier, abort, timeout, frame format -------------------------------------


@pytest.mark.parametrize("cmd", [0xE0, 0xFF, 0x00, 0x60, 0xA3, 0xA2, 0xA1, 0xC1])
def test_0x05040001_command_specifier_invalid_when_idle(srv: SdoServer, cmd: int) -> None:
    """ccs 7, and segments or block sub-commands with no transfer in progress."""
    assert aborted(req(srv, bytes([cmd]))) == 0x05040001


def test_0x05040001_new_initiate_during_segmented_transfer(srv: SdoServer) -> None:
    req(srv, mux(0x40, 0x2004))
    assert aborted(req(srv, mux(0x40, 0x2000)), 0x2004) == 0x05040001
    assert not srv.busy


def test_7_2_4_3_17_abort_from_client_ends_transfer_silently(od: ObjectDictionary, srv: SdoServer) -> None:
    req(srv, mux(0x21, 0x2003, 0, struct.pack("<I", 14)))
    req(srv, b"\x00abcdefg")
    assert req(srv, mux(0x80, 0x2003, 0, struct.pack("<I", 0x08000000))) == []
    assert not srv.busy and srv.next_deadline_ns() is None
    assert od.get(0x2003) == "hello world"
    assert req(srv, mux(0x40, 0x2000)) == [mux(0x4F, 0x2000, 0, b"\x11\x00\x00\x00")]


def test_0x05040000_timeout_from_process(srv: SdoServer) -> None:
    """A transfer with no request for timeout_s is aborted by the server."""
    req(srv, mux(0x40, 0x2004), now_ns=10_000_000_000)
    assert srv.next_deadline_ns() == 11_000_000_000
    assert srv.process(10_500_000_000) == []
    req(srv, b"\x60", now_ns=10_500_000_000)  # activity re-arms the timeout
    assert srv.next_deadline_ns() == 11_500_000_000
    assert srv.process(11_400_000_000) == []
    out = srv.process(11_500_000_000)
    assert len(out) == 1 and out[0].arbitration_id == TX
    assert aborted([bytes(out[0].data)], 0x2004) == 0x05040000
    assert not srv.busy and srv.process(20_000_000_000) == []


def test_idle_server_has_no_deadline(srv: SdoServer) -> None:
    assert srv.next_deadline_ns() is None
    assert srv.process(100_000_000_000) == []


@pytest.mark.parametrize("dlc", [0, 1, 4, 7])
def test_7_2_4_3_frames_with_dlc_other_than_8_are_ignored(srv: SdoServer, dlc: int) -> None:
    """CiA 301 SDO frames carry eight bytes; shorter ones are dropped (as CANopenNode does),
    and do not disturb a transfer in progress."""
    assert srv.on_frame(frame(RX, mux(0x40, 0x2000, 0, b"\0\0\0\0")[:dlc]), 0) == []
    req(srv, mux(0x40, 0x2004))
    assert srv.on_frame(frame(RX, b"\x70\x00\x00\x00\x00\x00\x00\x00"[:dlc]), 0) == []
    assert srv.busy
    assert len(req(srv, b"\x60")) == 1


def test_other_cob_ids_and_remote_frames_are_ignored(srv: SdoServer) -> None:
    assert srv.on_frame(frame(0x606, mux(0x40, 0x2000, 0, bytes(4))), 0) == []
    assert srv.on_frame(frame(RX, bytes(8), remote=True, dlc=8), 0) == []


# --- block download ----------------------------------------------------------------------


def block_segments(data: bytes, start: int, count: int) -> list[bytes]:
    """Sub-block segments seqno 1..count carrying ``data`` from ``start`` (c on the last data)."""
    out = []
    for k in range(count):
        pos = start + 7 * k
        chunk = data[pos:pos + 7]
        last = pos + 7 >= len(data)
        out.append(bytes([(0x80 if last else 0) | (k + 1)]) + chunk.ljust(7, b"\x00"))
        if last:
            break
    return out


def test_7_2_4_3_9_block_download_with_crc(od: ObjectDictionary) -> None:
    """Initiate (size, cc), sub-blocks of the server's blksize, acks, end with n and CRC."""
    srv = SdoServer(od, NODE, block_size=4)
    data = bytes(range(60))  # 9 segments: sub-blocks of 4, 4, 1; last segment has 4 bytes
    assert req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", len(data)))) == [mux(0xA4, 0x2004, 0, b"\x04")]
    pos = 0
    for expected in (4, 4, 1):
        segs = block_segments(data, pos, 4)
        out: list[bytes] = []
        for s in segs:
            out = req(srv, s)
        assert out == [bytes([0xA2, expected, 4]) + bytes(5)]
        pos += 7 * expected
    assert od.get(0x2004) == DOMAIN  # nothing written before the end
    n = 63 - 60
    assert req(srv, bytes([0xC1 | n << 2]) + struct.pack("<H", sdo_crc(data))) == [b"\xA1" + bytes(7)]
    assert od.get(0x2004) == data and not srv.busy


def test_7_2_4_3_10_block_download_retransmission_after_lost_segment(od: ObjectDictionary) -> None:
    """A lost segment: the ack names the last segment received in order; the client resends from there."""
    srv = SdoServer(od, NODE, block_size=4)
    data = bytes(range(100, 128))  # exactly 4 segments
    req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", len(data))))
    segs = block_segments(data, 0, 4)
    assert req(srv, segs[0]) == []
    assert req(srv, segs[2]) == []  # segment 2 was lost; 3 is out of order
    assert req(srv, segs[3]) == [bytes([0xA2, 1, 4]) + bytes(5)]
    for s in block_segments(data, 7, 4):
        out = req(srv, s)
    assert out == [bytes([0xA2, 3, 4]) + bytes(5)]
    assert req(srv, bytes([0xC1]) + struct.pack("<H", sdo_crc(data))) == [b"\xA1" + bytes(7)]
    assert od.get(0x2004) == data


def test_0x05040004_block_download_crc_error(od: ObjectDictionary, srv: SdoServer) -> None:
    data = b"0123456789"
    req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", len(data))))
    for s in block_segments(data, 0, 127):
        req(srv, s)
    bad = sdo_crc(data) ^ 0x0001
    assert aborted(req(srv, bytes([0xC1 | 4 << 2]) + struct.pack("<H", bad)), 0x2004) == 0x05040004
    assert od.get(0x2004) == DOMAIN


def test_7_2_4_3_11_block_download_crc_not_checked_without_cc(od: ObjectDictionary, srv: SdoServer) -> None:
    data = b"0123456789"
    req(srv, mux(0xC2, 0x2004, 0, struct.pack("<I", len(data))))
    for s in block_segments(data, 0, 127):
        req(srv, s)
    assert req(srv, bytes([0xC1 | 4 << 2]) + b"\x00\x00") == [b"\xA1" + bytes(7)]
    assert od.get(0x2004) == data


def test_0x06070010_block_download_size_mismatch_at_end(od: ObjectDictionary, srv: SdoServer) -> None:
    data = b"0123456789"
    req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", 12)))
    for s in block_segments(data, 0, 127):
        req(srv, s)
    assert aborted(req(srv, bytes([0xC1 | 4 << 2]) + struct.pack("<H", sdo_crc(data)))) == 0x06070010


@pytest.mark.parametrize("seq", [0x00, 0x05])
def test_0x05040003_block_download_invalid_sequence_number(od: ObjectDictionary, seq: int) -> None:
    """Sequence number 0, or one beyond the block size the server asked for."""
    srv = SdoServer(od, NODE, block_size=4)
    req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", 100)))
    assert aborted(req(srv, bytes([seq]) + b"abcdefg"), 0x2004) == 0x05040003


def test_0x05040001_block_download_wrong_end_request(od: ObjectDictionary, srv: SdoServer) -> None:
    req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", 3)))
    req(srv, b"\x81abc\x00\x00\x00\x00")
    assert aborted(req(srv, b"\x40")) == 0x05040001


def test_7_2_4_3_9_block_download_of_fixed_size_object(od: ObjectDictionary, srv: SdoServer) -> None:
    req(srv, mux(0xC6, 0x2001, 0, struct.pack("<I", 2)))
    assert req(srv, b"\x81" + struct.pack("<h", 55) + bytes(5)) == [bytes([0xA2, 1, 127]) + bytes(5)]
    req(srv, bytes([0xC1 | 5 << 2]) + struct.pack("<H", sdo_crc(struct.pack("<h", 55))))
    assert od.get(0x2001) == 55


# --- block upload ------------------------------------------------------------------------


def run_block_upload(srv: SdoServer, index: int, blksize: int, cc: bool = True) -> bytes:
    (init,) = req(srv, mux(0xA0 | (4 if cc else 0), index, 0, bytes([blksize, 0])))
    assert init[0] == 0xC6 and struct.unpack_from("<HB", init, 1) == (index, 0)
    size = struct.unpack_from("<I", init, 4)[0]
    got = bytearray()
    out = req(srv, b"\xA3")
    while True:
        assert 1 <= len(out) <= blksize
        for k, seg in enumerate(out, start=1):
            assert seg[0] & 0x7F == k
            got += seg[1:]
        last = bool(out[-1][0] & 0x80)
        out = req(srv, bytes([0xA2, len(out), blksize]))
        if last:
            break
    (end,) = out
    assert end[0] & 0xE3 == 0xC1
    n = (end[0] >> 2) & 7
    del got[len(got) - n:]
    assert struct.unpack_from("<H", end, 1)[0] == sdo_crc(got)
    assert req(srv, b"\xA1") == []
    assert not srv.busy
    assert len(got) == size
    return bytes(got)


def test_7_2_4_3_12_block_upload_with_crc(srv: SdoServer) -> None:
    assert run_block_upload(srv, 0x2004, 127) == DOMAIN
    assert run_block_upload(srv, 0x2004, 5) == DOMAIN
    assert run_block_upload(srv, 0x2003, 1, cc=False) == b"hello world"


def test_7_2_4_3_12_block_upload_of_empty_domain(od: ObjectDictionary, srv: SdoServer) -> None:
    od.find(0x2004).value = b""
    assert run_block_upload(srv, 0x2004, 10) == b""


def test_7_2_4_3_13_block_upload_retransmits_from_last_acknowledged(srv: SdoServer) -> None:
    """An ack with ackseq < segments sent: the next sub-block starts after segment ackseq."""
    req(srv, mux(0xA4, 0x2004, 0, bytes([4, 0])))
    first = req(srv, b"\xA3")
    assert [s[0] for s in first] == [1, 2, 3, 4]
    again = req(srv, bytes([0xA2, 2, 4]))  # segments 3 and 4 were lost
    assert [s[0] for s in again] == [1, 2, 3, 4]
    assert again[0][1:] == DOMAIN[14:21] == first[2][1:]


def test_7_2_4_3_13_block_upload_client_changes_block_size(srv: SdoServer) -> None:
    req(srv, mux(0xA4, 0x2004, 0, bytes([4, 0])))
    req(srv, b"\xA3")
    nxt = req(srv, bytes([0xA2, 4, 2]))
    assert [s[0] for s in nxt] == [1, 2] and nxt[0][1:] == DOMAIN[28:35]


def test_7_2_4_3_12_protocol_switch_threshold(srv: SdoServer) -> None:
    """With pst > 0 and the object no longer than pst, the server answers as for a normal upload."""
    assert req(srv, mux(0xA4, 0x2000, 0, bytes([127, 4]))) == [mux(0x4F, 0x2000, 0, b"\x11\x00\x00\x00")]
    assert req(srv, mux(0xA4, 0x2003, 0, bytes([127, 20]))) == [mux(0x41, 0x2003, 0, struct.pack("<I", 11))]
    assert req(srv, b"\x60") == [b"\x00hello w"]
    # above the threshold, block upload proceeds
    assert req(srv, b"\x70")[0][0] & 1
    assert req(srv, mux(0xA4, 0x2003, 0, bytes([127, 10])))[0][0] == 0xC6


@pytest.mark.parametrize("blksize", [0, 128, 255])
def test_0x05040002_invalid_block_size_in_block_upload(srv: SdoServer, blksize: int) -> None:
    assert aborted(req(srv, mux(0xA4, 0x2004, 0, bytes([blksize, 0]))), 0x2004) == 0x05040002


def test_0x05040002_invalid_block_size_in_block_upload_ack(srv: SdoServer) -> None:
    req(srv, mux(0xA4, 0x2004, 0, bytes([4, 0])))
    req(srv, b"\xA3")
    assert aborted(req(srv, bytes([0xA2, 4, 0]))) == 0x05040002


def test_0x05040003_block_upload_ack_beyond_segments_sent(srv: SdoServer) -> None:
    req(srv, mux(0xA4, 0x2004, 0, bytes([4, 0])))
    req(srv, b"\xA3")
    assert aborted(req(srv, bytes([0xA2, 5, 4])), 0x2004) == 0x05040003


def test_0x05040001_block_upload_expects_start(srv: SdoServer) -> None:
    req(srv, mux(0xA4, 0x2004, 0, bytes([4, 0])))
    assert aborted(req(srv, bytes([0xA2, 0, 4]))) == 0x05040001


def test_0x05040000_block_upload_timeout_waiting_for_ack(srv: SdoServer) -> None:
    req(srv, mux(0xA4, 0x2004, 0, bytes([4, 0])), now_ns=1_000_000_000)
    req(srv, b"\xA3", now_ns=1_100_000_000)
    out = srv.process(2_100_000_000)
    assert aborted([bytes(out[0].data)], 0x2004) == 0x05040000


def test_crc_is_crc16_ccitt_xmodem() -> None:
    """CiA 301 7.2.4.3.16: CRC-16 CCITT, polynomial 0x1021, initial 0; check value of "123456789"."""
    assert sdo_crc(b"123456789") == 0x31C3
    assert sdo_crc(b"") == 0


def test_7_2_4_3_10_block_download_stalled_sub_block_is_acknowledged(od: ObjectDictionary) -> None:
    """The last segments of a sub-block were lost: after half the timeout the server acknowledges
    the segments received in order, so the client retransmits instead of waiting for the abort."""
    srv = SdoServer(od, NODE, timeout_s=1.0, block_size=4)
    data = bytes(range(40, 68))  # 4 segments
    req(srv, mux(0xC6, 0x2004, 0, struct.pack("<I", len(data))), now_ns=0)
    segs = block_segments(data, 0, 4)
    req(srv, segs[0], now_ns=100_000_000)
    req(srv, segs[1], now_ns=200_000_000)  # segments 3 and 4 are lost
    assert srv.next_deadline_ns() == 700_000_000
    assert srv.process(690_000_000) == []
    (ack,) = srv.process(700_000_000)
    assert bytes(ack.data) == bytes([0xA2, 2, 4]) + bytes(5)
    assert srv.next_deadline_ns() == 1_200_000_000  # then only the abort timeout is left
    out: list[bytes] = []
    for s in block_segments(data, 14, 4):
        out = req(srv, s, now_ns=800_000_000)
    assert out == [bytes([0xA2, 2, 4]) + bytes(5)]
    assert req(srv, bytes([0xC1]) + struct.pack("<H", sdo_crc(data)), now_ns=900_000_000) == [b"\xA1" + bytes(7)]
    assert od.get(0x2004) == data
