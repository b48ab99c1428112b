"""CiA 301 7.2.5 SYNC; objects 0x1005, 0x1006 and 0x1019 (7.5.2.5, 7.5.2.6, 7.5.2.21)."""

from __future__ import annotations

import can
import pytest

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.od import ObjectDictionary
from fieldbus.cia301.service import AT_ONCE_NS, frame
from fieldbus.cia301.sync import (
    SyncConsumer,
    SyncLengthError,
    SyncLost,
    SyncProducer,
    SyncReceived,
    SyncSent,
    add_sync_objects,
)
from fieldbus.clock import SimClock


def make_od() -> ObjectDictionary:
    od = ObjectDictionary(node_id=1)
    add_sync_objects(od)
    return od


def producing_od(period_us: int = 1000, overflow: int = 0) -> ObjectDictionary:
    od = make_od()
    od.set(0x1019, 0, overflow)
    od.set(0x1006, 0, period_us)
    od.set(0x1005, 0, 0x80 | 1 << 30)
    return od


def u32(v: int) -> bytes:
    return v.to_bytes(4, "little")


def test_sync_objects_defaults() -> None:
    od = make_od()
    assert od.get(0x1005) == 0x80 and od.get(0x1006) == 0 and od.get(0x1019) == 0


@pytest.mark.parametrize("value", [1, 241, 255])
def test_0x1019_invalid_overflow_refused_with_0x06090030(value: int) -> None:
    od = make_od()
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x1019).write_bytes(bytes((value,)))
    assert exc.value.code == SdoAbortCode.INVALID_VALUE == 0x06090030


@pytest.mark.parametrize("value", [0, 2, 16, 240])
def test_0x1019_valid_overflow_accepted_while_0x1006_is_zero(value: int) -> None:
    od = make_od()
    od.find(0x1019).write_bytes(bytes((value,)))
    assert od.get(0x1019) == value


def test_0x1019_change_while_0x1006_nonzero_refused_with_0x08000022() -> None:
    """CiA 301 7.5.2.21."""
    od = make_od()
    od.find(0x1006).write_bytes(u32(1000))
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x1019).write_bytes(b"\x05")
    assert exc.value.code == SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE == 0x08000022
    assert od.get(0x1019) == 0


def test_0x1005_identifier_fixed_while_producing() -> None:
    od = producing_od()
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x1005).write_bytes(u32(0x81 | 1 << 30))
    assert exc.value.code == SdoAbortCode.INVALID_VALUE
    od.find(0x1005).write_bytes(u32(0x80))  # stop producing first
    od.find(0x1005).write_bytes(u32(0x81 | 1 << 30))
    assert od.get(0x1005) == 0x81 | 1 << 30


def test_0x1006_producer_period_from_od() -> None:
    od = producing_od(period_us=2500)
    prod = SyncProducer(od, report_sent=True)
    prod.start(0)
    assert prod.next_deadline_ns() == 2_500_000
    out = prod.process(2_500_000)
    assert len(out) == 1 and out[0].arbitration_id == 0x80 and out[0].dlc == 0
    assert prod.drain_events() == [SyncSent(None, 2_500_000)]
    assert prod.process(4_000_000) == []


def test_sync_sent_events_are_opt_in() -> None:
    prod = SyncProducer(period_s=0.001)
    prod.process(0)
    assert len(prod.process(1_000_000)) == 1
    assert prod.drain_events() == []


def test_0x1005_bit30_clear_means_not_producing() -> None:
    od = producing_od()
    od.set(0x1005, 0, 0x80)
    prod = SyncProducer(od)
    prod.start(0)
    assert prod.next_deadline_ns() is None
    assert prod.process(1_000_000_000) == []


def test_1000th_sync_time_is_exact() -> None:
    """Schedule start + k * period in integer ns: the 1000th SYNC is at exactly start + 1000 T."""
    od = producing_od(period_us=1000)
    prod = SyncProducer(od)
    start_ns = 123_456_789
    prod.start(start_ns)
    times: list[int] = []
    while len(times) < 1000:
        t = prod.next_deadline_ns()
        assert t is not None
        times += [t] * len(prod.process(t))
    assert times[-1] == start_ns + 1000 * 1_000_000


def test_sync_producer_on_simclock_host_no_drift() -> None:
    from fieldbus.host import NodeHost

    sent: list[int] = []

    class Bus:
        def send(self, msg: can.Message) -> None:
            sent.append(clock.now_ns())

        def add_receiver(self, cb) -> None:
            pass

    clock = SimClock(start_s=0.5)
    prod = SyncProducer(period_s=0.001)
    NodeHost(prod, clock, Bus()).start()
    clock.advance_to(1.5)
    assert len(sent) == 1000
    assert sent[999] == 1_500_000_000
    assert all(b - a == 1_000_000 for a, b in zip(sent, sent[1:], strict=False))


def test_0x1019_counter_runs_1_to_overflow() -> None:
    prod = SyncProducer(producing_od(period_us=100, overflow=3))
    prod.start(0)
    data = []
    for k in range(1, 8):
        data += [bytes(m.data) for m in prod.process(k * 100_000)]
    assert data == [b"\x01", b"\x02", b"\x03", b"\x01", b"\x02", b"\x03", b"\x01"]


