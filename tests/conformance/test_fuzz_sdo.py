"""Fuzzing the SDO server with arbitrary CAN frames (CiA 301, 7.2.4; abort codes of table 22).

Whatever arrives, the server never raises, answers only with eight-byte SDO
frames on 0x580 + node, answers malformed requests with the right abort code,
and leaves every typed OD entry decodable and in range.
"""

from __future__ import annotations

import struct
from typing import Any

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, Variable
from fieldbus.cia301.sdo_server import SdoServer, add_sdo_server_objects
from fieldbus.cia301.service import frame

NODE = 0x2A
RX = 0x600 + NODE
TX = 0x580 + NODE
KNOWN = [0x1000, 0x1200, 0x2000, 0x2001, 0x2002, 0x2003, 0x2004, 0x2005, 0x2006, 0x2007]
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _refuse_odd(var: Variable, value: Any) -> None:
    if int(value) % 2:
        raise SdoAbortError(SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE, var.ref())


def make_od() -> ObjectDictionary:
    od = ObjectDictionary(NODE)
    add_sdo_server_objects(od, NODE)
    od.add_variable(0x1000, "Device type", DataType.UNSIGNED32, access=AccessType.RO, default=0x00020192)
    od.add_variable(0x2000, "u8", DataType.UNSIGNED8, default=1)
    od.add_variable(0x2001, "i16", DataType.INTEGER16, default=0, low_limit=-1000, high_limit=1000)
    od.add_variable(0x2002, "wo u32", DataType.UNSIGNED32, access=AccessType.WO)
    od.add_variable(0x2003, "name", DataType.VISIBLE_STRING, default="fuzz")
    od.add_variable(0x2004, "domain", DataType.DOMAIN, default=bytes(range(100)))
    od.add_variable(0x2005, "flag", DataType.BOOLEAN, default=False)
    od.add_variable(0x2006, "r64", DataType.REAL64, default=0.5)
    od.add_variable(0x2007, "even u16", DataType.UNSIGNED16, default=2).write_hooks.append(_refuse_odd)
    return od


def check_od_consistent(od: ObjectDictionary) -> None:
    for var in od.variables():
        value = var.value
        raw = var.encode(value)
        if var.size is not None:
            assert len(raw) == var.size, var.ref()
        assert var.decode(raw) == value or var.data_type.is_float, var.ref()
        if var.data_type.is_integer:
            var.check_value(value)  # in the type's range and the entry's limits


def send(srv: SdoServer, msg: can.Message, now_ns: int = 0) -> list[bytes]:
    out = srv.on_frame(msg, now_ns)
    for m in out:
        assert m.arbitration_id == TX and m.dlc == 8 and len(m.data) == 8
        assert not m.is_extended_id and not m.is_remote_frame
        if m.data[0] == 0x80:  # an abort carries a CiA 301 code
            SdoAbortCode(struct.unpack_from("<I", m.data, 4)[0])
    return [bytes(m.data) for m in out]


def request(data: bytes) -> can.Message:
    return frame(RX, data)


def abort_code(out: list[bytes]) -> int:
    assert len(out) == 1 and out[0][0] == 0x80, out
    return struct.unpack_from("<I", out[0], 4)[0]


# Frames: mostly on the server's COB-ID with eight bytes and a plausible command byte,
# so that the fuzzer reaches the deep states (segments, sub-blocks) and not only the door.
commands = st.sampled_from(
    [0x00, 0x10, 0x01, 0x11, 0x20, 0x21, 0x22, 0x23, 0x2B, 0x2F, 0x40, 0x60, 0x70, 0x80,
     0xA0, 0xA4, 0xA1, 0xA2, 0xA3, 0xC0, 0xC2, 0xC4, 0xC6, 0xC1, 0xC5, 0xE0]
) | st.integers(0, 255)
known = st.sampled_from(KNOWN)
mux_bytes = st.tuples(
    st.one_of(known, known, known, st.integers(0, 0xFFFF)),
    st.one_of(st.just(0), st.just(0), st.integers(0, 3), st.integers(0, 255)),
)


@st.composite
def sdo_frames(draw: st.DrawFn) -> can.Message:
    kind = draw(st.integers(0, 9))
    if kind == 0:  # anything at all
        dlc = draw(st.integers(0, 8))
        return frame(draw(st.integers(0, 0x7FF)), draw(st.binary(min_size=dlc, max_size=dlc)))
    if kind == 1:  # the right COB-ID, any length
        dlc = draw(st.integers(0, 8))
        return request(draw(st.binary(min_size=dlc, max_size=dlc)))
    cmd = draw(commands)
    index, sub = draw(mux_bytes)
    if kind < 6:
        tail = draw(st.binary(min_size=4, max_size=4))
        return request(struct.pack("<BHB", cmd, index, sub) + tail)
    return request(bytes([cmd]) + draw(st.binary(min_size=7, max_size=7)))


