"""CoE: the CiA 301 SDO in the EtherCAT mailbox (ETG.1000.6, 5.6.2 SDO; 5.3 mailbox header), SM0/SM1."""

from __future__ import annotations

import struct

import can
import pytest

from fieldbus.cia301.abort import SdoAbortCode
from fieldbus.cia301.sdo_client import SdoClientError
from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.coe import (
    CoeServer,
    CoeService,
    Mailbox,
    MailboxError,
    MailboxType,
    coe_header,
    sdo_request,
    split_coe,
)
from fieldbus.ethercat.master import CoeEmergency

LABEL = 0x2103  # VISIBLE_STRING rw, default "axis"
GAIN = 0x2104  # UNSIGNED32 rw, high limit 1000


def pre_op(make_line, n: int = 2):  # noqa: ANN001, ANN201
    line = make_line(n)
    m = line.master
    line.run(m.assign_station_addresses())
    line.run(m.configure_mailboxes())
    line.run(m.request_state(AlState.PRE_OP))
    return line


def test_mailbox_and_coe_headers() -> None:
    """Mailbox header: length, address, channel/priority, type (3 = CoE) | counter << 4; CoE: service << 12."""
    mbx = Mailbox(MailboxType.COE, coe_header(CoeService.SDO_REQUEST, 0) + bytes(8), address=0x1001, channel=0,
                  priority=2, counter=5)
    raw = mbx.encode(128)
    assert len(raw) == 128
    length, address, chp, tc = struct.unpack_from("<HHBB", raw)
    assert (length, address, chp, tc) == (10, 0x1001, 0x80, 0x53)
    assert struct.unpack_from("<H", raw, 6)[0] == 0x2000  # SDO request
    assert Mailbox.decode(raw) == mbx
    service, number, payload = split_coe(mbx.data)
    assert (service, number, payload) == (CoeService.SDO_REQUEST, 0, bytes(8))
    with pytest.raises(ValueError, match="does not fit"):
        Mailbox(MailboxType.COE, bytes(200)).encode(128)


def test_coe_server_is_the_can_nodes_sdo_server(make_line) -> None:  # noqa: ANN001
    """One application layer: the CoE endpoint drives the CanopenDevice's own SdoServer instance."""
    line = make_line(1)
    dev, slave = line.devices[0], line.slaves[0]
    assert slave.coe.sdo is dev.sdo
    # the same request as a CAN frame on 0x601 and in a mailbox gives the same 8 answer bytes
    req = bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])  # initiate upload 0x1000:00
    dev.boot(0)
    (can_answer,) = dev.on_frame(can.Message(arbitration_id=0x601, data=req, is_extended_id=False), 0)
    slave.coe.on_mailbox(sdo_request(req, counter=1).encode(), 0)
    coe_answer = slave.coe.outbox.popleft()
    assert coe_answer.type == MailboxType.COE
    service, _, payload = split_coe(coe_answer.data)
    assert service == CoeService.SDO_RESPONSE
    assert payload == bytes(can_answer.data)


def test_expedited_upload_and_download(make_line) -> None:  # noqa: ANN001
    """CiA 301 7.2.4.3.3/.6: expedited transfers (<= 4 bytes) in one mailbox each way."""
    line = pre_op(make_line)
    m = line.master
    assert line.run(m.sdo_upload(1, 0x1018, 4)) == struct.pack("<I", 2)  # serial number = node ID 2
    line.run(m.sdo_download(1, GAIN, 0, struct.pack("<I", 250)))
    assert line.devices[1].od.get(GAIN) == 250
    assert line.devices[0].od.get(GAIN) == 10  # the other slave is untouched


def test_segmented_upload_and_download(make_line) -> None:  # noqa: ANN001
    """CiA 301 7.2.4.3.4/.7: segmented transfers, 7 bytes per mailbox, toggle bit alternating."""
    line = pre_op(make_line)
    m = line.master
    assert line.run(m.sdo_upload(0, 0x1008, 0)) == b"servonet ecat test 1"
    text = b"x axis of the gantry, left"
    line.run(m.sdo_download(0, LABEL, 0, text))
    assert line.devices[0].od.get(LABEL) == text.decode()
    line.run(m.sdo_download(0, GAIN, 0, struct.pack("<I", 7), force_segmented=True))
    assert line.devices[0].od.get(GAIN) == 7


