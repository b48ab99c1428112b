"""The hosts of ``fieldbus.host``: the clock read there, the time handed to the node in integer ns.

* A deadline a service names as due at once (``AT_ONCE_NS``, e.g. the heartbeat producer after
  an SDO write of 0x1017, CiA 301 7.2.8.3.2.2: the period restarts) is run at the host's present
  instant, by :class:`NodeHost` and :class:`LockstepHost` alike: the heartbeats that follow are
  on the grid of the write, at the same instants under both hosts.
* :class:`LockstepHost` on a clock whose timers fire late runs every member at each of its own
  deadlines, in time order, member after member (cycle k of all before cycle k + 1 of any).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import can
import pytest

from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.od import ObjectDictionary
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock, Timer
from fieldbus.host import LockstepHost, NodeHost
from fieldbus.local_bus import LocalBus

MS = 1_000_000
NODE = 5


def _device() -> CanopenDevice:
    od = ObjectDictionary(NODE)
    add_communication_profile(od, NODE)
    od.set(0x1017, 0, 10)  # producer heartbeat time, ms
    return CanopenDevice(od, NODE)


def _heartbeat_times(host_kind: str) -> list[int]:
    clock = SimClock()
    bus = LocalBus(clock)
    seen: list[tuple[int, int]] = []
    bus.add_monitor(lambda msg, t_s: seen.append((round(t_s * 1e9), msg.arbitration_id)))
    device = _device()
    port = bus.attach("node")
    if host_kind == "node":
        host = NodeHost(device, clock, port)
        host.start()
        host.emit(device.boot(clock.now_ns()))
    else:
        lockstep = LockstepHost(clock, [(device, port)])
        lockstep.start()
        lockstep.emit(device, device.boot(clock.now_ns()))
    tool = bus.attach("tool")
    clock.advance_to_ns(23 * MS + 7)
    # SDO expedited download of 0x1017 := 4 ms (CiA 301 7.2.4.3.3): the producer restarts at once
    tool.send(frame(0x600 + NODE, struct.pack("<BHBI", 0x2B, 0x1017, 0, 4)))
    clock.advance_to_ns(40 * MS)
    return [t for t, cob in seen if cob == 0x700 + NODE]


@pytest.mark.parametrize("host_kind", ["node", "lockstep"])
def test_a_deadline_due_at_once_runs_at_the_hosts_instant(host_kind: str) -> None:
    times = _heartbeat_times(host_kind)
    write_ns = 23 * MS + 7
    assert times[0] == 0  # the boot-up message
    assert times[1:3] == [10 * MS, 20 * MS]
    # after the write: one heartbeat every 4 ms from the write, none before it
    assert times[3:] == [write_ns + k * 4 * MS for k in range(1, 5)]


def test_node_host_and_lockstep_host_send_the_same_heartbeats() -> None:
    assert _heartbeat_times("node") == _heartbeat_times("lockstep")


class _LateClock(SimClock):
    """Simulated time whose timers fire ``late_ns`` after the instant they were set for: a loop
    that wakes late, as asyncio on a busy host does."""

    def __init__(self, late_ns: int) -> None:
        super().__init__()
        self.late_ns = late_ns

    def call_at_ns(self, when_ns: int, callback: Callable[..., Any], *args: Any) -> Timer:
        return super().call_at_ns(when_ns + self.late_ns, callback, *args)


class _Cyclic:
    """A node with a cycle of ``period_ns``: ``process`` at each deadline runs the one cycle due."""

    def __init__(self, name: str, period_ns: int, log: list[tuple[int, str]]) -> None:
        self.name = name
        self.period_ns = period_ns
        self.next_ns = period_ns
        self.log = log

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        if now_ns >= self.next_ns:
            self.log.append((now_ns, self.name))
            self.next_ns += self.period_ns
        return []

    def next_deadline_ns(self) -> int | None:
        return self.next_ns


def test_lockstep_host_catches_up_deadline_by_deadline_in_time_order() -> None:
    clock = _LateClock(late_ns=3 * MS + MS // 2)
    bus = LocalBus(clock)
    log: list[tuple[int, str]] = []
    members = [_Cyclic("A", MS, log), _Cyclic("B", MS, log)]
    host = LockstepHost(clock, [(m, bus.attach(m.name)) for m in members])
    host.start()
    clock.advance_to_ns(20 * MS)
    # each cycle at its own deadline (not at the late wake-up), A and B in step
    assert log[:8] == [(k * MS, name) for k in range(1, 5) for name in ("A", "B")]
    assert [t for t, _ in log] == sorted(t for t, _ in log)
    assert len(log) >= 2 * 16
