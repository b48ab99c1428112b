"""The simulated-time event loop fires, in one pass, the timers that wake nothing in asyncio
(``fieldbus.clock._SimSelector``): an optimisation of the cyclic path, held here to the
reference (one timer per pass of the loop, ``SimClock.batch_timers = False``). Equivalence is
the contract: the same frames at the same instants with the same data, the same figures, on
both buses, with a fault and with a PDO remapped mid-run (CiA 301 7.2.2.4), and coroutines
woken at the very instant and in the very order they would be.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from fieldbus.clock import SimClock
from tests.fieldbus import equivalence_scenarios as scenarios


def _interleaved() -> tuple[list[tuple[str, int]], int]:
    """Plain timers (some wake a coroutine, most do not), asyncio sleeps and a wait_for."""
    clock = SimClock()
    log: list[tuple[str, int]] = []

    def tick(k: int) -> None:
        log.append((f"tick{k}", clock.now_ns()))
        if k < 40:
            clock.call_at_ns(clock.now_ns() + 37_000 + 1000 * (k % 3), tick, k + 1)

    async def sleeper(name: str, period_s: float, n: int) -> None:
        for _ in range(n):
            await asyncio.sleep(period_s)
            log.append((name, clock.now_ns()))

    async def waker() -> None:
        for _ in range(5):
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            clock.call_later(0.000_111, fut.set_result, None)
            await fut
            log.append(("woken", clock.now_ns()))
            await clock.sleep(0.000_2)
        try:
            await asyncio.wait_for(asyncio.get_running_loop().create_future(), 0.0005)
        except TimeoutError:
            log.append(("timeout", clock.now_ns()))

    async def main() -> None:
        clock.call_at_ns(0, tick, 0)
        await asyncio.gather(sleeper("a", 0.0001, 12), sleeper("b", 0.00025, 5), waker())

    clock.run(main())
    return log, clock.loop_passes


def test_coroutines_wake_at_the_same_instants_in_the_same_order(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(SimClock, "batch_timers", False)
    reference, passes_reference = _interleaved()
    monkeypatch.setattr(SimClock, "batch_timers", True)
    batched, passes_batched = _interleaved()
    assert batched == reference
    assert len(reference) > 60
    # the 41 plain ticks cost no pass of their own
    assert passes_batched < passes_reference - 30


@pytest.mark.parametrize("scenario", scenarios.CAN_SCENARIOS, ids=scenarios.CAN_SCENARIO_IDS)
def test_can_bus_frames_and_figures_are_the_references(scenario: Callable[..., Any],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(SimClock, "batch_timers", False)
    frames_ref, out_ref = scenarios.can_run(scenario)
    monkeypatch.setattr(SimClock, "batch_timers", True)
    frames, out = scenarios.can_run(scenario)
    assert len(frames_ref) > 1000
    assert frames == frames_ref
    assert out == out_ref
    if scenario is scenarios.remap_while_moving:  # the remapped TPDO2 of X2 is on the bus, 4 bytes
        node = next(a.node_id for a in scenarios.gantry_homed_in_place().axes if a.name == "X2")
        assert any(cid == 0x280 + node and len(data) == 4 for _, cid, data in frames)


def test_ethercat_line_is_the_references(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(SimClock, "batch_timers", False)
    out_ref = scenarios.ethercat_run(tmp_path / "ref.pcap")
    monkeypatch.setattr(SimClock, "batch_timers", True)
    out = scenarios.ethercat_run(tmp_path / "new.pcap")
    assert out == out_ref
    ref, new = (tmp_path / "ref.pcap").read_bytes(), (tmp_path / "new.pcap").read_bytes()
    assert len(ref) > 100_000
    assert new == ref
