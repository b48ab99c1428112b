"""A timer on the machine's clock (``FrameTimeClock.call_at_ns``) fires at its machine time, never early.

The timer is armed on the base clock at the wall time its machine time maps to when armed;
a stall the machine slips over afterwards moves machine time back against the wall. Before
the re-arm moved into the clock, such a timer fired early on the machine's time (a fault due
at 100 ms ran at 72 ms; the fault package carried its own guard, ``call_at_machine_time``).
The base here is a :class:`SimClock`, so the stall is exact and the test deterministic.
"""

from __future__ import annotations

from fieldbus.clock import FrameTimeClock, SimClock
from fieldbus.local_bus import LocalBus

MS = 1_000_000


def machine(max_gap_s: float | None = 0.002) -> tuple[SimClock, FrameTimeClock]:
    wall = SimClock()
    return wall, FrameTimeClock(wall, LocalBus(wall), max_gap_s=max_gap_s)


def test_a_far_timer_armed_before_a_stall_fires_at_its_machine_time() -> None:
    wall, clock = machine()
    fired_at: list[int] = []
    clock.call_at_ns(100 * MS, lambda: fired_at.append(clock.now_ns()))
    for t in range(1, 51):  # the machine reads its clock every millisecond up to 50 ms...
        wall.advance_to_ns(t * MS)
        clock.now_ns()
    wall.advance_to_ns(80 * MS)  # ...then the host stops it for 30 ms
    assert clock.now_ns() == 52 * MS and clock.slip_ns == 28 * MS
    t = 80
    while not fired_at and t < 200:
        t += 1
        wall.advance_to_ns(t * MS)
        clock.now_ns()
    assert fired_at == [100 * MS]  # machine time 100 ms (wall 128 ms), not 72 ms
    assert wall.now_ns() == 128 * MS


def test_a_cancelled_timer_stays_cancelled_after_it_was_armed_again() -> None:
    wall, clock = machine()
    fired: list[int] = []
    timer = clock.call_at_ns(20 * MS, fired.append, 1)
    clock.now_ns()
    wall.advance_to_ns(19 * MS)
    clock.now_ns()  # a 19 ms gap: the machine is at 2 ms, the timer re-arms when it comes
    wall.advance_to_ns(20 * MS)
    timer.cancel()
    wall.run_until_idle(limit_s=1.0)
    assert fired == []


def test_without_a_stall_a_timer_fires_once_at_its_time() -> None:
    wall, clock = machine(max_gap_s=None)
    fired_at: list[int] = []
    clock.call_at_ns(7 * MS, lambda: fired_at.append(clock.now_ns()))
    wall.run_until_idle()
    assert fired_at == [7 * MS] and clock.slip_ns == 0
