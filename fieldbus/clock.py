"""The one clock every timer in servonet goes through.

Three clocks share one interface:

* :class:`SimClock` -- simulated time. A discrete-event scheduler orders
  pending timers by (time, insertion order), so a run is deterministic: the same
  inputs give the same trace, bit for bit. It can be advanced by the caller
  (``advance``/``advance_to``) for plain, thread-free tests, or it can drive an
  asyncio program (``run``) whose sleeps then take no wall time at all.
* :class:`WallClock` -- wall time on an asyncio loop, for the daemon.
* :class:`FrameTimeClock` -- the emulated machine's time on wall time: one instant
  per frame delivered, and standing still while the host cannot run the machine.

Time is kept internally as integer nanoseconds so that periodic timers
(``start + k * period``) never accumulate floating-point drift; the public API
speaks seconds (``now()``) and nanoseconds (``now_ns()``). The protocol objects
(:mod:`fieldbus.cia301`) take the time in nanoseconds, as their hosts
(:mod:`fieldbus.host`) read it here.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import selectors
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Coroutine
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from fieldbus.cia301.cobid import COB_ID_SYNC

if TYPE_CHECKING:
    import can

T = TypeVar("T")

NS_PER_S = 1_000_000_000


def s_to_ns(t_s: float) -> int:
    return round(t_s * NS_PER_S)


class Timer:
    """A handle to a scheduled callback; ``cancel()`` makes it a no-op."""

    __slots__ = ("when_ns", "callback", "args", "cancelled", "_asyncio_handle")

    def __init__(self, when_ns: int, callback: Callable[..., Any], args: tuple[Any, ...]) -> None:
        self.when_ns = when_ns
        self.callback = callback
        self.args = args
        self.cancelled = False
        self._asyncio_handle: asyncio.TimerHandle | None = None

    @property
    def when_s(self) -> float:
        return self.when_ns / NS_PER_S

    def cancel(self) -> None:
        self.cancelled = True
        if self._asyncio_handle is not None:
            self._asyncio_handle.cancel()

    def _fire(self) -> None:
        if not self.cancelled:
            self.cancelled = True  # one-shot
            self.callback(*self.args)


class Clock(ABC):
    """What every timer asks: the time now, and to be called back later."""

    @abstractmethod
    def now_ns(self) -> int: ...

    def now(self) -> float:
        """Seconds since the clock's epoch."""
        return self.now_ns() / NS_PER_S

    @abstractmethod
    def call_at_ns(self, when_ns: int, callback: Callable[..., Any], *args: Any) -> Timer: ...

    def call_at(self, when_s: float, callback: Callable[..., Any], *args: Any) -> Timer:
        return self.call_at_ns(s_to_ns(when_s), callback, *args)

    def call_later(self, delay_s: float, callback: Callable[..., Any], *args: Any) -> Timer:
        return self.call_at_ns(self.now_ns() + s_to_ns(delay_s), callback, *args)

    @abstractmethod
    async def sleep_until_ns(self, when_ns: int) -> None: ...

    async def sleep_until(self, when_s: float) -> None:
        await self.sleep_until_ns(s_to_ns(when_s))

    async def sleep(self, delay_s: float) -> None:
        await self.sleep_until_ns(self.now_ns() + s_to_ns(delay_s))

    @property
    @abstractmethod
    def simulated(self) -> bool: ...


