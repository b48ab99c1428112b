"""CoE SDO beyond the CAN frame (ETG.1000.6 5.6.2) and the SDO information service (5.6.3).

Requests are built here byte by byte from the specification's layouts and handed to the slave's CoE
endpoint as mailboxes (the framing of SM0/SM1 is tested in test_coe.py); the pysoem test runs the
same services from SOEM.
"""

from __future__ import annotations

import struct

import pytest

from fieldbus.cia301.abort import SdoAbortCode
from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.coe import (
    CoeServer,
    CoeService,
    Mailbox,
    MailboxType,
    coe_header,
    sdo_request,
    split_coe,
)

LABEL = 0x2103  # VISIBLE_STRING rw, default "axis"
GAIN = 0x2104  # UNSIGNED32 rw, high limit 1000
MBX = 128


def ask(coe: CoeServer, payload: bytes, *, size: int = MBX, counter: int = 0) -> bytes:
    coe.on_mailbox(sdo_request(payload, counter=counter).encode(size), 0, reply_bytes=size)
    reply = coe.outbox.popleft()
    service, _, data = split_coe(reply.data)
    assert service in (CoeService.SDO_RESPONSE, CoeService.SDO_REQUEST)
    return bytes(data)


def abort_code(answer: bytes) -> int:
    assert answer[0] == 0x80, answer.hex()
    return struct.unpack_from("<I", answer, 4)[0]


def upload(index: int, sub: int = 0, *, ca: bool = False) -> bytes:
    return struct.pack("<BHB", 0x40 | (0x10 if ca else 0), index, sub) + bytes(4)


def test_normal_upload_carries_the_data_in_the_initiate_response(make_line) -> None:  # noqa: ANN001
    """> 4 bytes and room in the mailbox: 0x41 (size indicated, not expedited), the size, the data."""
    coe = make_line(1).slaves[0].coe
    answer = ask(coe, upload(0x1008))
    assert answer[0] == 0x41 and struct.unpack_from("<HB", answer, 1) == (0x1008, 0)
    size = struct.unpack_from("<I", answer, 4)[0]
    assert answer[8:8 + size] == b"servonet ecat test 1"


def test_segmented_upload_in_mailbox_sized_segments(make_line) -> None:  # noqa: ANN001
    """A 30-byte mailbox holds 14 bytes after the initiate header and 21 in a segment: 20 bytes come as
    14 + 6, the last segment padded to 7 with n = 1 unused (bits 1..3), c set, toggle 0."""
    coe = make_line(1).slaves[0].coe
    first = ask(coe, upload(0x1008), size=30)
    size = struct.unpack_from("<I", first, 4)[0]
    data = first[8:]
    assert (first[0], size, len(data)) == (0x41, 20, 14)
    seg = ask(coe, bytes([0x60]) + bytes(7), size=30)
    assert seg[0] == 0x00 | (1 << 1) | 0x01
    data += seg[1:8 - 1]
    assert data == b"servonet ecat test 1"
    # a segment request with no transfer open is a protocol error
    assert abort_code(ask(coe, bytes([0x70]) + bytes(7), size=30)) == SdoAbortCode.COMMAND_SPECIFIER_INVALID


def test_toggle_bit_must_alternate(make_line) -> None:  # noqa: ANN001
    coe = make_line(1).slaves[0].coe
    ask(coe, upload(0x1008), size=20)
    assert ask(coe, bytes([0x60]) + bytes(7), size=20)[0] & 0x01 == 0
    assert abort_code(ask(coe, bytes([0x60]) + bytes(7), size=20)) == SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED


def test_complete_access_reads_subindex_zero_as_16_bits(make_line) -> None:  # noqa: ANN001
    """CA upload of 0x1C12 (ETG.1000.6 5.6.2.2): sub 0 as UNSIGNED8 + padding, then sub 1..n (n = sub 0);
    0x1A00: count, then the mapping entries; SOEM reads the PDO assignment and mapping this way."""
    line = make_line(1)
    coe, od = line.slaves[0].coe, line.devices[0].od
    answer = ask(coe, upload(0x1C12, ca=True))
    assert answer[0] == 0x41 | 0x10
    size = struct.unpack_from("<I", answer, 4)[0]
    assert answer[8:8 + size] == bytes([1, 0]) + struct.pack("<H", 0x1600)
    answer = ask(coe, upload(0x1A00, ca=True))
    n = od.get(0x1A00, 0)
    assert answer[8:8 + 2 + 4 * n] == bytes([n, 0]) + b"".join(struct.pack("<I", od.get(0x1A00, k))
                                                              for k in range(1, n + 1))
    assert abort_code(ask(coe, upload(GAIN, ca=True))) == SdoAbortCode.UNSUPPORTED_ACCESS  # a VAR


