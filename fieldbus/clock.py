"""The one clock every timer in servonet goes through.

Two modes share one interface:

* :class:`SimClock` -- simulated time. A discrete-event scheduler orders
  pending timers by (time, insertion order), so a run is deterministic: the same
  inputs give the same trace, bit for bit. It can be advanced by the caller
  (``advance``/``advance_to``) for plain, thread-free tests, or it can drive an
  asyncio program (``run``) whose sleeps then take no wall time at all.
* :class:`WallClock` -- wall time on an asyncio loop, for the daemon.

Time is kept internally as integer nanoseconds so that periodic timers
(``start + k * period``) never accumulate floating-point drift; the public API
speaks seconds (``now()``) and nanoseconds (``now_ns()``).
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import selectors
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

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

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_ns = s_to_ns(start_s)
        self._heap: list[tuple[int, int, Timer]] = []
        self._seq = itertools.count()
        self._until_ns = self._now_ns  # where the advance in progress ends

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
        self._until_ns = max(until_ns, outer_until)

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
            loop.close()


class _SimSelector(selectors.DefaultSelector):
    """A selector that advances simulated time instead of blocking."""

    def __init__(self, clock: SimClock) -> None:
        super().__init__()
        self._clock = clock

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        events = super().select(0)  # real I/O (the loop's self-pipe) is polled, never waited for
        if events or timeout == 0:
            return events
        clock = self._clock
        nxt = clock.next_timer_ns()
        target = None if timeout is None else clock.now_ns() + s_to_ns(timeout)
        if nxt is not None and (target is None or nxt < target):
            target = nxt
        if target is None:
            raise RuntimeError("simulated-time deadlock: nothing is scheduled and nothing can happen")
        clock.advance_to_ns(max(target, clock.now_ns()))
        return events


class _SimEventLoop(asyncio.SelectorEventLoop):
    def __init__(self, clock: SimClock) -> None:
        self._sim_clock = clock
        super().__init__(_SimSelector(clock))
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