class SimClock(Clock):
    """Simulated time: a deterministic discrete-event scheduler."""

    simulated = True
    #: In :meth:`run`, fire timers that wake nothing in asyncio within one pass of the loop
    #: (:class:`_SimSelector`). False: one timer per pass, the reference the equivalence tests
    #: hold it to (``tests/fieldbus/test_sim_loop_equivalence.py``).
    batch_timers = True

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_ns = s_to_ns(start_s)
        self._heap: list[tuple[int, int, Timer]] = []
        self._seq = itertools.count()
        self._until_ns = self._now_ns  # where the advance in progress ends
        #: passes of the asyncio loop that advanced time in the last :meth:`run`
        self.loop_passes = 0

    def now_ns(self) -> int:
        return self._now_ns

    # now(), call_at() and the firing loop are written out here rather than going
    # through the generic Clock methods: every simulated frame and node cycle passes
    # through them several times, and each saved call is measurable in a whole run.
    def now(self) -> float:
        return self._now_ns / NS_PER_S

    def call_at_ns(self, when_ns: int, callback: Callable[..., Any], *args: Any) -> Timer:
        if when_ns < self._now_ns:
            when_ns = self._now_ns
        timer = Timer(when_ns, callback, args)
        heapq.heappush(self._heap, (when_ns, next(self._seq), timer))
        return timer

    def call_at(self, when_s: float, callback: Callable[..., Any], *args: Any) -> Timer:
        return self.call_at_ns(round(when_s * NS_PER_S), callback, *args)

    def next_timer_ns(self) -> int | None:
        while self._heap and self._heap[0][2].cancelled:
            heapq.heappop(self._heap)
        return self._heap[0][0] if self._heap else None

    def advance_to_ns(self, until_ns: int) -> None:
        """Fire, in order, every timer due up to and including ``until_ns``."""
        if until_ns < self._now_ns:
            raise ValueError(f"cannot go back in time: {until_ns} ns < now {self._now_ns} ns")
        self._fire_through(until_ns)

    def _fire_through(self, until_ns: int) -> None:
        """:meth:`advance_to_ns` once ``until_ns`` is known not to lie in the past (its caller in
        the simulated loop takes it from the heap): every timer due up to it, those the callbacks
        add for it included, each at its instant, with ``until_ns`` the end of the advance."""
        outer_until = self._until_ns
        self._until_ns = until_ns
        heap = self._heap
        pop = heapq.heappop
        while heap and heap[0][0] <= until_ns:
            when_ns, _, timer = pop(heap)
            if timer.cancelled:
                continue
            self._now_ns = when_ns
            timer.cancelled = True  # one-shot (Timer._fire, inline)
            timer.callback(*timer.args)
        self._now_ns = until_ns
        self._until_ns = until_ns if until_ns > outer_until else outer_until

    def advance_to(self, until_s: float) -> None:
        self.advance_to_ns(s_to_ns(until_s))

    def quiet_through_ns(self, when_ns: int) -> bool:
        """Whether time is sure to reach ``when_ns`` with no timer and no caller acting first.

        True from inside a timer callback when the advance in progress goes at least to
        ``when_ns`` and no pending timer is due at or before it: what a callback would
        schedule for ``when_ns`` may then be done at once, as nothing can happen in
        between. (A timer due at ``when_ns`` itself counts: it was set first, so it
        would run first.)
        """
        if when_ns > self._until_ns or when_ns < self._now_ns:
            return False
        heap = self._heap
        while heap and heap[0][2].cancelled:
            heapq.heappop(heap)
        return not heap or heap[0][0] > when_ns

    def advance(self, delta_s: float) -> None:
        self.advance_to_ns(self._now_ns + s_to_ns(delta_s))

    def run_until_idle(self, limit_s: float | None = None) -> None:
        """Fire timers until none are left (or until ``limit_s``)."""
        limit_ns = None if limit_s is None else s_to_ns(limit_s)
        while (nxt := self.next_timer_ns()) is not None:
            if limit_ns is not None and nxt > limit_ns:
                self.advance_to_ns(limit_ns)
                return
            self.advance_to_ns(nxt)

    async def sleep_until_ns(self, when_ns: int) -> None:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()

        def wake() -> None:
            if not fut.done():
                fut.set_result(None)

        timer = self.call_at_ns(when_ns, wake)
        try:
            await fut
        finally:
            timer.cancel()

    def run(self, main: Coroutine[Any, Any, T]) -> T:
        """Run an asyncio program on simulated time.

        The event loop's own clock is this clock, and whenever the loop would
        block waiting for the next timer it instead jumps simulated time to it,
        so ``asyncio.sleep``, ``asyncio.wait_for`` and this clock's timers all
        agree, and a 10 s simulated run takes as long as its computation.
        """
        loop = _SimEventLoop(self)
        try:
            return loop.run_until_complete(main)
        finally:
            self.loop_passes = loop._selector.passes  # type: ignore[attr-defined]
            loop.close()


