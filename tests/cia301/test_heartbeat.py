"""CiA 301 7.2.8.3.2.2 heartbeat protocol; objects 0x1016 and 0x1017."""

from __future__ import annotations

import pytest

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.heartbeat import (
    HeartbeatBootup,
    HeartbeatConsumer,
    HeartbeatProducer,
    HeartbeatResumed,
    HeartbeatStateChanged,
    HeartbeatTimeout,
    add_heartbeat_objects,
    consumer_entry,
    split_consumer_entry,
)
from fieldbus.cia301.nmt import NmtState
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType
from fieldbus.cia301.service import AT_ONCE_NS, frame
from fieldbus.clock import SimClock

NODE = 3


def make_od(entries: int = 4) -> ObjectDictionary:
    od = ObjectDictionary(node_id=NODE)
    add_heartbeat_objects(od, consumer_entries=entries)
    return od


def run(service, t_end_ns: int) -> list[tuple[int, bytes]]:
    """Call process at every deadline up to t_end_ns; (time, data) of what was sent."""
    sent = []
    while (t := service.next_deadline_ns()) is not None and t <= t_end_ns:
        sent += [(t, bytes(m.data)) for m in service.process(t)]
    return sent


def test_0x1016_0x1017_objects() -> None:
    od = make_od(entries=3)
    hb = od.find(0x1017)
    assert hb.data_type is DataType.UNSIGNED16 and hb.access is AccessType.RW and hb.get() == 0
    cons = od[0x1016]
    assert cons.object_type is ObjectType.ARRAY
    assert od.get(0x1016, 0) == 3 and od.find(0x1016, 0).access is AccessType.RO
    assert all(od.find(0x1016, s).data_type is DataType.UNSIGNED32 for s in (1, 2, 3))
    assert 4 not in cons


def test_0x1016_entry_layout() -> None:
    """Bits 16..23 node ID, bits 0..15 time in ms."""
    assert consumer_entry(0x12, 500) == 0x001201F4
    assert split_consumer_entry(0x001201F4) == (0x12, 500)


def test_0x1017_producer_period_from_od() -> None:
    od = make_od()
    od.set(0x1017, 0, 100)
    prod = HeartbeatProducer(od, NODE, lambda: NmtState.OPERATIONAL)
    prod.start(0)
    assert prod.next_deadline_ns() == 100_000_000
    sent = run(prod, 350_000_000)
    assert [t for t, _ in sent] == [100_000_000, 200_000_000, 300_000_000]
    assert all(d == b"\x05" for _, d in sent)
    msg = prod.process(400_000_000)[0]
    assert msg.arbitration_id == 0x700 + NODE and msg.dlc == 1


def test_0x1017_zero_disables_producer() -> None:
    od = make_od()
    prod = HeartbeatProducer(od, NODE, lambda: NmtState.PRE_OPERATIONAL)
    prod.start(0)
    assert prod.next_deadline_ns() is None
    assert prod.process(10_000_000_000) == []


def test_0x1017_write_restarts_period_at_once() -> None:
    """An SDO write to 0x1017 takes effect at the next call, not at the old deadline."""
    od = make_od()
    od.set(0x1017, 0, 1000)
    prod = HeartbeatProducer(od, NODE, lambda: NmtState.PRE_OPERATIONAL)
    prod.start(0)
    assert prod.process(250_000_000) == []
    od.find(0x1017).write_bytes((50).to_bytes(2, "little"))  # as the SDO server does
    assert prod.next_deadline_ns() == AT_ONCE_NS  # "call me now"
    assert prod.process(250_000_000) == []
    assert prod.next_deadline_ns() == 300_000_000
    assert bytes(prod.process(300_000_000)[0].data) == b"\x7f"
    od.find(0x1017).write_bytes(b"\x00\x00")
    prod.process(310_000_000)
    assert prod.next_deadline_ns() is None


