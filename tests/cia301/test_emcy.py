"""CiA 301 7.2.7 Emergency; objects 0x1001, 0x1003, 0x1014, 0x1015."""

from __future__ import annotations

import pytest

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.emcy import (
    EmcyCode,
    EmcyConsumer,
    EmcyProducer,
    EmcyReceived,
    ErrorRegister,
    MalformedEmcy,
    add_emcy_objects,
)
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.od import AccessType, ObjectDictionary
from fieldbus.cia301.service import frame

NODE = 7


def make(history: int = 8, od_node: int | None = NODE) -> tuple[ObjectDictionary, EmcyProducer]:
    od = ObjectDictionary(node_id=od_node)
    add_emcy_objects(od, history=history)
    return od, EmcyProducer(od, NODE)


def history(od: ObjectDictionary) -> list[int]:
    return [od.get(0x1003, s) & 0xFFFF for s in range(1, od.get(0x1003, 0) + 1)]


def test_0x1014_default_is_0x80_plus_node_id() -> None:
    od, _ = make()
    assert od.get(0x1014) == 0x80 + NODE
    od2, _ = make(od_node=None)  # the producer gives the OD its node ID
    assert od2.get(0x1014) == 0x80 + NODE
    od2.reset_communication()
    assert od2.get(0x1014) == 0x80 + NODE


def test_emcy_producer_refuses_another_nodes_od() -> None:
    od = ObjectDictionary(node_id=2)
    add_emcy_objects(od)
    with pytest.raises(ValueError, match="node 7"):
        EmcyProducer(od, 7)


def test_7_2_7_emcy_frame_layout() -> None:
    """[code lo, code hi, error register, 5 manufacturer bytes] on 0x80 + node ID."""
    od, prod = make()
    out = prod.raise_error(EmcyCode.DC_LINK_OVER_VOLTAGE, ErrorRegister.VOLTAGE, b"\x01\x02", now_ns=0)
    assert len(out) == 1
    msg = out[0]
    assert msg.arbitration_id == 0x87 and msg.dlc == 8 and not msg.is_extended_id
    assert bytes(msg.data) == bytes([0x10, 0x32, 0x05, 0x01, 0x02, 0, 0, 0])


def test_0x1001_generic_bit_set_with_any_error() -> None:
    od, prod = make()
    assert od.get(0x1001) == 0
    prod.raise_error(EmcyCode.FOLLOWING_ERROR, ErrorRegister.DEVICE_PROFILE, now_ns=0)
    assert od.get(0x1001) == 0x21
    prod.raise_error(EmcyCode.HEARTBEAT_ERROR, ErrorRegister.COMMUNICATION, now_ns=0)
    assert od.get(0x1001) == 0x31
    assert od.find(0x1001).read_bytes() == b"\x31"
    assert od.find(0x1001).access is AccessType.RO


def test_0x1003_history_newest_first_and_capped() -> None:
    od, prod = make(history=3)
    for k, code in enumerate((0x1000, 0x2310, 0x3210, 0x4210)):
        prod.raise_error(code, now_ns=k * 1_000_000_000)
    assert od.get(0x1003, 0) == 3
    assert history(od) == [0x4210, 0x3210, 0x2310]


def test_0x1003_sub0_write_zero_clears_history() -> None:
    od, prod = make()
    prod.raise_error(0x1000, now_ns=0)
    prod.raise_error(0x6100, now_ns=0)
    od.find(0x1003, 0).write_bytes(b"\x00")
    assert od.get(0x1003, 0) == 0
    assert all(od.get(0x1003, s) == 0 for s in range(1, 9))
    assert prod.active_errors == [0x1000, 0x6100]  # the history, not the errors, is cleared


def test_0x1003_sub0_write_nonzero_refused_with_0x06090030() -> None:
    od, prod = make()
    prod.raise_error(0x1000, now_ns=0)
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x1003, 0).write_bytes(b"\x01")
    assert exc.value.code == SdoAbortCode.INVALID_VALUE == 0x06090030
    assert od.get(0x1003, 0) == 1


def test_0x1003_entries_read_only() -> None:
    od, _ = make()
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x1003, 1).write_bytes(b"\x00\x00\x00\x00")
    assert exc.value.code == SdoAbortCode.WRITE_OF_READ_ONLY


def test_7_2_7_1_error_reset_when_last_error_clears() -> None:
    od, prod = make()
    prod.raise_error(0x2310, ErrorRegister.CURRENT, now_ns=0)
    prod.raise_error(0x3210, ErrorRegister.VOLTAGE, now_ns=0)
    assert prod.clear_error(0x2310, now_ns=1_000_000_000) == []  # one remains
    assert od.get(0x1001) == ErrorRegister.GENERIC | ErrorRegister.VOLTAGE
    out = prod.clear_error(0x3210, now_ns=2_000_000_000)
    assert [bytes(m.data) for m in out] == [bytes(8)]
    assert od.get(0x1001) == 0
    assert prod.clear_error(0x3210, now_ns=3_000_000_000) == []  # not active: nothing


