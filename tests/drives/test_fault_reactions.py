"""CiA 402 fault reactions of the drive node: the right EMCY code, the fault state, a real stop.

Each fault the drive detects is signalled by EMCY (CiA 301, 7.2.7) with its code, takes
transition 13 to FAULT REACTION ACTIVE and, once the axis has stopped by the fault
reaction (0x605E = 2: quick-stop ramp 0x6085), transition 14 to FAULT. The stop is checked
in the plant: the distance from the fault to standstill is at most v^2 / (2 a_qs) plus
what the loops need to start braking.
"""

from __future__ import annotations

import asyncio
import struct

import pytest

from drives.axis_sim import ServoAxisConfig
from drives.node import DriveConfig
from drives.plant.effects import CoulombFriction, ViscousFriction
from fieldbus.cia301.service import frame
from fieldbus.cia402.pds import PdsState
from tests.drives.drive_harness import CYCLE_NS, Harness


def _qs_decel(h: Harness) -> float:
    return h.drive.od.get(0x6085) / h.drive.cpm


def _stop_and_check(h: Harness, code: int) -> None:
    """From the fault: FAULT REACTION ACTIVE, EMCY code, then standstill within the ramp, then FAULT."""
    v0, x0 = h.velocity(), h.position()
    assert code in h.emcy_codes(), [hex(c) for c in h.emcy_codes()]
    assert h.drive.state in (PdsState.FAULT_REACTION_ACTIVE, PdsState.FAULT)
    assert h.drive.od.get(0x603F) == code
    h.run(1.0)
    assert h.drive.state is PdsState.FAULT
    assert abs(h.velocity()) < 1e-3
    a = _qs_decel(h)
    assert abs(h.position() - x0) <= v0 * v0 / (2 * a) + abs(v0) * 0.01 + 1e-4
    assert h.drive.sm.transitions[-2:] == [13, 14]


def test_following_error_beyond_0x6065_for_0x6066_gives_emcy_0x8611() -> None:
    h = Harness()
    h.enable(8)  # csp
    h.drive.od.find(0x6065).set(500)  # counts
    h.drive.od.find(0x6066).set(5)  # ms
    start = h.drive.od.get(0x6064)
    h.drive.od.find(0x607A).set(start + 200_000)  # a 40 mm step
    h.run(0.02)
    _stop_and_check(h, 0x8611)


