"""How much of each second the daemon's host did not run it: a loop-lag monitor.

An emulator on a shared host is stopped now and then (the scheduler, the hypervisor, a
long piece of the loop's own work). With an external master (``--drives-only``) the drives
keep wall time, as the master does, so such a stop is not hidden from anyone: a drive
answers late, a SYNC finds it a little behind. What the user needs is to know that it
happened, how long, and that it was the host. This monitor measures it without touching
any clock: a task sleeps ``interval_s`` at a time on the loop, and a wake-up later than
``threshold_s`` after it was due is a stall of that lateness (a loop that could not run
this task could not run the drives either). The figures are kept per wall second.

The measurement itself is a plain object (:class:`LagWindow`) fed the due and the actual
wake-up times, so its arithmetic is tested on given numbers; :func:`watch_loop_lag` feeds it
from the running loop.
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import dataclass

from fieldbus.clock import NS_PER_S, WallClock

#: How often the monitor wakes up: short enough to see a 10 ms stall, long enough to cost
#: nothing measurable (200 wake-ups a second of a few microseconds each).
LAG_INTERVAL_S = 0.005
#: A wake-up this late is a stall: asyncio's own lateness (up to ~1 ms) is not.
LAG_THRESHOLD_S = 0.002


@dataclass(frozen=True)
class LagSecond:
    """One wall second of the host: its stalls, the time they took, the longest."""

    start_ns: int
    stalls: int
    lost_ns: int
    longest_ns: int


class LagWindow:
    """Stalls (wake-ups later than ``threshold_ns``) counted per second of wall time."""

    def __init__(self, threshold_ns: int, *, keep_seconds: int = 60) -> None:
        self.threshold_ns = threshold_ns
        self.seconds: deque[LagSecond] = deque(maxlen=keep_seconds)
        self.total_stalls = 0
        self.total_lost_ns = 0
        self.longest_ns = 0
        self._start_ns: int | None = None
        self._stalls = 0
        self._lost_ns = 0
        self._longest_ns = 0

    def observe(self, due_ns: int, woke_ns: int) -> None:
        """A wake-up due at ``due_ns`` came at ``woke_ns`` (both on one wall clock)."""
        if self._start_ns is None:
            self._start_ns = due_ns
        while woke_ns - self._start_ns >= NS_PER_S:
            self._close_second()
        late = woke_ns - due_ns
        if late > self.threshold_ns:
            self._stalls += 1
            self._lost_ns += late
            self._longest_ns = max(self._longest_ns, late)
            self.total_stalls += 1
            self.total_lost_ns += late
            self.longest_ns = max(self.longest_ns, late)

    def _close_second(self) -> None:
        assert self._start_ns is not None
        self.seconds.append(LagSecond(self._start_ns, self._stalls, self._lost_ns, self._longest_ns))
        self._start_ns += NS_PER_S
        self._stalls = self._lost_ns = self._longest_ns = 0

    @property
    def last_second(self) -> LagSecond | None:
        """The last complete second (None before the first one has ended)."""
        return self.seconds[-1] if self.seconds else None

    def describe(self) -> str:
        """The status line's words: the last second's stalls and the totals."""
        s = self.last_second
        if s is None:
            return "host lag: measuring"
        return (f"host lag {s.lost_ns / 1e6:.1f} ms in the last s ({s.stalls} stalls > "
                f"{self.threshold_ns / 1e6:.0f} ms, longest {s.longest_ns / 1e6:.1f} ms; "
                f"{self.total_lost_ns / 1e6:.0f} ms in {self.total_stalls} since start)")


async def watch_loop_lag(window: LagWindow, clock: WallClock, interval_s: float = LAG_INTERVAL_S) -> None:
    """Feed ``window`` with this loop's wake-ups, every ``interval_s``, until cancelled."""
    interval_ns = round(interval_s * NS_PER_S)
    while True:
        due_ns = clock.now_ns() + interval_ns
        await asyncio.sleep(interval_s)
        window.observe(due_ns, clock.now_ns())
