"""The master against emulated CiA 402 drives on the simulated CAN bus (CiA 301 + CiA 402).

Boot and configuration are checked frame by frame; homing and gantry squaring
for repeatability; faults for a controlled stop of every axis and a latched
FAULT that needs a reset. Figures of merit are asserted only as orderings.
"""

from __future__ import annotations

import asyncio
import random
import struct
from typing import Any

import pytest

from emulator.bench import Bench, make_bench
from emulator.machine_file import parse_machine
from fieldbus.cia301.emcy import EmcyCode
from fieldbus.cia402.pds import PdsState
from master.commands import CommandError, MachineState
from master.config import default_config, default_config_path, replace_in
from master.machine import MachineFault, MotionStopped

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]


def config_with(**changes: Any):  # type: ignore[no-untyped-def]
    data = tomllib.loads(default_config_path().read_text())
    for dotted, value in changes.items():
        data = replace_in(data, dotted.replace("__", "."), value)
    return parse_machine(data, "test")


def fast_homing_config():  # type: ignore[no-untyped-def]
    """The default gantry with quicker homing searches (the method and switches unchanged)."""
    changes: dict[str, Any] = {}
    for axis in ("X1", "X2", "Y"):
        changes[f"axes__{axis}__homing__speed_switch_m_s"] = 0.05
        changes[f"axes__{axis}__homing__speed_zero_m_s"] = 0.004
        changes[f"axes__{axis}__homing__acceleration_m_s2"] = 2.0
    return config_with(**changes)


def sdo_downloads(bench: Bench, node_id: int) -> list[tuple[int, int, bytes, int]]:
    """(index, sub, data, answer command byte) of every expedited SDO download to a node, in order."""
    out = []
    pending: tuple[int, int, bytes] | None = None
    for _, msg in bench.frames:
        data = bytes(msg.data)
        if msg.arbitration_id == 0x600 + node_id and data[0] & 0xE0 == 0x20:
            n = (data[0] >> 2) & 3 if data[0] & 0x01 else 0
            pending = (data[2] << 8 | data[1], data[3], data[4:8 - n])
        elif msg.arbitration_id == 0x580 + node_id and pending is not None:
            out.append((*pending, data[0]))
            pending = None
    return out


def test_boot_resets_configures_each_drive_by_sdo_then_starts_the_network() -> None:
    """NMT reset node, boot-ups (CiA 301 7.2.8.3.2.3), SDO configuration in order, PDO re-mapping
    by the CiA 301 procedure (7.2.2.4), NMT start; every SDO answered with 0x60 (download ok)."""
    bench = make_bench(record_frames=True)

    async def boot() -> None:
        await bench.master.boot()
        await bench.master.wait_for_cycles(3)

    bench.run(boot())
    frames = [(m.arbitration_id, bytes(m.data)) for _, m in bench.frames]
    assert (0x000, b"\x81\x00") in frames
    reset_at = frames.index((0x000, b"\x81\x00"))
    first_boot = {n: next(i for i, f in enumerate(frames) if i > reset_at and f == (0x700 + n, b"\x00"))
                  for n in (1, 2, 3)}
    start_at = frames.index((0x000, b"\x01\x00"))
    assert start_at > max(first_boot.values())  # NMT start only after every node has booted
    for n, i in first_boot.items():  # and each node is configured only after its boot-up
        assert next(j for j, f in enumerate(frames) if f[0] == 0x600 + n) > i
    cpm = 1e6
    for axis in bench.config.axes:
        writes = sdo_downloads(bench, axis.node_id)
        assert all(answer == 0x60 for *_, answer in writes), writes
        order = [(i, s) for i, s, _, _ in writes]
        assert order[:6] == [(0x1017, 0), (0x1016, 1), (0x6060, 0), (0x6065, 0), (0x6066, 0), (0x607D, 1)]
        values = {(i, s): d for i, s, d, _ in writes}
        assert struct.unpack("<H", values[(0x1017, 0)])[0] == 50
        assert struct.unpack("<I", values[(0x1016, 1)])[0] == (0x7F << 16) | 200
        assert struct.unpack("<b", values[(0x6060, 0)])[0] == 8  # cyclic synchronous position
        assert struct.unpack("<I", values[(0x6065, 0)])[0] == round(axis.limits.following_error_window_m * cpm)
        assert struct.unpack("<b", values[(0x6098, 0)])[0] == axis.homing.method
        # RPDO1 re-mapping: invalidate, count 0, three entries, count 3, SYNC type, valid
        rpdo = [(i, s, d) for i, s, d, _ in writes if i in (0x1400, 0x1600)]
        n = axis.node_id
        assert rpdo == [
            (0x1400, 1, struct.pack("<I", 0x80000200 + n)), (0x1600, 0, b"\x00"),
            (0x1600, 1, struct.pack("<I", 0x60400010)), (0x1600, 2, struct.pack("<I", 0x607A0020)),
            (0x1600, 3, struct.pack("<I", 0x60B20010)), (0x1600, 0, b"\x03"),
            (0x1400, 2, b"\x01"), (0x1400, 1, struct.pack("<I", 0x200 + n)),
        ]
    for drive in bench.drives.values():
        assert drive.device.state.name == "OPERATIONAL"


