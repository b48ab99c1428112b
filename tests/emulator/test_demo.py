"""``servonet demo`` runs the default gantry machine and reports its figures of merit."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest
from typer.testing import CliRunner

from cli.app import app

MACHINES = Path(__file__).resolve().parents[2] / "master" / "machines"


def test_demo_writes_the_figures_and_the_trace(tmp_path: Path) -> None:
    out, log = tmp_path / "figures.json", tmp_path / "demo.log"
    result = CliRunner().invoke(app, ["demo", "--quiet", "--json", str(out), "--trace", str(log)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    for key in ("following_error_rms_m", "following_error_peak_m"):
        assert set(figures[key]) == {"X1", "X2", "Y"}
    for key in ("inter_axis_offset_peak_m", "inter_axis_offset_rms_m", "homed", "cycles", "overruns"):
        assert key in figures
    assert figures["homed"] is True and figures["overruns"] == 0 and figures["cycles"] > 1000
    # feed-forward on: the following error stays far inside the 1 mm window
    assert max(figures["following_error_peak_m"].values()) < 100e-6
    assert figures["inter_axis_offset_peak_m"] < 10e-6
    frames = list(can.CanutilsLogReader(str(log)))
    assert len(frames) > 10_000
    assert {f.arbitration_id for f in frames} >= {0x000, 0x080, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203}


def test_demo_fault_kill_ends_in_heartbeat_loss_and_is_marked_in_the_trace_cia301_7_2_8(tmp_path: Path) -> None:
    """``--fault`` on the bit-exact CAN link: X2 killed 0.3 s after homing is seen by its missing
    TPDO1 (its heartbeat, consumer time 150 ms, is lost too), the machine stops in FAULT, and the
    trace marks the kill."""
    out, log = tmp_path / "figures.json", tmp_path / "fault.log"
    result = CliRunner().invoke(app, ["demo", "--quiet", "--json", str(out), "--trace", str(log),
                                      "--fault", "kill:node=X2,at=0.3s"])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    # (the master's TPDO supervision, [bus] missing_tpdo_cycles = 3, sees it before the heartbeat)
    assert figures["fault"] == "no TPDO1 from X2 for 3 cycles"
    frames = list(can.CanutilsLogReader(str(log)))
    kill = [f.timestamp for f in frames if f.is_error_frame]
    assert kill, "the kill is marked by an error frame"
    assert not [f for f in frames if not f.is_error_frame and f.timestamp > kill[0]
                and f.arbitration_id in (0x182, 0x702)]  # nothing from node 2 after it


def test_demo_refuses_a_bad_fault_spec_naming_the_key() -> None:
    result = CliRunner().invoke(app, ["demo", "--quiet", "--fault", "kill:node=X2,at=soon"],
                                env={"COLUMNS": "300"})
    assert result.exit_code == 2
    assert "at: 'soon' is not a time" in result.output, result.output


def test_late_tpdos_on_a_faulty_bus_are_not_taken_for_this_cycles_positions_cia301_7_2_2(
        tmp_path: Path) -> None:
    """5 % of the TPDO1s corrupted: each is retransmitted (ISO 11898-1) and some reach the master
    after its step, late. The gantry co-ordination must not act on such a cycle-old position (it
    holds its last correction instead): the inter-axis offset stays at its clean-bus size. Acting
    on them, it measured and caused a 0.5 mm offset (a cycle's travel at 0.5 m/s)."""
    out = tmp_path / "figures.json"
    result = CliRunner().invoke(app, ["demo", "--quiet", "--json", str(out), "--fault-seed", "7",
                                      "--fault", "corrupt:id=0x180/0x780,p=0.05"])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    assert "fault" not in figures and figures["late_tpdos"] > 0
    assert figures["inter_axis_offset_peak_m"] < 20e-6


def test_demo_runs_another_machine_file_with_its_default_motion(tmp_path: Path) -> None:
    """A machine without the gantry's X1 and Y (the book's linear-motor stage, one axis X in
    csp) runs its default motion: homed, out by 40 % of its travel and back, no fault."""
    out = tmp_path / "pmlm.json"
    res = CliRunner().invoke(app, ["demo", "--config", str(MACHINES / "pmlm.toml"), "--quiet",
                                   "--json", str(out)])
    assert res.exit_code == 0, res.output
    figures = json.loads(out.read_text())
    assert figures["machine"] == "pmlm" and figures["gantry"] is False
    assert figures["homed"] is True and "fault" not in figures
    assert set(figures["following_error_rms_m"]) == {"X"}
    assert 0.0 < figures["following_error_peak_m"]["X"] < 1e-3
    assert "X1 - X2" not in res.output


@pytest.mark.parametrize(("cycle_s", "speed_m_s"), [(0.001, 0.5), (0.004, 0.125)])
def test_the_default_motion_keeps_a_cycles_travel_inside_the_window(cycle_s: float, speed_m_s: float,
                                                                    tmp_path: Path) -> None:
    """The master's following error holds a cycle's travel (master/axis.py: the target sent last
    cycle against the position now). The stage at its own 1 ms keeps half its velocity limit; at
    a 4 ms cycle the default motion slows to where a cycle's travel is half its 1 mm window, and
    runs without the 1.18 mm fault it ended in at half the velocity limit."""
    machine = tmp_path / "pmlm.toml"
    text = (MACHINES / "pmlm.toml").read_text()
    machine.write_text(text.replace("cycle_s = 0.001", f"cycle_s = {cycle_s}"))
    assert f"cycle_s = {cycle_s}" in machine.read_text()
    out = tmp_path / "pmlm.json"
    res = CliRunner().invoke(app, ["demo", "--config", str(machine), "--quiet", "--json", str(out)])
    assert res.exit_code == 0, res.output
    figures = json.loads(out.read_text())
    assert "fault" not in figures and figures["homed"] is True
    assert figures["following_error_peak_m"]["X"] < 1e-3
    from emulator.bench import make_bench
    from emulator.machine_file import load_machine
    from master.learning import default_motion

    motion = default_motion(make_bench(load_machine(machine)).master)
    assert [move.v_max for move in motion.moves] == [speed_m_s, speed_m_s]


def test_a_cst_loop_follows_the_shaped_setpoint_it_is_judged_against(tmp_path: Path) -> None:
    """On a cst axis with an input shaper (the ultra-precision Z, ZV on 9.2 Hz) the master's
    loop follows the set-point through the shaper, the one its following error is measured
    against and a csp drive would get: a 2 mm move at 25 mm/s stays within a few um (it
    followed the raw sample before, 27 ms ahead of what was judged: a 500 um fault)."""
    from emulator.bench import make_bench
    from emulator.machine_file import load_machine

    bench = make_bench(load_machine(MACHINES / "up_axis.toml"))
    m = bench.master
    z = m.axes["Z"]
    z.loop_follows_setpoint = True

    async def session() -> None:
        await m.boot()
        await m.enable()
        await m.home()
        m.reset_figures()
        await m.move({"Z": 0.002}, v_max=0.025)
        await m.wait_for_cycles(2000)

    bench.run(session())
    assert not m.fault_reason
    assert z.figures.peak_m < 5e-6
    assert abs(z.position_m - 0.002) < 1e-6
