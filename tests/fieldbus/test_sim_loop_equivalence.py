"""The simulated-time event loop fires, in one pass, the timers that wake nothing in asyncio
(``fieldbus.clock._SimSelector``): an optimisation of the cyclic path, held here to the
reference (one timer per pass of the loop, ``SimClock.batch_timers = False``). Equivalence is
the contract: the same frames at the same instants with the same data, the same figures, on
both buses, with a fault and with a PDO remapped mid-run (CiA 301 7.2.2.4), and coroutines
woken at the very instant and in the very order they would be.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from emulator.bench import Bench, make_bench
from fieldbus.clock import SimClock
from fieldbus.trace.pcap import EthercatPcapTrace
from master.config import BusConfig, MachineConfig, default_config_path, parse_config, replace_in
from master.machine import MachineFault

MOVE = {"X1": 0.12, "Y": 0.06}


def _gantry_homed_in_place() -> MachineConfig:
    """The default gantry, homed where it stands (method 37): the boot, the SDO configuration
    and the gantry's squaring as ever, a second of simulated time less per run."""
    import tomllib

    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
    return parse_config(data, "default gantry, homing 37")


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


def _session(bench: Bench, scenario: Callable[[Bench], Any]) -> Any:
    m = bench.master

    async def session() -> Any:
        await m.boot()
        await m.enable()
        await m.home()
        return await scenario(bench)

    return bench.run(session())


async def _plain_move(bench: Bench) -> dict[str, Any]:
    await bench.master.move(MOVE)
    return bench.master.figures()


async def _remap_while_moving(bench: Bench) -> dict[str, Any]:
    """TPDO2 of X2 remapped (torque and current actual, SYNC-driven) while the machine moves."""
    m = bench.master
    node = m.axes["X2"].node_id
    move = asyncio.ensure_future(m.move(MOVE))
    await bench.clock.sleep(0.05)
    await m.net.configure_pdo(node, "tpdo", 2, [(0x6077, 0, 16), (0x6078, 0, 16)], transmission_type=1)
    await move
    await m.move({"X1": 0.05, "Y": 0.02})
    return m.figures()


async def _fault(bench: Bench) -> str:
    m = bench.master
    move = asyncio.ensure_future(m.move(MOVE))
    await bench.clock.sleep(0.1)
    bench.net.port("X2").kill("unplugged")  # type: ignore[union-attr]
    try:
        await move
    except MachineFault as exc:  # the machine's fault reaction
        await bench.clock.sleep(0.5)
        return str(exc)
    raise AssertionError("no fault")


def _can_run(scenario: Callable[[Bench], Any]) -> tuple[list[tuple[float, int, bytes]], Any]:
    bench = make_bench(_gantry_homed_in_place(), record_frames=True)
    out = _session(bench, scenario)
    frames = [(t, msg.arbitration_id, bytes(msg.data)) for t, msg in bench.frames]
    return frames, out


@pytest.mark.parametrize("scenario", [_plain_move, _remap_while_moving, _fault],
                         ids=["move", "remap", "fault"])
def test_can_bus_frames_and_figures_are_the_references(scenario: Callable[[Bench], Any],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(SimClock, "batch_timers", False)
    frames_ref, out_ref = _can_run(scenario)
    monkeypatch.setattr(SimClock, "batch_timers", True)
    frames, out = _can_run(scenario)
    assert len(frames_ref) > 1000
    assert frames == frames_ref
    assert out == out_ref
    if scenario is _remap_while_moving:  # the remapped TPDO2 of X2 is on the bus, 4 bytes
        node = next(a.node_id for a in _gantry_homed_in_place().axes if a.name == "X2")
        assert any(cid == 0x280 + node and len(data) == 4 for _, cid, data in frames)


def _ethercat_run(path: Path) -> Any:
    config = dataclasses.replace(_gantry_homed_in_place(), bus=BusConfig("ethercat", bitrate=100_000_000))
    trace = EthercatPcapTrace(path)
    bench = make_bench(config, traces=[trace])
    try:
        return _session(bench, _plain_move)
    finally:
        trace.close()


def test_ethercat_line_is_the_references(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(SimClock, "batch_timers", False)
    out_ref = _ethercat_run(tmp_path / "ref.pcap")
    monkeypatch.setattr(SimClock, "batch_timers", True)
    out = _ethercat_run(tmp_path / "new.pcap")
    assert out == out_ref
    ref, new = (tmp_path / "ref.pcap").read_bytes(), (tmp_path / "new.pcap").read_bytes()
    assert len(ref) > 100_000
    assert new == ref