@st.composite
def initiates(draw: st.DrawFn) -> can.Message:
    """Well-formed requests that open a transfer, so that the fuzzer reaches every state."""
    index = draw(st.sampled_from([0x2003, 0x2004, 0x2001, 0x2005]))
    kind = draw(st.integers(0, 4))
    if kind == 0:
        return request(struct.pack("<BHBI", 0x40, index, 0, 0))
    if kind == 1:
        return request(struct.pack("<BHBI", 0x21, index, 0, draw(st.integers(0, 60))))
    if kind == 2:
        return request(struct.pack("<BHBI", 0x20, index, 0, 0))
    if kind == 3:
        blk, pst = draw(st.integers(1, 8)), draw(st.integers(0, 12))
        return request(struct.pack("<BHBBBH", 0xA4, index, 0, blk, pst, 0))
    return request(struct.pack("<BHBI", draw(st.sampled_from([0xC6, 0xC2])), index, 0, draw(st.integers(0, 60))))


@st.composite
def continuations(draw: st.DrawFn) -> can.Message:
    """Segments, sub-block segments, starts, acks and ends, right or wrong."""
    rest = draw(st.binary(min_size=7, max_size=7))
    kind = draw(st.integers(0, 5))
    if kind == 0:  # download segment, toggle n c
        return request(bytes([draw(st.integers(0, 0x1F))]) + rest)
    if kind == 1:  # upload segment request
        return request(bytes([draw(st.sampled_from([0x60, 0x70]))]) + rest)
    if kind == 2:  # block upload start / end / ack
        ack = bytes([0xA2, draw(st.integers(0, 9)), draw(st.integers(0, 9))])
        return request(draw(st.sampled_from([b"\xA3", b"\xA1", ack])).ljust(8, b"\x00"))
    if kind == 3:  # block download segment
        return request(bytes([draw(st.integers(1, 9)) | (0x80 if draw(st.booleans()) else 0)]) + rest)
    if kind == 4:  # block download end
        return request(bytes([0xC1 | draw(st.integers(0, 7)) << 2]) + rest)
    return request(struct.pack("<BHBI", 0x80, 0x2004, 0, 0x08000000))  # client abort


@st.composite
def segment_for(draw: st.DrawFn, state: str) -> can.Message:
    """A continuation that fits the server's state (toggle, sequence numbers and CRC random)."""
    rest = draw(st.binary(min_size=7, max_size=7))
    if state == "DOWNLOAD_SEGMENTED":
        return request(bytes([draw(st.integers(0, 0x1F))]) + rest)
    if state == "UPLOAD_SEGMENTED":
        return request(bytes([draw(st.sampled_from([0x60, 0x70]))]) + rest)
    if state == "BLOCK_DOWNLOAD":
        return request(bytes([draw(st.integers(1, 9)) | (0x80 if draw(st.integers(0, 5)) == 0 else 0)]) + rest)
    if state == "BLOCK_DOWNLOAD_END":
        return request(bytes([0xC1 | draw(st.integers(0, 7)) << 2]) + rest)
    if state == "BLOCK_UPLOAD_INITIATED":
        return request(b"\xA3".ljust(8, b"\x00"))
    if state == "BLOCK_UPLOAD_SENDING":
        return request(bytes([0xA2, draw(st.integers(0, 9)), draw(st.integers(0, 9))]).ljust(8, b"\x00"))
    return request(b"\xA1".ljust(8, b"\x00"))


@FUZZ
@given(st.data())
def test_fuzz_server_never_raises_and_answers_only_valid_sdo_frames(data: st.DataObject) -> None:
    od = make_od()
    srv = SdoServer(od, NODE, timeout_s=1.0, block_size=8)
    now = 0
    for _ in range(data.draw(st.integers(1, 40))):
        now += data.draw(st.sampled_from([0, 1_000_000, 300_000_000, 1_200_000_000]))
        for m in srv.process(now):
            # time alone yields a timeout abort, or the acknowledge of a stalled sub-block
            assert m.arbitration_id == TX and m.dlc == 8
            if m.data[0] == 0x80:
                assert struct.unpack_from("<I", m.data, 4)[0] == SdoAbortCode.SDO_PROTOCOL_TIMED_OUT
            else:
                assert m.data[0] == 0xA2
        state = srv.state
        pick = data.draw(st.integers(0, 9))
        if state != "IDLE" and pick < 7:
            msg = data.draw(segment_for(state))
        elif pick < 5:
            msg = data.draw(initiates())
        else:
            msg = data.draw(st.one_of(continuations(), sdo_frames()))
        out = send(srv, msg, now)
        if msg.arbitration_id != RX or msg.dlc != 8:
            assert out == []
        check_od_consistent(od)
        deadline = srv.next_deadline_ns()
        assert (deadline is None) == (not srv.busy)