def test_cycle_sends_sync_then_one_rpdo_per_axis_and_collects_every_tpdo() -> None:
    bench = make_bench(record_frames=True)
    m = bench.master

    async def run() -> None:
        await m.boot()
        await m.enable()
        bench.frames.clear()
        await m.wait_for_cycles(100)

    bench.run(run())
    ids = [msg.arbitration_id for _, msg in bench.frames]
    syncs = ids.count(0x080)
    assert syncs >= 100
    for n in (1, 2, 3):
        assert abs(ids.count(0x200 + n) - syncs) <= 1 and abs(ids.count(0x180 + n) - syncs) <= 1
    assert m.stats.overruns == 0
    assert all(ax.state is PdsState.OPERATION_ENABLED for ax in m.axes.values())


def test_motion_is_refused_until_the_machine_is_homed() -> None:
    bench = make_bench()
    m = bench.master

    async def run() -> None:
        await m.boot()
        await m.enable()
        with pytest.raises(CommandError, match="not homed"):
            await m.move({"X1": 0.2})

    bench.run(run())


def _home(bench: Bench) -> None:
    bench.bring_up()


def test_homing_of_every_axis_and_gantry_squaring_is_repeatable_to_one_count() -> None:
    """CiA 402 homing (methods 3 and 1 with index), then squaring corrects the 0.4 mm measured skew;
    over 20 random, skewed start positions the carriages end at the same place to one count."""
    cfg = fast_homing_config()
    rng = random.Random(20261213)
    finals: list[tuple[float, float, float]] = []
    for _ in range(20):
        x1 = rng.uniform(0.012, 0.05)
        starts = {"X1": x1, "X2": x1 + rng.uniform(-0.002, 0.002), "Y": rng.uniform(0.0, 0.03)}
        bench = make_bench(cfg, start_positions_m=starts)
        _home(bench)
        assert bench.master.homed and bench.master.state is MachineState.OPERATIONAL
        # where each axis's homed zero lies physically: true position minus what 0x6064 reads
        finals.append(tuple(bench.truth_m(a) - bench.drives[a].position_m() for a in ("X1", "X2", "Y")))
        x1, x2 = bench.truth_m("X1"), bench.truth_m("X2")
        # square: X2's reference sits 0.4 mm further, corrected; the beam's yaw spring preloads
        # the two position loops against each other by a count or two
        assert abs(x1 - x2) <= 3e-6
    count = 1e-6  # 1e6 counts/m; the reading itself is quantised to one count
    for axis in range(3):
        values = [f[axis] for f in finals]
        assert max(values) - min(values) <= count, (axis, min(values), max(values))


def _homed_bench(**kw: Any) -> Bench:
    bench = make_bench(config_with(**{f"axes__{a}__homing__method": 37 for a in ("X1", "X2", "Y")}), **kw)
    _home(bench)
    return bench


def _all_stopped(bench: Bench) -> bool:
    return all(abs(d.sim.truth().motor_velocity_m_s) < 1e-4 for d in bench.drives.values())


def _assert_stopped_in_fault(bench: Bench) -> None:
    m = bench.master
    assert m.state is MachineState.FAULT
    assert _all_stopped(bench)
    assert all(d.state is not PdsState.OPERATION_ENABLED for d in bench.drives.values())

    async def refused() -> None:
        with pytest.raises(CommandError, match="reset first"):
            await m.move({"X1": 0.1})
        positions = {n: bench.truth_m(n) for n in bench.drives}
        await bench.clock.sleep(0.2)
        assert {n: bench.truth_m(n) for n in bench.drives} == pytest.approx(positions, abs=1e-7)
        await m.reset()
        assert m.state is MachineState.OPERATIONAL
        assert all(d.state is PdsState.OPERATION_ENABLED for d in bench.drives.values())

    bench.run(refused())


