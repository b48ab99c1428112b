"""A stop ramp ends at the motor's standstill, and a csp drive cut off from its set-points
ramps down instead of stopping dead: the two faults behind the gantry's too-long stops in the
fault campaign (issue 20).

* CiA 402-2 quick stop, 0x605A = 2: "slow down on quick stop ramp and transit into switch on
  disabled" (transition 12), likewise the fault reaction 0x605E = 2 then transition 14. The
  transition is for a motor that has stopped; the ramp's *demand* reaching zero is not that (the
  axis lags it by the velocity loop's delay). Disabled while still turning, the motor coasts.
* A csp drive holding its last target when the targets stop (its RPDO or SYNC lost, the master
  cut off) stops from speed within a few milliseconds, while its gantry partner ramps down on
  the quick stop the master sends: the beam racks. With ``setpoint_loss_cycles`` it extrapolates
  the target, and that many cycles without one are a fault (EMCY 0x8250): the quick-stop ramp.
"""

from __future__ import annotations

import asyncio
import dataclasses
import struct

from drives.node import DriveConfig
from emulator.bench import make_bench
from fieldbus.cia301.service import frame
from fieldbus.cia402.pds import PdsState
from tests.drives.drive_harness import Harness


def test_quick_stop_disables_the_drive_only_once_the_motor_stands_still() -> None:
    h = Harness()
    h.enable(9)  # csv at 0.3 m/s
    h.drive.od.find(0x60FF).set(round(0.3 * h.drive.cpm))
    for _ in range(200):
        h.cycle()
    h.drive.od.find(0x6040).set(0x02)  # quick stop (transition 11), 0x605A = 2
    assert h.drive.state is PdsState.QUICK_STOP_ACTIVE
    while h.drive.state is PdsState.QUICK_STOP_ACTIVE:
        h.cycle()
        assert h.t_ns < 2_000_000_000
    assert h.drive.state is PdsState.SWITCH_ON_DISABLED  # transition 12
    # at rest when the power stage goes off: no coasting on after it
    assert abs(h.velocity()) < 2e-3, h.velocity()
    at_disable = h.position()
    for _ in range(200):
        h.cycle()
    assert abs(h.position() - at_disable) < 20e-6


def _csp_drive_whose_targets_stop(loss_cycles: int | None) -> tuple[Harness, float, list[tuple[PdsState, float]]]:
    """csp at 0.2 m/s by targets every cycle (RPDO1), then no more targets (SYNC goes on)."""
    h = Harness(DriveConfig(setpoint_loss_cycles=loss_cycles))
    h.enable(8)
    target = int(h.drive.od.get(0x6064))
    step = round(0.2 * h.drive.cpm * 1e-3)  # counts per 1 ms cycle
    for _ in range(300):
        target += step
        h.cycle(frame(0x204, struct.pack("<Hih", 0x0F, target, 0)))
    v0 = h.velocity()
    after: list[tuple[PdsState, float]] = []
    for _ in range(8):
        h.cycle()
        after.append((h.drive.state, h.velocity()))
    return h, v0, after


def test_a_csp_drive_without_targets_extrapolates_then_faults_on_its_quick_stop_ramp() -> None:
    h, v0, after = _csp_drive_whose_targets_stop(4)
    assert abs(v0 - 0.2) < 0.01
    # (the first cycle after takes the last target, at its SYNC) then three cycles without
    # one: still enabled, still at speed (the target extrapolated at its last rate)
    assert all(s is PdsState.OPERATION_ENABLED and abs(v - v0) < 0.01 for s, v in after[:4]), after
    # the fourth without a target: the fault (EMCY 0x8250, RPDO timeout) and its quick-stop ramp
    assert after[4][0] is PdsState.FAULT_REACTION_ACTIVE, after
    assert 0x8250 in h.emcy_codes()
    for _ in range(300):
        h.cycle()
    assert h.drive.state is PdsState.FAULT and abs(h.velocity()) < 2e-3


def test_without_set_point_loss_supervision_the_drive_stops_dead_at_its_last_target() -> None:
    """The contrast (``setpoint_loss_cycles=None``): the position loop pulls the axis back to its
    last target at once, the speed collapsing by the loop's time constant (20 Hz: 8 ms)."""
    h, v0, after = _csp_drive_whose_targets_stop(None)
    assert all(s is PdsState.OPERATION_ENABLED for s, _ in after)
    assert abs(after[3][1]) < 0.75 * abs(v0) and abs(after[7][1]) < 0.35 * abs(v0), after


def _gantry_skew_when_x2_is_cut_off(setpoint_loss: bool) -> float:
    """The default gantry at speed, X2's node killed: the largest |x1 - x2| (plant truth) until
    both carriages are at rest."""
    bench = make_bench()
    if not setpoint_loss:
        for d in bench.drives.values():
            d.config = dataclasses.replace(d.config, setpoint_loss_cycles=None)
    m = bench.master
    peak = [0.0]

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        move = asyncio.ensure_future(m.move({"X1": 0.6}))
        await bench.clock.sleep(0.8)  # at 0.5 m/s
        bench.net.port("X2").kill()
        for _ in range(300):
            await bench.clock.sleep(0.001)
            peak[0] = max(peak[0], abs(bench.truth_m("X1") - bench.truth_m("X2")))
        try:
            await move
        except Exception:
            pass

    bench.run(session())
    return peak[0]


def test_a_gantry_carriage_cut_off_at_speed_ramps_down_with_its_partner() -> None:
    with_loss = _gantry_skew_when_x2_is_cut_off(True)
    held = _gantry_skew_when_x2_is_cut_off(False)
    # the squareness left from homing (home_skew_m 0.4 mm, corrected in the master's frames)
    # is in the plant's truth; the racking of the stop comes on top of it
    assert held > with_loss + 1e-3, (held, with_loss)