class _SimSelector(selectors.DefaultSelector):
    """A selector that advances simulated time instead of blocking.

    Where the loop would block, time jumps to the next event: a timer of this clock or one of
    asyncio's own (``timeout``). Timers of this clock whose callbacks wake nothing in asyncio
    (a frame delivered, a node's cycle: most of them) are fired one after another within one
    ``select``; it returns as soon as one has made asyncio work (a callback ready, a timer
    added to or removed from the loop's schedule), so every coroutine still runs at the very
    instant, and in the very order, it would if each timer had its own pass of the loop, and a
    cycle of a simulated network costs one pass instead of one per frame. With real I/O
    registered beside the loop's own wake-up pipe, one timer per pass (as asyncio would see it).
    """

    def __init__(self, clock: SimClock) -> None:
        super().__init__()
        self._clock = clock
        self.loop: asyncio.BaseEventLoop | None = None
        #: passes of the loop that found nothing ready and advanced time (for the tests)
        self.passes = 0

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        events = super().select(0)  # real I/O (the loop's self-pipe) is polled, never waited for
        if events or timeout == 0:
            return events
        clock = self._clock
        self.passes += 1
        target = None if timeout is None else clock.now_ns() + s_to_ns(timeout)
        loop = self.loop
        if loop is not None and clock.batch_timers and len(self.get_map()) <= 1:
            # asyncio's run queue and timer heap: private to BaseEventLoop but stable since 3.4;
            # reading them is what lets the loop sleep through timers that concern it not.
            ready = loop._ready  # type: ignore[attr-defined]
            scheduled = loop._scheduled  # type: ignore[attr-defined]
            n_scheduled = len(scheduled)
            head = scheduled[0] if scheduled else None
            # clock.next_timer_ns() written out and advance_to_ns's check left out (a heap time
            # is never in the past): this loop runs once per instant a simulated network has an
            # event at (13 to 19 a cycle on the gantry and the up-axis), and the calls were a
            # third of what each instant cost here. The same steps in the same order.
            heap = clock._heap
            pop = heapq.heappop
            fire_through = clock._fire_through
            while True:
                while heap and heap[0][2].cancelled:
                    pop(heap)
                if not heap:
                    break
                due_ns = heap[0][0]
                if target is not None and due_ns >= target:
                    break
                fire_through(due_ns)
                if ready or len(scheduled) != n_scheduled or (scheduled and scheduled[0] is not head):
                    return events
        else:
            nxt = clock.next_timer_ns()
            if nxt is not None and (target is None or nxt < target):
                clock.advance_to_ns(nxt)
                return events
        if target is None:
            raise RuntimeError("simulated-time deadlock: nothing is scheduled and nothing can happen")
        clock.advance_to_ns(max(target, clock.now_ns()))
        return events


class _SimEventLoop(asyncio.SelectorEventLoop):
    def __init__(self, clock: SimClock) -> None:
        self._sim_clock = clock
        selector = _SimSelector(clock)
        super().__init__(selector)
        selector.loop = self
        # asyncio rounds timer deadlines to its clock resolution; ours is 1 ns.
        self._clock_resolution = 1e-9

    def time(self) -> float:
        return self._sim_clock.now()


class WallClock(Clock):
    """Wall time on the running asyncio loop (the daemon's clock).

    asyncio's timers wake up late by up to a millisecond or more, which is the
    whole of a 1 kHz cycle. ``sleep_until_ns`` therefore sleeps on asyncio until
    ``spin_margin_s`` before the deadline and then yields in a tight loop on
    ``time.perf_counter_ns`` until it is reached; other tasks still run while
    it spins. The measured jitter is reported by the benchmarks, not assumed.
    """

    simulated = False

    def __init__(self, spin_margin_s: float = 0.0015) -> None:
        self._epoch_ns = time.perf_counter_ns()
        self.spin_margin_ns = s_to_ns(spin_margin_s)
        self._loop: asyncio.AbstractEventLoop | None = None

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        """Bind to a loop, for callers that schedule from outside it."""
        self._loop = loop

    def now_ns(self) -> int:
        return time.perf_counter_ns() - self._epoch_ns

    def _get_loop(self) -> asyncio.AbstractEventLoop:
        try:
            return asyncio.get_running_loop()
        except RuntimeError:
            if self._loop is None:
                raise RuntimeError("WallClock timers need a running asyncio loop or attach(loop)") from None
            return self._loop

    def call_at_ns(self, when_ns: int, callback: Callable[..., Any], *args: Any) -> Timer:
        loop = self._get_loop()
        timer = Timer(when_ns, callback, args)
        delay_s = max(0.0, (when_ns - self.now_ns()) / NS_PER_S)
        timer._asyncio_handle = loop.call_at(loop.time() + delay_s, timer._fire)
        return timer

    async def sleep_until_ns(self, when_ns: int) -> None:
        coarse_ns = when_ns - self.spin_margin_ns - self.now_ns()
        if coarse_ns > 0:
            await asyncio.sleep(coarse_ns / NS_PER_S)
        while self.now_ns() < when_ns:
            await asyncio.sleep(0)


class _MachineTimer(Timer):
    """A :class:`FrameTimeClock` timer: cancelling it cancels the base timer it is armed on."""

    __slots__ = ("inner",)

    def __init__(self, when_ns: int, callback: Callable[..., Any], args: tuple[Any, ...]) -> None:
        super().__init__(when_ns, callback, args)
        self.inner: Timer | None = None

    def cancel(self) -> None:
        self.cancelled = True
        if self.inner is not None:
            self.inner.cancel()


