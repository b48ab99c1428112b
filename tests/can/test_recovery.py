"""The link layer's recovery, seen from the application (ISO 11898-1 retransmission, CiA 301 timeouts).

With 1 % of all frames corrupted at random, the whole master session still works:
every SDO transfer completes (or ends in a CiA 301 timeout abort), the cyclic
control keeps going, and nothing is silently lost: every frame a node sent is either
delivered or marked as errored in the bus's event stream (and so in the trace).
A node driven to bus-off by transmit errors disappears from the network; the master
notices it by its missing TPDO1 (``[bus] missing_tpdo_cycles``, long before the heartbeat
consumer would), and stops the machine.
"""

from __future__ import annotations

import tomllib
from collections import Counter

from emulator.bench import make_bench
from fieldbus.can.confinement import ErrorKind, ErrorState
from fieldbus.can.link import BusEvent, BusEventKind
from fieldbus.faults.link import FaultInjector
from fieldbus.faults.rules import IdFilter
from master.commands import MachineState
from master.config import default_config_path, parse_config, replace_in


def quick_config():  # type: ignore[no-untyped-def]
    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
    return parse_config(data, "recovery test")


def test_one_percent_corrupted_frames_nothing_lost_and_the_machine_still_works() -> None:
    bench = make_bench(quick_config())
    injector = FaultInjector(seed=11).install(bench.net)
    injector.corrupt(IdFilter(), probability=0.01)
    sent: Counter[tuple[int, bytes]] = Counter()
    outcome: Counter[tuple[int, bytes]] = Counter()
    for port in bench.net.ports:
        port.add_tx_listener(lambda msg: sent.update([(msg.arbitration_id, bytes(msg.data))]))
    errors = 0

    def monitor(ev: BusEvent) -> None:
        nonlocal errors
        if ev.kind is BusEventKind.FRAME and ev.original is not None:
            outcome[(ev.original.arbitration_id, bytes(ev.original.data))] += 1
        elif ev.kind is BusEventKind.ERROR_FRAME:
            errors += 1

    bench.net.add_monitor(monitor)
    m = bench.master

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        await m.move({"X1": 0.2, "Y": 0.1})

    bench.run(session())
    assert m.state is MachineState.OPERATIONAL and m.homed
    frames = sum(sent.values())
    assert errors >= 0.005 * frames  # the faults really happened: about 1 % of frames, as error frames
    # every frame that a transmitter saw confirmed was delivered to the receivers exactly once
    assert sent == outcome
    assert m.stats.cycles > 500 and m.figures()["following_error_peak_m"]["X1"] < 3e-4  # type: ignore[index]


def test_a_node_driven_bus_off_is_seen_by_heartbeat_loss_and_the_machine_stops() -> None:
    """TEC +8 per transmit error: 32 errors take X2 past 255 to bus-off; its heartbeat stops."""
    bench = make_bench(quick_config())
    m = bench.master
    injector = FaultInjector(seed=3).install(bench.net)
    states: list[str] = []
    bench.net.add_monitor(lambda ev: states.append(ev.text) if ev.kind is BusEventKind.STATE
                          and ev.port == "X2" else None)

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        t = bench.clock.now()
        injector.inject_error(ErrorKind.BIT, sender="X2", start_s=t + 0.01, stop_s=t + 0.2)
        await bench.clock.sleep(0.5)

    bench.run(session())
    assert any(f"-> {ErrorState.BUS_OFF.value} " in text for text in states), states
    assert m.state is MachineState.FAULT
    # (the heartbeat consumer, 150 ms, would have noticed too; the TPDO supervision is first)
    assert m.fault_reason.startswith("no TPDO1 from X2"), m.fault_reason
    assert all(abs(d.sim.truth().motor_velocity_m_s) < 1e-3 for d in bench.drives.values())


def test_every_injected_fault_is_recorded_in_the_trace(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Corruptions show as error frames on the wire; a silent drop and a delay as fault markers."""
    import can

    from fieldbus.trace.can_trace import CandumpTrace

    log = tmp_path / "faults.log"
    trace = CandumpTrace(log)
    bench = make_bench(quick_config(), traces=[trace])
    injector = FaultInjector(seed=5).install(bench.net)
    rules = [injector.corrupt(IdFilter.of(0x080), max_count=3),
             injector.silent_drop(IdFilter.of(0x181), max_count=2),
             injector.delay(IdFilter.of(0x182), delay_s=0.0002, max_count=2)]
    m = bench.master

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.wait_for_cycles(20)

    bench.run(session())
    trace.close()
    errors = [msg for msg in can.CanutilsLogReader(str(log)) if msg.is_error_frame]
    assert [r.count for r in rules] == [3, 2, 2]
    assert len(errors) >= 7  # each injected fault left an error frame or a fault marker