def test_0x1017_od_reset_is_taken_up() -> None:
    """An NMT reset restores 0x1017 without hooks; the producer still follows it."""
    od = make_od()
    od.set(0x1017, 0, 100)
    prod = HeartbeatProducer(od, NODE, lambda: NmtState.PRE_OPERATIONAL)
    prod.start(0)
    od.reset_communication()
    assert prod.process(50_000_000) == []
    assert prod.next_deadline_ns() is None


def test_heartbeat_grid_does_not_drift_and_skips_missed() -> None:
    od = make_od()
    od.set(0x1017, 0, 10)
    prod = HeartbeatProducer(od, NODE, lambda: NmtState.OPERATIONAL)
    prod.process(1_000_000_000)  # first call starts the period
    assert len(prod.process(1_035_000_000)) == 1  # late: one heartbeat, not a burst
    assert prod.next_deadline_ns() == 1_040_000_000


def test_7_3_2_2_no_heartbeat_while_initialising() -> None:
    od = make_od()
    od.set(0x1017, 0, 10)
    state = [NmtState.INITIALISING]
    prod = HeartbeatProducer(od, NODE, lambda: state[0])
    prod.start(0)
    assert prod.process(10_000_000) == []
    state[0] = NmtState.STOPPED
    assert bytes(prod.process(20_000_000)[0].data) == b"\x04"


def test_heartbeat_producer_on_simclock_host() -> None:
    """Hosted on a SimClock, heartbeats land exactly on start + k * period."""
    from fieldbus.host import NodeHost

    class Loop:
        def __init__(self) -> None:
            self.sent: list[tuple[int, bytes]] = []

        def send(self, msg) -> None:
            self.sent.append((clock.now_ns(), bytes(msg.data)))

        def add_receiver(self, cb) -> None:
            pass

    clock = SimClock()
    od = make_od()
    od.set(0x1017, 0, 7)
    bus = Loop()
    host = NodeHost(HeartbeatProducer(od, NODE, lambda: NmtState.OPERATIONAL), clock, bus)
    host.start()
    clock.advance_to(7.0)
    assert len(bus.sent) == 1000
    assert bus.sent[-1][0] == 7_000_000_000


def consumer(node: int = 9, time_ms: int = 150) -> tuple[ObjectDictionary, HeartbeatConsumer]:
    od = make_od()
    od.set(0x1016, 1, consumer_entry(node, time_ms))
    return od, HeartbeatConsumer(od)


def hb(node: int, state: int) -> object:
    return frame(0x700 + node, bytes((state,)))


def test_0x1016_monitoring_starts_with_first_heartbeat() -> None:
    """CiA 301 7.2.8.3.2.2: no timeout before the first heartbeat is received."""
    _, cons = consumer()
    assert cons.monitored() == [9]
    assert cons.next_deadline_ns() is None
    cons.process(100_000_000_000)
    assert cons.drain_events() == []
    cons.on_frame(hb(9, 5), 100_000_000_000)
    assert cons.drain_events() == [HeartbeatStateChanged(9, NmtState.OPERATIONAL)]
    assert cons.state_of(9) is NmtState.OPERATIONAL
    assert cons.next_deadline_ns() == 100_150_000_000


def test_0x1016_timeout_reported_once_then_resumed() -> None:
    _, cons = consumer()
    cons.on_frame(hb(9, 5), 0)
    cons.drain_events()
    cons.on_frame(hb(9, 5), 100_000_000)
    cons.process(249_000_000)
    assert cons.drain_events() == []
    cons.process(250_000_000)
    assert cons.drain_events() == [HeartbeatTimeout(9)]
    assert cons.is_timed_out(9)
    assert cons.next_deadline_ns() is None
    cons.process(5_000_000_000)
    assert cons.drain_events() == []  # not repeated
    cons.on_frame(hb(9, 4), 6_000_000_000)
    assert cons.drain_events() == [HeartbeatResumed(9), HeartbeatStateChanged(9, NmtState.STOPPED)]
    cons.process(6_150_000_000)
    assert cons.drain_events() == [HeartbeatTimeout(9)]


