"""``--fault`` on the daemon's in-process bus: each action with the effect it has on a real CAN bus
(ISO 11898-1 automatic retransmission, an RX overflow, a late or killed node), and every injected
fault reported, so the trace can mark it; the fault times on the machine's clock, which stands still
over a host stall while the bus keeps its own time."""

from __future__ import annotations

import can
import pytest

from fieldbus.cia301.service import frame
from fieldbus.clock import FrameTimeClock, SimClock
from fieldbus.faults.local import install_on_local_bus
from fieldbus.faults.spec import parse_faults
from fieldbus.local_bus import LocalBus


class Line:
    def __init__(self, specs: list[str], *, seed: int = 0) -> None:
        self.clock = SimClock()
        self.bus = LocalBus(self.clock)
        self.master, self.x1, self.x2 = (self.bus.attach(n) for n in ("master", "X1", "X2"))
        self.got: dict[str, list[tuple[float, int]]] = {"master": [], "X1": [], "X2": []}
        for port in (self.master, self.x1, self.x2):
            port.add_receiver(lambda m, name=port.name: self.got[name].append((self.clock.now(), m.arbitration_id)))
        self.reports: list[tuple[str, float, bool]] = []
        self.faults = install_on_local_bus(parse_faults(specs), self.bus, self.clock, seed=seed,
                                           report=lambda *r: self.reports.append(r))

    def ids(self, name: str) -> list[int]:
        return [i for _t, i in self.got[name]]


def test_drop_is_an_error_frame_and_the_retransmission_delivers_it_iso11898_1() -> None:
    line = Line(["drop:id=0x181"])
    line.x1.send(frame(0x181, bytes(8)))
    assert line.ids("master") == [0x181] and line.ids("X2") == [0x181]
    assert len(line.reports) == 1 and line.reports[0][2] is True  # marked as an error frame
    assert "destroyed" in line.reports[0][0]


def test_silent_drop_only_the_named_receiver_misses_it() -> None:
    line = Line(["silent-drop:id=0x181,to=master"])
    line.x1.send(frame(0x181, bytes(8)))
    line.x1.send(frame(0x281, bytes(8)))  # not selected
    assert line.ids("master") == [0x281] and line.ids("X2") == [0x181, 0x281]
    assert "missed by master" in line.reports[0][0]


def test_silent_drop_holds_for_a_frame_that_waited_behind_another_delivery() -> None:
    line = Line(["silent-drop:id=0x701,to=master"])
    # X2 answers a SYNC with a heartbeat sent from inside the SYNC's delivery: it is queued
    line.x2.add_receiver(lambda m: line.x2.send(frame(0x701, b"\x05")) if m.arbitration_id == 0x080 else None)
    line.master.send(frame(0x080))
    assert 0x701 not in line.ids("master") and line.ids("X1") == [0x080, 0x701]


def test_delay_and_sync_jitter_send_later_on_the_bus_clock_cia301_0x1006() -> None:
    line = Line(["delay:id=0x201,delay=2ms", "sync-jitter:jitter=100us"], seed=3)
    line.master.send(frame(0x201, bytes(8)))
    line.master.send(frame(0x080))
    assert line.got["X1"] == []
    line.clock.advance(0.003)
    (t_sync, _), (t_rpdo, _) = sorted(line.got["X1"])
    assert 0.0 <= t_sync <= 100e-6 and t_rpdo == pytest.approx(2e-3)


def test_duplicate_reaches_the_receivers_twice() -> None:
    line = Line(["duplicate:id=0x181,count=1"])
    line.x1.send(frame(0x181, bytes(8)))
    line.x1.send(frame(0x181, bytes(8)))
    assert line.ids("master") == [0x181, 0x181, 0x181]


def test_probability_is_seeded_and_reproducible() -> None:
    def run(seed: int) -> list[int]:
        line = Line(["silent-drop:id=0x181,p=0.3,to=master"], seed=seed)
        for k in range(200):
            line.x1.send(can.Message(arbitration_id=0x181, data=k.to_bytes(2, "little"), is_extended_id=False))
        return [len(line.got["master"]), len(line.reports)]

    assert run(7) == run(7)
    n_received, n_faults = run(7)
    assert n_received + n_faults == 200 and 40 < n_faults < 80


def test_kill_silences_a_node_both_ways_then_revives() -> None:
    line = Line(["kill:node=X1,at=1ms,for=2ms"])
    line.clock.advance(0.0015)
    line.x1.send(frame(0x181, bytes(8)))
    line.master.send(frame(0x080))
    assert line.ids("master") == [] and line.ids("X1") == []
    line.clock.advance(0.002)
    line.x1.send(frame(0x181, bytes(8)))
    assert line.ids("master") == [0x181]
    assert [r[0].split(": ")[1] for r in line.reports] == ["node X1 killed", "node X1 powered on again"]


def test_freeze_holds_a_nodes_frames_until_the_thaw() -> None:
    line = Line(["freeze:node=X2,at=0s,for=5ms"])
    line.clock.advance(0.001)
    line.x2.send(frame(0x182, bytes(8)))
    assert line.ids("master") == []
    line.clock.advance(0.005)
    assert line.got["master"] == [(pytest.approx(0.005), 0x182)]


def test_fault_times_count_on_the_machines_clock_which_stands_still_over_a_host_stall() -> None:
    """The daemon's case (``servonet run --fault``): the bus and its trace on wall time, the machine
    on a :class:`FrameTimeClock` that does not pass a host stall on. Here the host stalls for
    51 ms (no clock reading between 29.5 and 80.5 ms): the machine's time slips by 49 ms (2 ms
    gaps allowed), and the faults come at their times in the machine's time, 49 ms later on the
    bus's."""
    base = SimClock()
    bus = LocalBus(base)
    machine = FrameTimeClock(base, bus, max_gap_s=0.002)
    master, x1 = bus.attach("master"), bus.attach("X1")
    tpdo1: list[float] = []
    master.add_receiver(lambda m: tpdo1.append(machine.now()) if m.arbitration_id == 0x181 else None)

    def cycle() -> None:  # X1's TPDO1 (CiA 301 7.3.5) every 1 ms, none while the host stalls
        if not 0.030 <= base.now() < 0.080:
            x1.send(frame(0x181, bytes(8)))
        base.call_later(0.001, cycle)

    base.call_at(0.0005, cycle)
    reports: list[tuple[float, float, str]] = []
    faults = install_on_local_bus(parse_faults(["drop:id=0x181,at=100ms", "kill:node=X1,at=200ms"]), bus,
                                  machine, report=lambda text, t_s, _err: reports.append((machine.now(), t_s, text)))
    base.advance(0.4)
    assert faults.origin_s == 0.0 and machine.slipped_s == pytest.approx(0.049)
    (drop_machine_s, drop_bus_s, drop), (kill_machine_s, kill_bus_s, kill) = reports
    assert "destroyed" in drop and drop_machine_s == pytest.approx(0.1005) and drop_bus_s == pytest.approx(0.1495)
    assert "killed" in kill and kill_machine_s == pytest.approx(0.200) and kill_bus_s == pytest.approx(0.249)
    # X1 was heard until the kill at 200 ms of the machine's time (not at 200 ms on the bus's clock)
    assert tpdo1[-1] == pytest.approx(0.1995)
