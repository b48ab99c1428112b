"""The master's supervision of the network and of the gantry, found missing by the fault campaign
(issue 20): each fault here used to let the machine move on.

* A drive cut off the bus (killed, bus-off, its TPDOs dropped) was noticed only by the heartbeat
  consumer (0x1016: 150 ms on the default gantry); SYNC-driven TPDO1s (transmission type 1,
  CiA 301 7.2.2.2) are due every cycle, so ``[bus] missing_tpdo_cycles`` in a row without one is
  a fault now.
* ``[gantry] max_skew_m`` was never checked: the beam could rack beyond it.
* The master's own CAN controller going bus-off (ISO 11898-1 12.1.4) went unnoticed.
* After a communication error a drive goes pre-operational (0x1029:1 = 0, CiA 301 7.5.2.32);
  the master's fault reset starts the nodes again (NMT start) before it resets the drives.
"""

from __future__ import annotations

import tomllib
from typing import Any

import pytest

from emulator.bench import make_bench
from emulator.machine_file import parse_machine
from fieldbus.can.confinement import ErrorKind
from fieldbus.cia301.nmt import NmtState
from fieldbus.faults.link import FaultInjector
from fieldbus.faults.rules import IdFilter
from master.commands import MachineState
from master.config import ConfigError, default_config_path, parse_config, replace_in
from master.machine import MachineFault


def machine_data(**changes: Any) -> dict[str, Any]:
    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):  # home on the spot: short sessions
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
    for dotted, value in changes.items():
        data = replace_in(data, dotted, value)
    return data


def homed_bench(**changes: Any):  # type: ignore[no-untyped-def]
    bench = make_bench(parse_machine(machine_data(**changes), "test"))
    bench.bring_up()
    return bench


def fault_time(bench) -> float:  # type: ignore[no-untyped-def]
    return next(t for t, text in bench.master._events if text.startswith("FAULT"))


@pytest.mark.parametrize("cycles", [3, 10])
def test_a_drive_killed_mid_move_is_a_fault_after_missing_tpdo_cycles(cycles: int) -> None:
    bench = homed_bench(**{"bus.missing_tpdo_cycles": cycles})
    killed: list[float] = []

    def kill() -> None:
        killed.append(bench.clock.now())
        bench.net.port("Y").kill()

    fault = bench.move_with_fault({"X1": 0.3, "Y": 0.2}, kill, after_s=0.15)
    assert str(fault) == f"no TPDO1 from Y for {cycles} cycles"
    latency_s = fault_time(bench) - killed[0]
    cycle_s = bench.config.cycle_s
    # the kill falls somewhere in a cycle; the count starts at the first step without its TPDO
    assert (cycles - 1) * cycle_s < latency_s <= (cycles + 1) * cycle_s, latency_s
    assert latency_s < 0.150  # long before the heartbeat consumer time of the master (3 x 50 ms)


def test_late_tpdos_are_no_fault() -> None:
    """Every TPDO1 of Y sent 0.45 ms late: past the master's step at half the cycle (a jittered SYNC on
    a loaded bus does that), yet each comes before the next SYNC: late, not lost, no fault."""
    bench = homed_bench()
    injector = FaultInjector(seed=4).install(bench.net)
    m = bench.master

    async def session() -> None:
        injector.delay(IdFilter(frozenset({0x183})), delay_s=450e-6, start_s=bench.clock.now())
        await m.move({"X1": 0.2, "Y": 0.2})

    bench.run(session())
    assert m.state is MachineState.OPERATIONAL
    assert m.stats.late_tpdos > 300  # about every cycle of the move


@pytest.mark.parametrize("value", [0, 1001, "3", 2.5])
def test_missing_tpdo_cycles_bad_value_names_the_key(value: object) -> None:
    with pytest.raises(ConfigError, match=r"^bus\.missing_tpdo_cycles: "):
        parse_config(machine_data(**{"bus.missing_tpdo_cycles": value}))


def test_gantry_skew_beyond_max_skew_m_is_a_fault() -> None:
    """The same move: within the default 0.5 mm no fault; with max_skew_m below the offset the
    co-ordinated scheme leaves during the move (a few µm), the master faults on it."""
    ok = homed_bench()

    async def move(bench) -> None:  # type: ignore[no-untyped-def]
        await bench.master.move({"X1": 0.3, "Y": 0.2})

    ok.run(move(ok))
    offset_peak = ok.master.figures()["inter_axis_offset_peak_m"]
    assert ok.master.state is MachineState.OPERATIONAL and 0 < offset_peak < 0.5e-3

    tight = homed_bench(**{"gantry.max_skew_m": offset_peak / 2})
    with pytest.raises(MachineFault, match=r"^gantry skew X1-X2 "):
        tight.run(move(tight))
    assert tight.master.state is MachineState.FAULT


def test_the_master_stops_when_its_own_controller_goes_bus_off() -> None:
    bench = homed_bench()
    injector = FaultInjector(seed=3).install(bench.net)

    def errors() -> None:
        t = bench.clock.now()
        injector.inject_error(ErrorKind.BIT, sender="master", start_s=t, stop_s=t + 0.05)

    fault = bench.move_with_fault({"X1": 0.3}, errors, after_s=0.1)
    assert bench.net.port("master").counters.bus_off_count >= 1
    assert str(fault) == "the master's CAN controller is bus-off"


def test_reset_starts_the_nodes_a_communication_error_took_pre_operational() -> None:
    """The master frozen for 300 ms: the drives' consumers of its heartbeat (200 ms) time out,
    each drive faults and goes pre-operational (0x1029:1 = 0); the reset brings them back."""
    bench = homed_bench()
    m = bench.master
    port = bench.net.port("master")

    async def session() -> None:
        port.freeze()
        await bench.clock.sleep(0.3)
        port.thaw()
        await bench.clock.sleep(0.05)
        assert all(d.device.state is NmtState.PRE_OPERATIONAL for d in bench.drives.values())
        assert m.state is MachineState.FAULT
        await m.reset()
        await m.move({"X1": 0.1})

    bench.run(session())
    assert all(d.device.state is NmtState.OPERATIONAL for d in bench.drives.values())
    assert m.state is MachineState.OPERATIONAL