@pytest.mark.parametrize(("index", "sub", "data", "code"), [
    (0x3000, 0, None, SdoAbortCode.OBJECT_DOES_NOT_EXIST),
    (0x1018, 9, None, SdoAbortCode.SUBINDEX_DOES_NOT_EXIST),
    (0x1000, 0, b"\x00\x00\x00\x00", SdoAbortCode.WRITE_OF_READ_ONLY),
    (GAIN, 0, struct.pack("<I", 5000), SdoAbortCode.VALUE_TOO_HIGH),
])
def test_abort_codes_come_back_through_the_mailbox(make_line, index: int, sub: int, data: bytes | None,  # noqa: ANN001
                                                   code: int) -> None:
    """CiA 301 7.2.4.3.17: the server's abort code reaches the master unchanged."""
    line = pre_op(make_line, 1)
    m = line.master
    coro = m.sdo_upload(0, index, sub) if data is None else m.sdo_download(0, index, sub, data)
    with pytest.raises(SdoClientError) as err:
        line.run(coro)
    assert err.value.code == code


def test_no_mailbox_in_init(make_line) -> None:  # noqa: ANN001
    """ETG.1000.6: mailbox communication starts in PRE-OP; in INIT the SDO times out (0x05040000)."""
    line = make_line(1)
    m = line.master
    line.run(m.assign_station_addresses())
    line.run(m.configure_mailboxes())
    with pytest.raises(SdoClientError) as err:
        line.run(m.sdo_upload(0, 0x1000, 0))
    assert err.value.code == SdoAbortCode.SDO_PROTOCOL_TIMED_OUT


def test_repeated_counter_gets_the_same_answer_without_running_twice(make_line) -> None:  # noqa: ANN001
    """ETG.1000.4 mailbox counter: a repeat (same counter) is answered again, not executed again."""
    line = make_line(1)
    coe: CoeServer = line.slaves[0].coe
    od = line.devices[0].od
    req = bytes([0x23]) + struct.pack("<HB", GAIN, 0) + struct.pack("<I", 11)
    coe.on_mailbox(sdo_request(req, counter=3).encode(), 0)
    first = coe.outbox.popleft()
    od.set(GAIN, 0, 99)
    coe.on_mailbox(sdo_request(req, counter=3).encode(), 0)
    assert coe.outbox.popleft() == first
    assert od.get(GAIN) == 99  # not written again
    coe.on_mailbox(sdo_request(req, counter=4).encode(), 0)
    coe.outbox.popleft()
    assert od.get(GAIN) == 11


def test_other_mailbox_protocols_get_an_error_reply(make_line) -> None:  # noqa: ANN001
    """ETG.1000.6 5.3: an unsupported mailbox type (FoE here) is answered with type 0, detail 0x0002;
    a CoE service the slave does not offer (TxPDO over the mailbox, 5.6.5) with detail 0x0004."""
    line = make_line(1)
    coe = line.slaves[0].coe
    coe.on_mailbox(Mailbox(MailboxType.FOE, bytes(8), counter=1).encode(), 0)
    reply = coe.outbox.popleft()
    assert reply.type == MailboxType.ERR
    assert struct.unpack("<HH", reply.data) == (0x01, MailboxError.UNSUPPORTED_PROTOCOL)
    coe.on_mailbox(Mailbox(MailboxType.COE, coe_header(CoeService.TXPDO) + bytes(8), counter=2).encode(), 0)
    assert struct.unpack("<HH", coe.outbox.popleft().data) == (0x01, MailboxError.SERVICE_NOT_SUPPORTED)


def test_device_emcy_arrives_as_a_coe_emergency(make_line) -> None:  # noqa: ANN001
    """ETG.1000.6 5.6.4: the device's EMCY (CiA 301 7.2.7) goes out as a CoE emergency; the master gets
    error code, error register and the manufacturer bytes, even while it waits for an SDO answer."""
    line = pre_op(make_line, 1)
    m = line.master
    dev, slave = line.devices[0], line.slaves[0]
    slave.forward(dev.raise_error(0x7310, 0x01, b"\x01\x02\x03", now_ns=line.clock.now_ns()))
    assert line.run(m.sdo_upload(0, GAIN, 0)) == struct.pack("<I", 10)
    (emcy,) = [e for e in m.events if isinstance(e, CoeEmergency)]
    assert (emcy.position, emcy.error_code, emcy.error_register) == (0, 0x7310, 0x01)
    assert emcy.data[:3] == b"\x01\x02\x03"
    slave.forward(dev.raise_error(0x8110, 0x11, now_ns=line.clock.now_ns()))
    line.run(m.poll_mailbox(0))
    assert [e.error_code for e in m.events if isinstance(e, CoeEmergency)] == [0x7310, 0x8110]