def test_normal_and_segmented_download(make_line) -> None:  # noqa: ANN001
    """Download with the data in the initiate request (SOEM's way), and one that continues in segments
    longer than a CAN frame's 7 bytes; the OD's checks still answer (0x06090031 over the limit)."""
    line = make_line(1)
    coe, od = line.slaves[0].coe, line.devices[0].od
    text = b"left carriage of the gantry beam"
    answer = ask(coe, struct.pack("<BHBI", 0x21, LABEL, 0, len(text)) + text)
    assert answer[0] == 0x60 and od.get(LABEL) == text.decode()
    text2 = b"a label longer than what one 24-byte mailbox carries"
    first = 24 - 6 - 2 - 8
    ask(coe, struct.pack("<BHBI", 0x21, LABEL, 0, len(text2)) + text2[:first], size=24)
    pos, toggle = first, 0
    while pos < len(text2):
        chunk = text2[pos:pos + 24 - 6 - 2 - 1]
        last = pos + len(chunk) >= len(text2)
        reply = ask(coe, bytes([toggle << 4 | int(last)]) + chunk, size=24)
        assert reply[0] == 0x20 | toggle << 4
        pos += len(chunk)
        toggle ^= 1
    assert od.get(LABEL) == text2.decode()
    assert abort_code(ask(coe, struct.pack("<BHBI", 0x23, GAIN, 0, 5000))) == SdoAbortCode.VALUE_TOO_HIGH


def test_remapping_by_complete_access_in_preop_only(make_line) -> None:  # noqa: ANN001
    """ETG.1000.6 5.6.7.4: the master writes 0x1A00 whole (count 0 first, the entries, the count) in
    PRE-OP; the next SAFE-OP compiles the new image. In SAFE-OP the write is refused, 0x08000022."""
    line = make_line(1)
    m, slave, od = line.master, line.slaves[0], line.devices[0].od
    line.run(m.assign_station_addresses())
    line.run(m.configure_mailboxes())
    line.run(m.request_state(AlState.PRE_OP))
    # the test device is a CANopen one: its TPDO's COB-ID is made invalid, as a CANopen node behind
    # an ESC has it (fieldbus.ethercat.slave.assign_valid_pdos), so CiA 301 lets its mapping change
    od.find(0x1800, 1).set(int(od.get(0x1800, 1)) | 0x80000000)
    new = struct.pack("<BxI", 1, 0x2102 << 16 | 16)  # only the status word (UNSIGNED16)
    answer = ask(slave.coe, struct.pack("<BHBI", 0x21 | 0x10, 0x1A00, 0, len(new)) + new)
    assert answer[0] == 0x60, answer.hex()
    assert [od.get(0x1A00, k) for k in range(2)] == [1, 0x2102 << 16 | 16]
    line.run(m.configure_process_data())
    line.run(m.request_state(AlState.SAFE_OP))
    assert slave.input_bytes == 2
    answer = ask(slave.coe, struct.pack("<BHBI", 0x21 | 0x10, 0x1A00, 0, len(new)) + new)
    assert abort_code(answer) == SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE
    assert abort_code(ask(slave.coe, struct.pack("<BHBI", 0x2F, 0x1C13, 0, 0))) == \
        SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE


_counter = [0]


def info(coe: CoeServer, body: bytes, *, size: int = MBX) -> list[bytes]:
    # a new mailbox counter each time: a repeated one is a retry, answered with the last responses
    _counter[0] = _counter[0] % 7 + 1
    coe.on_mailbox(Mailbox(MailboxType.COE, coe_header(CoeService.SDO_INFORMATION) + body,
                           counter=_counter[0]).encode(size), 0, reply_bytes=size)
    out = []
    while coe.outbox:
        service, _, data = split_coe(coe.outbox.popleft().data)
        assert service == CoeService.SDO_INFORMATION
        out.append(bytes(data))
    return out


