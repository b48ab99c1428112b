"""Fault injection on the simulated CAN bus: determinism, each fault's realistic effect, and
"nothing is silently lost" (every frame sent is delivered or marked in the monitor stream)."""

from __future__ import annotations

import can
import pytest

from fieldbus.can.bits import frame_bits
from fieldbus.can.confinement import ErrorKind
from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock
from fieldbus.faults.link import FaultInjector
from fieldbus.faults.rules import FaultAction, FaultRule, IdFilter

US = 1e-6


class _Bench:
    """Master + two drives; the master sends SYNC + one RPDO per drive every 1 ms, drives answer."""

    def __init__(self, inj: FaultInjector, cycles: int = 50) -> None:
        self.clock = SimClock()
        self.net = SimCanNetwork(self.clock, faults=inj)
        self.events: list[BusEvent] = []
        self.net.add_monitor(self.events.append)
        self.master = self.net.attach("master")
        self.drives = [self.net.attach(f"drive{n}") for n in (1, 2)]
        self.sent: list[can.Message] = []
        self.rx: dict[str, list[can.Message]] = {p.name: [] for p in self.net.ports}
        for p in self.net.ports:
            p.add_receiver(self.rx[p.name].append)
        for n, d in enumerate(self.drives, start=1):
            d.add_receiver(lambda m, d=d, n=n: self._answer(d, n, m))
        for k in range(cycles):
            self.clock.call_at(k * 1e-3, self._cycle, k)

    def _send(self, port, msg: can.Message) -> None:  # noqa: ANN001
        self.sent.append(msg)
        port.send(msg)

    def _cycle(self, k: int) -> None:
        self._send(self.master, frame(0x080))
        for n in (1, 2):
            self._send(self.master, frame(0x200 + n, k.to_bytes(4, "little") + bytes(4)))

    def _answer(self, port, n: int, msg: can.Message) -> None:  # noqa: ANN001
        if msg.arbitration_id == 0x080:
            self._send(port, frame(0x180 + n, bytes([n]) * 8))

    def run(self) -> None:
        self.clock.run_until_idle()

    def trace(self) -> list[tuple]:
        return [(e.kind, e.t_s, e.port, e.text, e.original.arbitration_id if e.original else None) for e in self.events]


def _random_faults(seed: int) -> FaultInjector:
    inj = FaultInjector(seed=seed)
    inj.drop(IdFilter(mask=0x780, match=0x200), probability=0.1)
    inj.corrupt(IdFilter(mask=0x780, match=0x180), probability=0.1)
    inj.silent_drop(IdFilter.of(0x182), probability=0.1, receivers=frozenset({"master"}))
    inj.duplicate(probability=0.02)
    inj.sync_jitter(20 * US)
    return inj


def test_same_seed_same_trace_other_seed_other_trace() -> None:
    runs = []
    for seed in (7, 7, 8):
        bench = _Bench(_random_faults(seed))
        bench.run()
        runs.append(bench.trace())
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]
    kinds = {k for k, *_ in runs[0]}
    assert {BusEventKind.FRAME, BusEventKind.ERROR_FRAME, BusEventKind.FAULT} <= kinds


def test_nothing_is_silently_lost() -> None:
    """Every frame sent is delivered (a FRAME event with it as original) or marked: an error frame
    (then retransmitted), a silent drop, or a fault event naming it (killed node)."""
    inj = _random_faults(3)
    bench = _Bench(inj, cycles=60)
    inj.kill_at(bench.drives[1], 0.030)
    bench.run()
    delivered = {id(e.original) for e in bench.events if e.kind is BusEventKind.FRAME}
    marked = {id(e.original) for e in bench.events if e.kind in (BusEventKind.FAULT, BusEventKind.ERROR_FRAME)}
    unaccounted = [m for m in bench.sent if id(m) not in delivered and id(m) not in marked]
    assert unaccounted == []
    errored_never_delivered = [
        e.original for e in bench.events
        if e.kind is BusEventKind.ERROR_FRAME and id(e.original) not in delivered
    ]
    assert errored_never_delivered == []  # an error frame always leads to a retransmission
    assert len(bench.sent) > 200


def test_drop_is_an_error_frame_and_a_retransmission() -> None:
    inj = FaultInjector()
    inj.drop(IdFilter.of(0x201), at_s=(0.0025,))
    bench = _Bench(inj, cycles=5)
    bench.run()
    errors = [e for e in bench.events if e.kind is BusEventKind.ERROR_FRAME]
    assert len(errors) == 1 and "stuff error" in errors[0].text
    assert errors[0].original is not None and errors[0].original.arbitration_id == 0x201
    assert errors[0].message is not None and errors[0].message.is_error_frame
    assert [m.data[0] for m in bench.rx["drive1"] if m.arbitration_id == 0x201] == [0, 1, 2, 3, 4]
    assert inj.rules[0].count == 1


def test_corrupt_is_a_crc_error() -> None:
    inj = FaultInjector()
    inj.corrupt(IdFilter.of(0x181), max_count=2)
    bench = _Bench(inj, cycles=3)
    bench.run()
    errors = [e for e in bench.events if e.kind is BusEventKind.ERROR_FRAME]
    assert [e.original.arbitration_id for e in errors if e.original] == [0x181, 0x181]
    assert all("CRC" in e.text for e in errors)
    assert len([m for m in bench.rx["master"] if m.arbitration_id == 0x181]) == 3