def test_reset_clears_all_and_sends_error_reset_once() -> None:
    od, prod = make()
    assert prod.reset(0) == []
    prod.raise_error(0x8611, now_ns=0)
    prod.raise_error(0x7300, now_ns=0)
    out = prod.reset(1_000_000_000)
    assert len(out) == 1 and bytes(out[0].data) == bytes(8)
    assert od.get(0x1001) == 0 and prod.active_errors == []
    assert history(od) == [0x7300, 0x8611]


def test_raising_an_active_error_again_sends_nothing() -> None:
    od, prod = make()
    prod.raise_error(0x8611, ErrorRegister.DEVICE_PROFILE, now_ns=0)
    assert prod.raise_error(0x8611, ErrorRegister.MANUFACTURER, now_ns=1_000_000_000) == []
    assert od.get(0x1001) == 0xA1
    assert od.get(0x1003, 0) == 1


def test_0x1015_inhibit_time_queues_frames() -> None:
    """0x1015 in 100 us: EMCY frames at least that far apart; later ones wait."""
    od, prod = make()
    od.set(0x1015, 0, 50)  # 5 ms
    assert len(prod.raise_error(0x1000, now_ns=0)) == 1
    assert prod.raise_error(0x6100, now_ns=1_000_000) == []
    assert prod.raise_error(0x5000, now_ns=2_000_000) == []
    assert prod.next_deadline_ns() == 5_000_000
    assert prod.process(4_900_000) == []
    out = prod.process(5_000_000)
    assert [bytes(m.data[:2]) for m in out] == [b"\x00\x61"]
    assert prod.next_deadline_ns() == 10_000_000
    assert [bytes(m.data[:2]) for m in prod.process(10_000_000)] == [b"\x00\x50"]
    assert prod.next_deadline_ns() is None
    assert len(prod.raise_error(0x8110, now_ns=100_000_000)) == 1


def test_0x1014_bit31_disables_emcy() -> None:
    od, prod = make()
    od.find(0x1014).write_bytes((0x80000087).to_bytes(4, "little"))
    assert prod.raise_error(0x1000, now_ns=0) == []
    assert od.get(0x1001) == 1  # the error is still recorded


def test_0x1014_identifier_change_needs_bit31_first() -> None:
    od, prod = make()
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x1014).write_bytes((0x0A0).to_bytes(4, "little"))
    assert exc.value.code == SdoAbortCode.INVALID_VALUE
    od.find(0x1014).write_bytes((0x800000A0).to_bytes(4, "little"))
    od.find(0x1014).write_bytes((0x0A0).to_bytes(4, "little"))
    assert prod.raise_error(0x1000, now_ns=0)[0].arbitration_id == 0x0A0


def test_emcy_held_back_when_stopped() -> None:
    """CiA 301 7.3.2.2: EMCY only in pre-operational and operational."""
    od = ObjectDictionary(node_id=NODE)
    add_emcy_objects(od)
    prod = EmcyProducer(od, NODE, state_source=lambda: NmtState.STOPPED)
    assert prod.raise_error(0x1000, now_ns=0) == []
    assert od.get(0x1001) == 1 and od.get(0x1003, 0) == 1


def test_raise_error_argument_errors() -> None:
    _, prod = make()
    with pytest.raises(ValueError, match="5 bytes"):
        prod.raise_error(0x1000, manufacturer=b"123456", now_ns=0)
    with pytest.raises(ValueError, match="error reset"):
        prod.raise_error(0x0000, now_ns=0)
    assert prod.active_errors == []


def test_emcy_codes() -> None:
    """CiA 301 table 21 and CiA 402 codes; 0xFF00.. manufacturer-specific."""
    assert EmcyCode.UNEXPECTED_SYNC_LENGTH == 0x8240
    assert EmcyCode.HEARTBEAT_ERROR == 0x8130
    assert EmcyCode.RPDO_TIMEOUT == 0x8250
    assert EmcyCode.FOLLOWING_ERROR == 0x8611
    assert EmcyCode.CONTINUOUS_OVER_CURRENT == 0x2310
    assert EmcyCode.LIMIT_SWITCH_ACTIVE >= 0xFF00


def test_emcy_consumer_decodes_8_byte_frames() -> None:
    cons = EmcyConsumer()
    _, prod = make()
    msg = prod.raise_error(0x8611, ErrorRegister.DEVICE_PROFILE, b"\xaa\xbb\xcc\xdd\xee", now_ns=0)[0]
    cons.on_frame(msg, 0)
    cons.on_frame(prod.reset(1_000_000_000)[0], 1_000_000_000)
    ev = cons.drain_events()
    assert ev[0] == EmcyReceived(NODE, 0x8611, 0x21, b"\xaa\xbb\xcc\xdd\xee")
    assert not ev[0].is_reset and ev[1].is_reset


def test_emcy_consumer_short_frame_is_malformed() -> None:
    cons = EmcyConsumer()
    cons.on_frame(frame(0x085, b"\x10\x32\x04"), 0)
    assert cons.drain_events() == [MalformedEmcy(5, b"\x10\x32\x04")]


@pytest.mark.parametrize("cob", [0x080, 0x100, 0x07F, 0x181])
def test_emcy_consumer_ignores_other_identifiers(cob: int) -> None:
    """0x080 is SYNC; EMCY of the pre-defined set is 0x081..0x0FF."""
    cons = EmcyConsumer()
    cons.on_frame(frame(cob, bytes(8)), 0)
    assert cons.drain_events() == []