@FUZZ
@given(st.binary(min_size=7, max_size=7), st.integers(0, 31))
def test_fuzz_0x05040001_unknown_command_specifier(rest: bytes, low_bits: int) -> None:
    """ccs = 7 is no SDO request (CiA 301 7.2.4.3)."""
    srv = SdoServer(make_od(), NODE)
    assert abort_code(send(srv, request(bytes([0xE0 | low_bits]) + rest))) == 0x05040001
    assert not srv.busy


@FUZZ
@given(st.binary(min_size=7, max_size=7), st.sampled_from([0x00, 0x60]), st.integers(0, 31))
def test_fuzz_0x05040001_segment_without_transfer(rest: bytes, ccs: int, low_bits: int) -> None:
    srv = SdoServer(make_od(), NODE)
    assert abort_code(send(srv, request(bytes([ccs | (low_bits & 0x1F)]) + rest))) == 0x05040001


@FUZZ
@given(st.integers(0, 0xFFFF), st.integers(0, 255), st.binary(min_size=4, max_size=4))
def test_fuzz_0x06020000_and_0x06090011_unknown_objects(index: int, sub: int, tail: bytes) -> None:
    od = make_od()
    srv = SdoServer(od, NODE)
    out = send(srv, request(struct.pack("<BHB", 0x40, index, sub) + tail))
    if index not in od:
        assert abort_code(out) == 0x06020000
    elif sub not in od[index]:
        assert abort_code(out) == 0x06090011
    else:
        assert out[0][0] != 0x80 or abort_code(out) == 0x06010001


@FUZZ
@given(st.sampled_from([0x2000, 0x2001, 0x2007]), st.integers(1, 4), st.binary(min_size=4, max_size=4))
def test_fuzz_0x0607001x_expedited_length_of_fixed_size_types(index: int, size: int, payload: bytes) -> None:
    od = make_od()
    before = od.get(index)
    srv = SdoServer(od, NODE)
    cmd = 0x23 | (4 - size) << 2
    out = send(srv, request(struct.pack("<BHB", cmd, index, 0) + payload))
    want = od.find(index).size
    assert want is not None
    if size > want:
        assert abort_code(out) == 0x06070012
    elif size < want:
        assert abort_code(out) == 0x06070013
    if out[0][0] == 0x80:
        assert od.get(index) == before


@FUZZ
@given(st.sampled_from([0, *range(128, 256)]), st.integers(0, 255), st.sampled_from([0xA0, 0xA4]))
def test_fuzz_0x05040002_invalid_block_size(blksize: int, pst: int, cmd: int) -> None:
    srv = SdoServer(make_od(), NODE)
    out = send(srv, request(struct.pack("<BHBBB", cmd, 0x2004, 0, blksize, pst) + b"\x00\x00"))
    assert abort_code(out) == 0x05040002


@FUZZ
@given(st.integers(0, 127).filter(lambda s: s == 0 or s > 8), st.booleans(), st.binary(min_size=7, max_size=7))
def test_fuzz_0x05040003_invalid_sequence_number_in_block_download(seq: int, last: bool, rest: bytes) -> None:
    srv = SdoServer(make_od(), NODE, block_size=8)
    send(srv, request(struct.pack("<BHBI", 0xC6, 0x2004, 0, 50)))
    byte0 = seq | (0x80 if last else 0)
    out = send(srv, request(bytes([byte0]) + rest))
    if byte0 == 0x80:
        assert out == [] and not srv.busy  # that is an abort request, not a segment
    else:
        assert abort_code(out) == 0x05040003


@FUZZ
@given(st.binary(min_size=7, max_size=7), st.integers(0, 7), st.booleans())
def test_fuzz_0x05030000_toggle_in_segmented_download(rest: bytes, n: int, c: bool) -> None:
    od = make_od()
    srv = SdoServer(od, NODE)
    send(srv, request(struct.pack("<BHBI", 0x21, 0x2004, 0, 30)))
    out = send(srv, request(bytes([0x10 | n << 1 | int(c)]) + rest))  # first segment must have t = 0
    assert abort_code(out) == 0x05030000
    assert od.get(0x2004) == bytes(range(100))