class FrameDelivery(Protocol):
    """What :class:`FrameTimeClock` reads of a bus (:class:`fieldbus.local_bus.LocalBus`): the
    frame being delivered now, and the clock time it was sent at (None outside a delivery)."""

    @property
    def delivering_ns(self) -> int | None: ...

    @property
    def delivering(self) -> can.Message | None: ...


class FrameTimeClock(Clock):
    """The emulated machine's clock: ``base``'s time, one instant per frame, slipping over stalls.

    One instant per frame. On a real bus every controller sees a frame at one instant.
    Here the receivers of one frame run one after the other on the loop thread,
    microseconds apart; drives coupled in one mechanism (``drives.node.MachineLink``, a
    gantry) lock their cycles to the SYNC and must agree on when it came. During a
    delivery this clock therefore reads the frame's time.

    Slipping over stalls. The emulator shares its host: when the operating system or the
    hypervisor stops the process for a few milliseconds (on this project's 2-core VM a
    bare busy loop sees gaps of 3 to 50 ms a few times a minute), no frame moves and no
    drive runs, but wall time goes on. A drive catching up on its return would see the
    SYNCs stop for that long and its set-point freeze while its motor kept going; the
    master would count overruns and, after a long stall, lose heartbeats: faults the
    emulated machine itself never caused. So the machine's time stands still while its
    host cannot run it, by three rules:

    * with ``master_cycle_s`` (a master whose cycle of that period sleeps on this clock):
      a wake-up of ``sleep_until_ns`` (the master's cycle wakes at every SYNC and at every
      step) more than ``late_wake_tolerance_s`` after its time: the excess is not passed
      on. A late wake within the tolerance is left as it is, so the machine still sees the
      jitter it would see on a real-time host. And while the master sleeps, no other
      reading runs past its wake-up time: after a stall the drives' timers may fire before
      the master resumes, and they must not run the cycle the SYNC is due to start;
    * with ``sync_period_s``, for drives whose master is outside the process and whose SYNC
      period is known and trusted to be that (the daemon's ``--drives-only`` does not use
      it: there the machine keeps the external master's wall time): a SYNC (COB-ID 0x080) that comes between half a period and
      ``sync_window_periods`` periods after the previous one is, for the drives, exactly
      one period after it. Not with an in-process master: its SYNCs are on the machine's
      grid already, and correcting them a second time would lock in a lag;
    * between any two readings more than ``max_gap_s`` of wall time apart (the machine
      reads its clock several times a cycle, so only a stall does that), the excess is
      not passed on. Inside the master's work (from a wake-up to its next sleep, where the
      clock is read every few tens of microseconds) the gap allowed is a tenth of a cycle,
      so a stall in the middle of the work is slipped over as well. What the rule would also
      hide, an emulator too slow for its cycle, shows as the share of time slipped, which is
      reported.

    The machine's time slips behind ``base`` by the difference; ``stalls``,
    ``slipped_s`` and ``max_stall_s`` count it. The traces, the socketcand bridge and MQTT
    keep wall time, so a stall still shows there, as SYNC period jitter.
    """

    simulated = False

    def __init__(self, base: Clock, bus: FrameDelivery, *, max_gap_s: float | None = None,
                 sync_period_s: float | None = None, sync_window_periods: float = 4.5,
                 master_cycle_s: float | None = None, late_wake_tolerance_s: float = 0.0) -> None:
        self.base = base
        self.bus = bus
        self.max_gap_ns = None if max_gap_s is None else round(max_gap_s * NS_PER_S)
        self.sync_period_ns = None if sync_period_s is None else round(sync_period_s * NS_PER_S)
        self.sync_window_periods = sync_window_periods
        self.late_wake_tolerance_ns = (None if master_cycle_s is None
                                       else round(late_wake_tolerance_s * NS_PER_S))
        # Between a wake-up of the master and its next sleep (its work: a SYNC delivered, or a
        # step and its RPDOs), the clock is read every few tens of microseconds (the longest
        # gap, a drive's SYNC with its plant step, is ~60 us here); a gap of a tenth of a cycle
        # there is the host stopping or slowing the work, which would otherwise end as an overrun.
        self._work_gap_ns: int | None = None
        self._cycle_ns: int | None = None
        if master_cycle_s is not None:
            self._cycle_ns = round(master_cycle_s * NS_PER_S)
            self._work_gap_ns = self._cycle_ns // 10
        self._cycling_until_ns: int | None = None
        self._pending_wake_ns: int | None = None
        self.slip_ns = 0
        self.stalls = 0
        self.max_stall_ns = 0
        self._last_ns: int | None = None
        self._last_sync_ns: int | None = None
        self._sync_frame: can.Message | None = None

    @property
    def slipped_s(self) -> float:
        return self.slip_ns / NS_PER_S

    @property
    def max_stall_s(self) -> float:
        """The longest single slip: the worst stall the machine was kept out of."""
        return self.max_stall_ns / NS_PER_S

    def _slip(self, excess_ns: int) -> None:
        self.slip_ns += excess_ns
        self.stalls += 1
        self.max_stall_ns = max(self.max_stall_ns, excess_ns)

    def now_ns(self) -> int:
        raw = self.bus.delivering_ns
        msg = self.bus.delivering if raw is not None else None
        t = (self.base.now_ns() if raw is None else raw) - self.slip_ns
        last = self._last_ns
        wake = self._pending_wake_ns
        gap = self.max_gap_ns
        if wake is not None:
            gap = None  # the master sleeps: its wake-up bounds the time (below)
        elif self._cycling_until_ns is not None and last is not None and last < self._cycling_until_ns:
            # inside the master's work, which reads the clock densely (judged by the last
            # reading: a long stall must not lift ``t`` out of the window and so escape the rule)
            gap = self._work_gap_ns
        if last is not None and gap is not None and t - last > gap:
            excess = t - last - gap
            self._slip(excess)
            t -= excess
        if wake is not None and t > wake:
            # the master is late for its wake-up (stalled): nothing else may run past it first
            self._slip(t - wake)
            t = wake
        period = self.sync_period_ns
        if msg is not None and period is not None and msg.arbitration_id == COB_ID_SYNC \
                and not msg.is_extended_id:
            if msg is not self._sync_frame:  # the first reading of this SYNC's delivery
                self._sync_frame = msg
                prev = self._last_sync_ns
                if prev is not None and period // 2 < t - prev <= self.sync_window_periods * period:
                    if t - prev > period + period // 4:
                        self._slip(t - prev - period)
                    else:
                        self.slip_ns += t - prev - period  # the jitter of an external master
                    t = prev + period
                self._last_sync_ns = t
            else:
                t = self._last_sync_ns if self._last_sync_ns is not None else t
        if last is not None and t < last:
            t = last  # time never runs back
        self._last_ns = t
        return t

    def call_at_ns(self, when_ns: int, callback: Callable[..., Any], *args: Any) -> Timer:
        """Call ``callback(*args)`` once this clock reads ``when_ns`` or later.

        The timer is armed on ``base`` at the wall time ``when_ns`` maps to now; a stall the
        machine slips over after that moves its time back against the wall, and the timer
        would come early on the machine's time (a fault due at 5 s firing at 4.8 s, a
        heartbeat consumer timing out before its time). So a timer that finds the clock short
        of its time is armed again for it: every timer on the machine's clock fires at its
        machine time or later, never early. Lateness is not corrected: asyncio wakes timers
        up to a millisecond late as a matter of course, and the drives' own deadlines are
        usually met by a SYNC first.
        """
        timer = _MachineTimer(when_ns, callback, args)
        timer.inner = self.base.call_at_ns(when_ns + self.slip_ns, self._due, timer)
        return timer

    def _due(self, timer: _MachineTimer) -> None:
        if timer.cancelled:
            return
        if self.now_ns() < timer.when_ns:  # the machine slipped since it was armed
            timer.inner = self.base.call_at_ns(timer.when_ns + self.slip_ns, self._due, timer)
            return
        timer._fire()

    async def sleep_until_ns(self, when_ns: int) -> None:
        base = self.base
        if self.late_wake_tolerance_ns is not None:
            self._pending_wake_ns = when_ns
        try:
            while True:
                await base.sleep_until_ns(when_ns + self.slip_ns)
                late = base.now_ns() - self.slip_ns - when_ns
                if late >= 0:
                    break  # (else the machine slipped while we slept: its time is not there yet)
        finally:
            self._pending_wake_ns = None
        tol = self.late_wake_tolerance_ns
        if tol is not None and late > tol:
            self._slip(late - tol)
            late = tol
        # the wake-up is a reading of the clock: the gap rule counts from it
        woke = when_ns + late
        if self._last_ns is None or woke > self._last_ns:
            self._last_ns = woke
        if self._cycle_ns is not None:
            # the master goes back to sleep within the cycle: until then, the work's gap rule holds
            self._cycling_until_ns = when_ns + self._cycle_ns