@pytest.mark.parametrize("fast", [True, False], ids=["fast-path", "full-path"])
def test_the_window_judges_the_following_error_actual_value_not_a_cycles_travel(
        fast: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """CiA 402-2 0x6065/0x60F4: the following error is demand minus feedback at one position-loop
    sample, as 0x60F4 publishes it. The book's stage (master/machines/pmlm.toml: 1 ms cycle and
    position loop, 1 mm window) moved at its own velocity limit of 1 m/s: 0x60F4 stays within a
    few hundred um, while the demand held over the loop's period and the position at the cycle's
    end lie a cycle's travel (1 mm) apart. Judged on that pair, the drive faulted (0x8611) with
    the axis following; judged on 0x60F4 the move completes, on the fast and on the full path."""
    from drives.node import DriveNode
    from emulator.bench import make_bench
    from emulator.machine_file import load_machine
    from master.config import shipped_machine_path

    monkeypatch.setattr(DriveNode, "cyclic_fast_path", fast)
    bench = make_bench(load_machine(shipped_machine_path("pmlm.toml")))
    m = bench.master
    drive = bench.drives["X"]
    errors: list[int] = []
    speeds: list[float] = []

    async def move() -> None:
        task = asyncio.ensure_future(m.move({"X": 0.2}))  # at the file's 1 m/s and 20 m/s^2
        while not task.done():
            await bench.clock.sleep(0.001)
            errors.append(abs(drive.od.get(0x60F4)))
            speeds.append(abs(drive.sim.truth().motor_velocity_m_s))
        await task

    bench.bring_up()
    bench.run(move())
    assert drive.state is PdsState.OPERATION_ENABLED
    assert max(speeds) > 0.95  # at the limit: a cycle's travel is 0.95 mm and more
    assert 0 < max(errors) < 0.5 * drive.od.get(0x6065)  # 0x60F4 within half the window


def test_hardware_limit_switch_in_the_direction_of_travel_gives_emcy_0xff01() -> None:
    h = Harness(DriveConfig(start_position_m=0.45))  # positive limit switch at 0.5 m
    h.enable(9)  # csv
    h.drive.od.find(0x60FF).set(round(0.2 * h.drive.cpm))  # 0.2 m/s towards it
    for _ in range(1000):
        h.run(0.001)
        if h.drive.state is not PdsState.OPERATION_ENABLED:
            break
    assert h.position() >= 0.5
    _stop_and_check(h, 0xFF01)


def test_sustained_over_current_beyond_the_i2t_budget_gives_emcy_0x2310() -> None:
    """Peak current held (cst at the current limit against heavy viscous load) exhausts I2t."""
    axis = ServoAxisConfig(effects=(CoulombFriction(fc_n=20.0), ViscousFriction(fv_n_s_m=1.0e5)))
    h = Harness(DriveConfig(axis=axis))
    h.enable(10)  # cst
    h.drive.od.find(0x6071).set(3000)  # per mille of rated torque: the 9 A peak
    for _ in range(60):
        h.run(0.1)
        if h.drive.state is not PdsState.OPERATION_ENABLED:
            break
    _stop_and_check(h, 0x2310)


def test_rpdo_deadline_0x1400_05_expired_gives_emcy_0x8250() -> None:
    h = Harness()
    od = h.drive.od
    od.find(0x1400, 5).set(20)  # RPDO1 event timer (deadline monitoring), ms
    h.enable(8)
    rpdo = frame(0x204, struct.pack("<Hih", 0x0F, od.get(0x6064), 0))
    h.run(0.05, each=lambda hh: hh.feed(rpdo))  # RPDOs arrive every cycle ...
    assert h.drive.state is PdsState.OPERATION_ENABLED
    h.run(0.05)  # ... then stop
    _stop_and_check(h, 0x8250)


def test_heartbeat_consumer_timeout_of_the_master_gives_emcy_0x8130() -> None:
    h = Harness(DriveConfig(master_heartbeat=(0x7F, 50)))
    h.enable(8)
    heartbeat = frame(0x77F, b"\x05")
    h.run(0.2, each=lambda hh: hh.feed(heartbeat) if hh.t_ns // CYCLE_NS % 20 == 0 else None)
    assert h.drive.state is PdsState.OPERATION_ENABLED
    h.run(0.2)
    _stop_and_check(h, 0x8130)


def test_sync_loss_is_a_fault_when_watched() -> None:
    h = Harness(DriveConfig(sync_loss_periods=3))
    h.drive.od.find(0x1006).set(1000)  # communication cycle period, us
    h.enable(8)
    h.run(0.05)
    assert h.drive.state is PdsState.OPERATION_ENABLED
    h.run(0.05, sync=False)
    _stop_and_check(h, 0xFF03)


def test_fault_reset_clears_0x603f_and_sends_the_emcy_error_reset() -> None:
    """Transition 15 on the rising edge of controlword bit 7; EMCY 0x0000 follows."""
    h = Harness()
    h.enable(8)
    h.drive.od.find(0x6065).set(10)
    h.drive.od.find(0x6066).set(0)
    h.drive.od.find(0x607A).set(h.drive.od.get(0x6064) + 100_000)
    h.run(1.0)
    assert h.drive.state is PdsState.FAULT
    h.drive.od.find(0x607A).set(h.drive.od.get(0x6064))
    h.drive.od.find(0x6040).set(0x00)
    h.drive.od.find(0x6040).set(0x80)
    h.run(0.01)
    assert h.drive.state is PdsState.SWITCH_ON_DISABLED
    assert h.drive.od.get(0x603F) == 0
    assert h.emcy_codes()[-1] == 0x0000