def test_late_process_sends_one_sync_and_keeps_the_grid() -> None:
    prod = SyncProducer(producing_od(period_us=1000))
    prod.start(0)
    assert len(prod.process(3_500_000)) == 1
    assert prod.next_deadline_ns() == 4_000_000


def test_0x1006_write_restarts_the_cycle_at_the_next_call() -> None:
    od = producing_od(period_us=1000)
    prod = SyncProducer(od)
    prod.start(0)
    prod.process(1_000_000)
    od.find(0x1006).write_bytes(u32(400))
    assert prod.next_deadline_ns() == AT_ONCE_NS  # the restart is due at the next call
    assert prod.process(1_200_000) == []  # the restart
    assert prod.next_deadline_ns() == 1_600_000
    od.find(0x1006).write_bytes(u32(0))
    prod.process(1_300_000)
    assert prod.next_deadline_ns() is None


def test_sync_producer_holds_back_when_stopped() -> None:
    """CiA 301 7.3.2.2: SYNC only in pre-operational and operational."""
    state = [NmtState.STOPPED]
    prod = SyncProducer(producing_od(period_us=1000), state_source=lambda: state[0])
    prod.start(0)
    assert prod.process(1_000_000) == []
    state[0] = NmtState.OPERATIONAL
    assert len(prod.process(2_000_000)) == 1


def test_master_sync_producer_without_od() -> None:
    prod = SyncProducer(period_s=0.002, overflow=10)
    prod.process(0)
    assert bytes(prod.process(2_000_000)[0].data) == b"\x01"
    with pytest.raises(ValueError, match="period_s"):
        SyncProducer()
    with pytest.raises(ValueError, match="overflow"):
        SyncProducer(period_s=0.001, overflow=1)
    with pytest.raises(ValueError):
        SyncProducer(make_od(), period_s=0.001)


def test_sync_consumer_receives_on_0x1005_id() -> None:
    od = make_od()
    cons = SyncConsumer(od)
    cons.on_frame(frame(0x80), 1_000_000_000)
    cons.on_frame(frame(0x81), 1_100_000_000)  # an EMCY, not SYNC
    assert cons.drain_events() == [SyncReceived(None, 1_000_000_000)]
    od.set(0x1005, 0, 0x90)
    cons.on_frame(frame(0x90), 2_000_000_000)
    cons.on_frame(frame(0x80), 2_100_000_000)
    assert cons.drain_events() == [SyncReceived(None, 2_000_000_000)]


def test_sync_consumer_counter() -> None:
    od = make_od()
    od.set(0x1019, 0, 5)
    cons = SyncConsumer(od)
    cons.on_frame(frame(0x80, b"\x04"), 0)
    assert cons.drain_events() == [SyncReceived(4, 0)]


@pytest.mark.parametrize(("overflow", "data", "expected"), [(0, b"\x01", 0), (5, b"", 1), (5, b"\x01\x02", 1)])
def test_sync_length_mismatch_with_0x1019_is_reported(overflow: int, data: bytes, expected: int) -> None:
    """CiA 301 7.2.5.3.2 / table 21: the device answers with EMCY 0x8240."""
    od = make_od()
    od.set(0x1019, 0, overflow)
    cons = SyncConsumer(od)
    cons.on_frame(frame(0x80, data), 3_000_000_000)
    assert cons.drain_events() == [SyncLengthError(expected, len(data), 3_000_000_000)]


def test_sync_loss_detection() -> None:
    od = make_od()
    od.set(0x1006, 0, 1000)
    cons = SyncConsumer(od, loss_periods=3)
    assert cons.next_deadline_ns() is None  # watching starts with the first SYNC
    cons.on_frame(frame(0x80), 10_000_000)
    assert cons.next_deadline_ns() == 13_000_000
    cons.process(12_900_000)
    cons.drain_events()
    cons.process(13_000_000)
    assert cons.drain_events() == [SyncLost(13_000_000)]
    cons.process(100_000_000)
    assert cons.drain_events() == []  # once
    cons.on_frame(frame(0x80), 200_000_000)
    assert cons.next_deadline_ns() == 203_000_000


def test_sync_loss_off_by_default() -> None:
    od = make_od()
    od.set(0x1006, 0, 1000)
    cons = SyncConsumer(od)
    cons.on_frame(frame(0x80), 0)
    assert cons.next_deadline_ns() is None
    cons.process(10_000_000_000)
    assert cons.drain_events() == [SyncReceived(None, 0)]


def test_sync_consumer_ignores_sync_when_stopped() -> None:
    cons = SyncConsumer(make_od(), state_source=lambda: NmtState.STOPPED)
    cons.on_frame(frame(0x80), 0)
    assert cons.drain_events() == []


def test_producer_and_consumer_together() -> None:
    od_p = producing_od(period_us=500, overflow=4)
    od_c = make_od()
    od_c.set(0x1019, 0, 4)
    prod, cons = SyncProducer(od_p), SyncConsumer(od_c)
    prod.start(0)
    for k in range(1, 6):
        for m in prod.process(k * 500_000):
            cons.on_frame(m, k * 500_000)
    assert [e.counter for e in cons.drain_events()] == [1, 2, 3, 4, 1]