def test_a_drive_emcy_stops_every_axis_and_latches_fault() -> None:
    """A drive fault (EMCY 0x5000, device hardware) reaches the master; all axes quick-stop."""
    bench = _homed_bench()
    drive = bench.drives["Y"]
    bench.move_with_fault({"X1": 0.3, "Y": 0.2},
                    lambda: bench.hosts["Y"].emit(drive.fault(EmcyCode.DEVICE_HARDWARE) or []))
    assert "EMCY 0x5000 from Y" in bench.master.fault_reason
    _assert_stopped_in_fault(bench)


def test_heartbeat_loss_of_a_drive_stops_every_axis() -> None:
    """CiA 301 7.2.8.3.2.2: a consumer timeout of X2's heartbeat is a machine fault."""
    bench = _homed_bench()
    bench.move_with_fault({"X1": 0.3, "Y": 0.2}, lambda: bench.net.port("X2").kill("unplugged"))
    # the master's TPDO supervision ([bus] missing_tpdo_cycles: 3 cycles) notices the unplugged
    # drive before its heartbeat consumer (150 ms) would
    assert bench.master.fault_reason == "no TPDO1 from X2 for 3 cycles"
    bench.net.port("X2").revive()
    m = bench.master
    assert m.state is MachineState.FAULT
    # the unplugged drive lost its master's heartbeat too and stopped itself (EMCY 0x8130)
    assert bench.drives["X2"].state in (PdsState.FAULT, PdsState.SWITCH_ON_DISABLED)
    assert _all_stopped(bench)


def test_limit_switch_in_the_direction_of_travel_is_a_fault() -> None:
    """Y driven past its positive limit switch (software limits off): the drive faults (EMCY 0xFF01)."""
    bench = _homed_bench()
    m = bench.master

    async def run() -> None:
        await m.net.write(3, 0x607D, 1, "<i", 0)
        await m.net.write(3, 0x607D, 2, "<i", 0)
        with pytest.raises(MachineFault):
            await m.move({"Y": 0.515})
        await bench.clock.sleep(1.0)

    bench.run(run())
    assert "0xFF01" in m.fault_reason
    _assert_stopped_in_fault(bench)


def test_following_error_beyond_the_window_is_a_fault() -> None:
    """0x6065 tightened to 2 counts: the drive's following-error fault (EMCY 0x8611) stops the machine."""
    bench = _homed_bench()
    m = bench.master

    async def run() -> None:
        await m.net.write(1, 0x6065, 0, "<I", 2)
        with pytest.raises(MachineFault):
            await m.move({"X1": 0.3})
        await bench.clock.sleep(1.0)

    bench.run(run())
    assert "0x8611" in m.fault_reason
    _assert_stopped_in_fault(bench)


def test_estop_stops_every_axis_within_the_quick_stop_ramp() -> None:
    bench = _homed_bench()
    m = bench.master
    bench.move_with_fault({"X1": 0.3, "Y": 0.2}, m.estop)
    assert m.fault_reason == "E-stop"
    _assert_stopped_in_fault(bench)


