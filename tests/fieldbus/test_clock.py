"""The one clock: simulated time is deterministic and drives asyncio; wall time is monotonic."""

from __future__ import annotations

import asyncio

import pytest

from fieldbus.clock import NS_PER_S, SimClock, WallClock


def test_sim_clock_fires_timers_in_time_then_insertion_order() -> None:
    clock = SimClock()
    fired: list[tuple[str, float]] = []
    clock.call_at(0.002, lambda: fired.append(("b", clock.now())))
    clock.call_at(0.001, lambda: fired.append(("a", clock.now())))
    clock.call_at(0.002, lambda: fired.append(("c", clock.now())))
    cancelled = clock.call_at(0.0015, lambda: fired.append(("x", clock.now())))
    cancelled.cancel()
    clock.advance(0.0019)
    assert fired == [("a", 0.001)]
    clock.advance_to(0.01)
    assert fired == [("a", 0.001), ("b", 0.002), ("c", 0.002)]
    assert clock.now() == pytest.approx(0.01)


def test_sim_clock_periodic_timer_does_not_drift_over_a_million_periods() -> None:
    """Integer-nanosecond time: start + k*period is exact, unlike summing 0.001 s floats."""
    clock = SimClock()
    period_ns = 1_000_000
    count = 0

    def tick(k: int) -> None:
        nonlocal count
        assert clock.now_ns() == k * period_ns
        count += 1
        if k < 1_000_000:
            clock.call_at_ns((k + 1) * period_ns, tick, k + 1)

    clock.call_at_ns(0, tick, 0)
    clock.run_until_idle()
    assert count == 1_000_001
    assert clock.now_ns() == 1000 * NS_PER_S


def test_sim_clock_cannot_go_back() -> None:
    clock = SimClock(start_s=1.0)
    with pytest.raises(ValueError, match="back in time"):
        clock.advance_to(0.5)


def test_sim_clock_runs_asyncio_on_simulated_time() -> None:
    """asyncio.sleep, wait_for timeouts and clock timers agree, and cost no wall time."""
    clock = SimClock()
    log: list[tuple[str, int]] = []

    async def worker(name: str, period_s: float, n: int) -> None:
        for _ in range(n):
            await asyncio.sleep(period_s)
            log.append((name, clock.now_ns()))

    async def main() -> str:
        clock.call_at(0.0025, lambda: log.append(("timer", clock.now_ns())))
        await asyncio.gather(worker("fast", 0.001, 3), worker("slow", 0.002, 2))
        await clock.sleep_until(10.0)
        try:
            await asyncio.wait_for(asyncio.Event().wait(), timeout=3600.0)
        except TimeoutError:
            return "timed out"
        return "no"

    assert clock.run(main()) == "timed out"
    assert sorted(log) == sorted(
        [("fast", 1_000_000), ("fast", 2_000_000), ("slow", 2_000_000),
         ("timer", 2_500_000), ("fast", 3_000_000), ("slow", 4_000_000)]
    )
    assert [t for _, t in log] == sorted(t for _, t in log)
    assert clock.now() == pytest.approx(3610.0)


def test_sim_clock_asyncio_run_is_deterministic() -> None:
    def run_once() -> list[int]:
        clock = SimClock()
        stamps: list[int] = []

        async def main() -> None:
            async def jittery(offset: float) -> None:
                for _ in range(50):
                    await clock.sleep(0.001 + offset)
                    stamps.append(clock.now_ns())

            await asyncio.gather(jittery(0.0), jittery(0.00037), jittery(0.00011))

        clock.run(main())
        return stamps

    assert run_once() == run_once()


def test_wall_clock_sleep_until_is_not_early() -> None:
    clock = WallClock()

    async def main() -> list[int]:
        lates = []
        for _ in range(5):
            target = clock.now_ns() + 2_000_000
            await clock.sleep_until_ns(target)
            lates.append(clock.now_ns() - target)
        return lates

    lates = asyncio.run(main())
    assert all(late >= 0 for late in lates)


def test_sim_clock_quiet_through_ns_inside_an_advance() -> None:
    """quiet_through_ns: true only inside an advance that reaches the instant with no timer due first."""
    clock = SimClock()
    answers: list[bool] = []

    def probe() -> None:
        answers.extend([clock.quiet_through_ns(5_000), clock.quiet_through_ns(7_000),
                        clock.quiet_through_ns(20_000)])

    clock.call_at_ns(1_000, probe)
    clock.call_at_ns(7_000, lambda: None)  # due at 7 us: the span up to it is not quiet
    clock.advance_to_ns(10_000)
    # 5 us: nothing due before it; 7 us: a timer is due then; 20 us: past the advance's end
    assert answers == [True, False, False]
    assert not clock.quiet_through_ns(10_000 + 1)  # between advances nothing is known