def test_0x1016_boot_up_of_watched_node_is_a_heartbeat_event() -> None:
    _, cons = consumer()
    cons.on_frame(hb(9, 5), 0)
    cons.drain_events()
    cons.on_frame(hb(9, 0), 100_000_000)
    assert cons.drain_events() == [HeartbeatBootup(9), HeartbeatStateChanged(9, NmtState.PRE_OPERATIONAL)]
    assert cons.next_deadline_ns() == 250_000_000


def test_0x1016_unconfigured_and_malformed_frames_are_ignored() -> None:
    _, cons = consumer()
    for msg in (hb(8, 5), frame(0x709, b"\x05\x00"), frame(0x709, b""), hb(9, 3),
                frame(0x709, b"\x05", remote=True)):
        cons.on_frame(msg, 0)
    assert cons.drain_events() == []
    assert cons.next_deadline_ns() is None


def test_0x1016_sdo_write_takes_effect() -> None:
    od, cons = consumer()
    cons.on_frame(hb(9, 5), 0)
    od.find(0x1016, 2).write_bytes(consumer_entry(10, 20).to_bytes(4, "little"))
    assert cons.monitored() == [9, 10]
    cons.on_frame(hb(10, 127), 0)
    assert cons.next_deadline_ns() == 20_000_000
    # a longer time for node 9 moves its running deadline
    od.find(0x1016, 1).write_bytes(consumer_entry(9, 300).to_bytes(4, "little"))
    od.find(0x1016, 2).write_bytes(b"\x00\x00\x00\x00")
    assert cons.monitored() == [9]
    assert cons.next_deadline_ns() == 300_000_000


def test_0x1016_same_node_twice_is_refused_with_0x06040043() -> None:
    """CiA 301 7.5.2.31: a node ID configured twice with non-zero times."""
    od, _ = consumer(node=9, time_ms=150)
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x1016, 2).write_bytes(consumer_entry(9, 200).to_bytes(4, "little"))
    assert exc.value.code == SdoAbortCode.GENERAL_PARAMETER_INCOMPATIBILITY == 0x06040043
    assert od.get(0x1016, 2) == 0
    # time 0 means "unused", so the same node may stand there
    od.find(0x1016, 2).write_bytes(consumer_entry(9, 0).to_bytes(4, "little"))
    # rewriting the entry that holds the node is fine
    od.find(0x1016, 1).write_bytes(consumer_entry(9, 400).to_bytes(4, "little"))
    assert od.get(0x1016, 1) == consumer_entry(9, 400)


def test_0x1016_next_deadline_is_the_earliest_running_monitor_through_any_sequence() -> None:
    """The consumer keeps its earliest deadline between changes (asked after every frame): through
    heartbeats of three watched nodes (one unwatched), timeouts, resumptions and 0x1016 rewritten
    (a time changed, a node dropped and added), it is at every step the plain minimum over the
    monitors that run (CiA 301 7.2.8.3.2.2: last heartbeat + consumer time, none once timed out)."""
    import random

    od = make_od()
    for sub, (node, ms) in enumerate(((9, 150), (10, 40), (11, 90)), start=1):
        od.set(0x1016, sub, consumer_entry(node, ms))
    cons = HeartbeatConsumer(od)
    rng = random.Random(5)
    now = 0
    checked = 0
    for _ in range(3000):
        now += rng.randint(0, 30_000_000)
        r = rng.random()
        if r < 0.45:
            cons.on_frame(hb(rng.choice((9, 10, 11, 12)), rng.choice((0, 4, 5, 127))), now)
        elif r < 0.9:
            cons.process(now)
        elif r < 0.95:
            try:
                od.find(0x1016, rng.randint(1, 3)).write_bytes(
                    consumer_entry(rng.choice((9, 10, 11, 13)), rng.choice((0, 60, 200))).to_bytes(4, "little"))
            except SdoAbortError:
                pass  # a node already watched in another entry (0x06040043): nothing changes
        cons.drain_events()
        cons._sync_config()
        plain = [m.deadline_ns for m in cons._monitors.values() if m.deadline_ns is not None and not m.timed_out]
        assert cons.next_deadline_ns() == (min(plain) if plain else None)
        checked += bool(plain)
    assert checked > 1000