def test_silent_drop_is_missed_by_one_receiver_only() -> None:
    inj = FaultInjector()
    inj.silent_drop(IdFilter.of(0x201), receivers=frozenset({"drive1"}), max_count=1)
    bench = _Bench(inj, cycles=2)
    bench.run()
    assert [m.data[0] for m in bench.rx["drive1"] if m.arbitration_id == 0x201] == [1]
    assert [m.data[0] for m in bench.rx["drive2"] if m.arbitration_id == 0x201] == [0, 1]
    faults = [e for e in bench.events if e.kind is BusEventKind.FAULT]
    assert len(faults) == 1 and "drive1" in faults[0].text
    assert not any(e.kind is BusEventKind.ERROR_FRAME for e in bench.events)


def test_delay_shifts_the_frame() -> None:
    """A 500 us delay on RPDO 0x202 in cycle 1 only (a slow node); latency includes the delay."""
    inj = FaultInjector()
    inj.add(FaultRule(FaultAction.DELAY, IdFilter.of(0x202), delay_s=500 * US, start_s=0.001, stop_s=0.002))
    bench = _Bench(inj, cycles=3)
    bench.run()
    rx = [m for m in bench.rx["drive2"] if m.arbitration_id == 0x202]
    t = [m.timestamp for m in rx]
    # queued at 1.5 ms on an idle bus: delivered one frame length later
    bits = frame_bits(0x202, bytes(rx[1].data)).bits_without_intermission
    assert t[1] - 1e-3 == pytest.approx(500 * US + bits * US)
    assert t[1] - 1e-3 > t[0] and t[2] - 2e-3 == pytest.approx(t[0], abs=5 * US)  # payload stuffing differs
    assert bench.net.latency(0x202).max_s > 500 * US
    assert sum(e.kind is BusEventKind.FAULT and "delayed" in e.text for e in bench.events) == 1


def test_duplicate_reaches_receivers_twice() -> None:
    """Error in the last EOF bit: receivers accept, the transmitter retransmits."""
    inj = FaultInjector()
    inj.duplicate(IdFilter.of(0x201), max_count=1)
    bench = _Bench(inj, cycles=1)
    bench.run()
    assert [m.arbitration_id for m in bench.rx["drive1"]].count(0x201) == 2
    assert sum(e.kind is BusEventKind.ERROR_FRAME for e in bench.events) == 1
    assert bench.master.tec == 6  # +8 for the error, -1 for the retry of 0x201, -1 for 0x202


def test_kill_and_freeze_a_node() -> None:
    inj = FaultInjector()
    bench = _Bench(inj, cycles=10)
    inj.kill_at(bench.drives[0], 0.0035, revive_at_s=0.0065)
    inj.freeze_at(bench.drives[1], 0.0035, thaw_at_s=0.0065)
    bench.run()
    rx1 = [round(m.timestamp * 1e3 - 0.5) for m in bench.rx["drive1"] if m.arbitration_id == 0x080]
    assert rx1 == [0, 1, 2, 3, 7, 8, 9]  # dead from 3.5 to 6.5 ms: SYNC at 4, 5, 6 ms missed
    tpdo1 = [m.timestamp for m in bench.rx["master"] if m.arbitration_id == 0x181]
    assert len(tpdo1) == 7
    # frozen drive2 still receives SYNC 4..6 and queues its answers; they go out once thawed
    tpdo2 = [m.timestamp for m in bench.rx["master"] if m.arbitration_id == 0x182]
    assert len(tpdo2) == 10
    assert sum(0.0065 < t < 0.0070 for t in tpdo2) == 3  # the three kept answers, back to back
    texts = [e.text for e in bench.events if e.kind is BusEventKind.FAULT]
    assert any("killed" in t for t in texts) and any("frozen" in t for t in texts)
    assert any("revived" in t for t in texts) and any("thawed" in t for t in texts)


def test_sync_jitter_stays_within_its_distribution() -> None:
    """SYNC (COB-ID 0x80) producer alone on a quiet bus: each SYNC is late by U(0, 50 us)."""
    clock = SimClock()
    inj = FaultInjector(seed=5)
    inj.sync_jitter(50 * US)
    net = SimCanNetwork(clock, faults=inj)
    producer, consumer = net.attach("producer"), net.attach("consumer")
    got: list[can.Message] = []
    consumer.add_receiver(got.append)
    for k in range(40):
        clock.call_at(k * 1e-3, producer.send, frame(0x080))
    clock.run_until_idle()
    sync_bits = frame_bits(0x080).bits_without_intermission
    lateness = [m.timestamp - k * 1e-3 - sync_bits * US for k, m in enumerate(got)]
    assert len(lateness) == 40
    assert all(-1e-12 <= x <= 50 * US + 1e-9 for x in lateness)
    assert max(lateness) - min(lateness) > 20 * US  # it does jitter
    assert inj.rules[0].count == 40


def test_error_rule_needs_its_kind() -> None:
    with pytest.raises(ValueError, match="ErrorKind"):
        FaultRule(FaultAction.ERROR)
    with pytest.raises(ValueError, match="probability"):
        FaultRule(FaultAction.DROP, probability=1.5)


def test_error_at_a_chosen_bit() -> None:
    inj = FaultInjector()
    inj.inject_error(ErrorKind.FORM, IdFilter.of(0x080), bit_position=None, max_count=1)
    bench = _Bench(inj, cycles=1)
    bench.run()
    err = next(e for e in bench.events if e.kind is BusEventKind.ERROR_FRAME)
    fb = frame_bits(0x080)
    assert err.t_s == pytest.approx((fb.stuffed_bits + 1) * US)  # form error in the CRC delimiter
    assert err.message is not None and err.message.data[2] & 0x02  # SocketCAN CAN_ERR_PROT_FORM