def test_a_stop_brakes_the_move_and_returns_with_every_axis_at_rest() -> None:
    """``stop`` mid-move: the master brakes the set-points within the axes' acceleration and jerk
    limits, every drive stays in OPERATION ENABLED (no CiA 402 transition taken), the move's
    caller learns it was stopped, and ``stop`` returns only once every axis is at rest: the
    physical axes (the plant's truth, which the master cannot see) move no more after it."""
    bench = _homed_bench()
    m = bench.master

    async def run() -> None:
        x0 = m.axes["X1"].position_m
        move = asyncio.ensure_future(m.move({"X1": x0 + 0.5, "Y": 0.4}, v_max=0.2))
        await m.wait_cycles(lambda: m.axes["X1"].position_m > x0 + 0.1, 10.0)
        v, x_stop = m.axes["X1"].velocity_m_s, bench.truth_m("X1")
        assert v > 0.1  # cruising
        taken = {n: len(d.sm.transitions) for n, d in bench.drives.items()}
        await m.stop()
        assert m.state is MachineState.OPERATIONAL and m.homed
        with pytest.raises(MotionStopped):
            await move
        assert {n: len(d.sm.transitions) for n, d in bench.drives.items()} == taken
        assert all(d.state is PdsState.OPERATION_ENABLED for d in bench.drives.values())
        # braked at the limits: at most v^2 / (2 a) plus the jerk phase's v a / j, and 50 um of lag
        lim = m.axes["X1"].config.limits
        travel = bench.truth_m("X1") - x_stop
        assert 0.0 < travel < v**2 / (2 * lim.acceleration_m_s2) + v * lim.acceleration_m_s2 / lim.jerk_m_s3 + 50e-6
        at_rest = {n: bench.truth_m(n) for n in bench.drives}
        await bench.clock.sleep(0.3)
        assert {n: bench.truth_m(n) for n in bench.drives} == pytest.approx(at_rest, abs=2e-6)
        await m.move({"X1": x0})  # and the machine moves again

    bench.run(run())


def test_standstill_is_judged_on_fresh_tpdos_only() -> None:
    """A standstill is a fact about the axes: Y cut off the bus mid-move (its TPDO1, CiA 301
    7.2.2, no longer reaches the master) leaves the master's copy of its position frozen while
    the axis still moves, and ten cycles of that stale copy must not pass for standstill."""
    bench = _homed_bench()
    m = bench.master

    async def run() -> None:
        y0 = m.axes["Y"].position_m
        move = asyncio.ensure_future(m.move({"Y": y0 + 0.3}, v_max=0.2))
        await m.wait_cycles(lambda: m.axes["Y"].velocity_m_s > 0.1, 10.0)
        bench.net.port("Y").kill("unplugged")
        with pytest.raises(TimeoutError, match="standstill"):
            await m.wait_standstill(0.05)
        bench.net.port("Y").revive()
        with pytest.raises((MachineFault, MotionStopped)):
            await move

    bench.run(run())


def test_default_machine_fits_the_bus_budget_and_runs_without_overruns() -> None:
    bench = _homed_bench()
    m = bench.master

    async def run() -> None:
        await m.move({"X1": 0.2, "Y": 0.1})

    bench.run(run())
    figures = m.figures()
    assert figures["overruns"] == 0 and figures["homed"] is True
    assert figures["following_error_peak_m"]["X1"] < 200e-6  # type: ignore[index]
    assert default_config().cycle_s == 0.001


def test_feedforward_cuts_the_following_error_at_least_fivefold() -> None:
    """The book's velocity/acceleration feed-forward (plus friction, ripple) against feedback only."""
    from benchmarks.feedforward import ROWS, run_row

    feedback_only = run_row(ROWS[0][1])["following_error_rms_m"]
    all_terms = run_row(ROWS[-1][1])["following_error_rms_m"]
    for axis, rms in feedback_only.items():
        assert all_terms[axis] < rms / 5, (axis, all_terms[axis], rms)


def test_a_configured_input_shaper_shapes_the_axis_set_points() -> None:
    """[axes.Y.shaping] zv at 9.2 Hz: a set-point step reaches the drive as the ZV staircase."""
    from master.axis import Axis

    cfg = config_with(axes__Y__shaping__kind="zv")
    ax = Axis(cfg.axis("Y"), cfg.cycle_s)
    ax.position_counts = 0
    ax.hold()
    ax.target_m = 0.01
    targets = [struct.unpack_from("<i", bytes(ax.rpdo1().data), 2)[0] for _ in range(80)]
    import math

    # amplitudes of ZV: 1/(1+K) and K/(1+K), K = exp(-zeta pi / sqrt(1 - zeta^2))
    kz = math.exp(-0.02 * math.pi / math.sqrt(1 - 0.02**2))
    first = 1 / (1 + kz)
    assert targets[0] == pytest.approx(first * 10_000, abs=2) and targets[-1] == 10_000
    assert targets[40] == pytest.approx(first * 10_000, abs=2)  # before half the 109 ms period
    ax.enable_shaping(False)
    ax.hold()
    ax.target_m = 0.02
    assert struct.unpack_from("<i", bytes(ax.rpdo1().data), 2)[0] == 20_000