def test_sdo_information_od_list_in_fragments(make_line) -> None:  # noqa: ANN001
    """Get OD list (opcode 1, list type 1 = all): the indices in fragments, opcode 2 with bit 7 while
    more follow and fragments-left counting down; the list type only in the first."""
    line = make_line(1)
    coe, od = line.slaves[0].coe, line.devices[0].od
    frags = info(coe, struct.pack("<BBHH", 0x01, 0, 0, 1), size=32)
    assert len(frags) > 1
    indices: list[int] = []
    for k, f in enumerate(frags):
        opcode, _, left = struct.unpack_from("<BBH", f)
        assert opcode == (0x82 if k + 1 < len(frags) else 0x02) and left == len(frags) - 1 - k
        body = f[4:] if k else f[6:]
        if not k:
            assert struct.unpack_from("<H", f, 4)[0] == 1
        indices += struct.unpack(f"<{len(body) // 2}H", body)
    assert indices == sorted(e.index for e in od)


@pytest.mark.parametrize(("index", "sub"), [(0x1018, 2), (GAIN, 0)])
def test_sdo_information_descriptions(make_line, index: int, sub: int) -> None:  # noqa: ANN001
    """Object description (3 -> 4: data type, max sub-index, object code, name) and entry description
    (5 -> 6: data type, bit length, object access, with default/min/max when asked, name)."""
    line = make_line(1)
    coe, od = line.slaves[0].coe, line.devices[0].od
    (obj,) = info(coe, struct.pack("<BBHH", 0x03, 0, 0, index))
    entry = od[index]
    _op, _, _, idx, dtype, max_sub, code = struct.unpack_from("<BBHHHBB", obj)
    assert (idx, max_sub, code) == (index, max(entry.subs), int(entry.object_type))
    assert obj[10:].decode() == entry.name
    (desc,) = info(coe, struct.pack("<BBHHBB", 0x05, 0, 0, index, sub, 0x10 | 0x40))
    var = od.find(index, sub)
    _op, _, _, idx, s, value_info, dtype, bits, access = struct.unpack_from("<BBHHBBHHH", desc)
    assert (idx, s, value_info, dtype, bits) == (index, sub, 0x50, int(var.data_type), var.bit_length)
    assert access & 0x07 == 0x07  # readable in PRE-OP, SAFE-OP, OP
    assert bool(access & 0x38) == var.access.writable
    default = desc[14:18]  # after the 4-byte info header and 10 bytes of description
    assert struct.unpack("<I", default)[0] == var.default
    top = struct.unpack("<I", desc[18:22])[0]
    assert top == (var.high_limit if var.high_limit is not None else 0xFFFFFFFF)
    assert desc[22:].decode() == var.name
    (err,) = info(coe, struct.pack("<BBHH", 0x03, 0, 0, 0x3000))
    assert err[0] == 0x07 and struct.unpack_from("<I", err, 4)[0] == SdoAbortCode.OBJECT_DOES_NOT_EXIST


def test_mailbox_repeat_request_puts_the_last_answer_back(make_line) -> None:  # noqa: ANN001
    """ETG.1000.4 mailbox "repeat": a master that lost the slave's answer (its read of SM1 failed)
    toggles SM1's repeat request (0x080E bit 1); the slave puts the last answer back into SM1 and
    acknowledges with the same toggle in 0x080F bit 1."""
    from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame

    line = make_line(1)
    m = line.master
    line.run(m.assign_station_addresses())
    line.run(m.configure_mailboxes())
    line.run(m.request_state(AlState.PRE_OP))
    station = m.slaves[0].station

    def one(dg: Datagram) -> Datagram:
        back = line.bus.transfer(EthercatFrame([dg]))
        assert back is not None
        return back.datagrams[0]

    answer = line.run(m.mailbox_exchange(0, sdo_request(upload(0x1018, 2), counter=1)))
    assert answer is not None
    assert not one(Datagram.physical(Command.FPRD, station, 0x080D, 1)).data[0] & 0x08  # SM1 empty
    assert one(Datagram.physical(Command.FPWR, station, 0x080E, bytes([0x01 | 0x02]))).wkc == 1
    assert one(Datagram.physical(Command.FPRD, station, 0x080F, 1)).data[0] & 0x02  # acknowledged
    again = line.run(m.mailbox_read(0))
    assert again == answer
