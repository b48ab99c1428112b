"""Issue 14, item 4: a fieldbus trace plus its machine file is an experiment for the twin.

The trace is a candump of the emulated X1 (:mod:`tests.twin.trace_session`); the PDOs are
unpacked by the machine file's mapping ([axes.X1.pdo], CiA 301 7.4.6: mapped objects in order,
little-endian), and the drive's cascade of [axes.X1.loops] replays the set-points (CiA 301
7.2.5: a synchronous RPDO takes effect at the next SYNC; the TPDO sent at a SYNC carries what
the drive sampled there).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.app import app
from emulator.build import drive_axis_config
from emulator.machine_file import load_machine
from fieldbus.trace.can_trace import PcapTrace, read_trace
from master.config import ConfigError
from tests.twin.trace_session import NOMINAL_EFFECTS, VALIDATION_MOVES, record, write_machine
from twin.drive_replay import drive_replay_kernel
from twin.trace import load_trace, read_cycles


@pytest.fixture(scope="module")
def traced(tmp_path_factory: pytest.TempPathFactory, nominal_machine: Path,
           nominal_validation_trace: Path) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("trace_fit")
    # TPDO1 in another order: the same 8 bytes on the bus, the same physics, another layout
    remapped = write_machine(d / "x1_remapped.toml", NOMINAL_EFFECTS,
                             tpdo1=("position_actual_value", "torque_actual_value", "statusword"))
    return {"machine": nominal_machine, "trace": nominal_validation_trace,
            "remapped_machine": remapped,
            "remapped_trace": record(remapped, d / "x1_remapped.log", VALIDATION_MOVES)}


def test_pdos_are_unpacked_by_the_machine_file_mapping(traced: dict[str, Path]) -> None:
    a = load_trace(traced["trace"], load_machine(traced["machine"]), "X1")
    b = load_trace(traced["remapped_trace"], load_machine(traced["remapped_machine"]), "X1")
    assert a.n == b.n > 3000
    np.testing.assert_array_equal(a.qm, b.qm)
    np.testing.assert_array_equal(a.vir, b.vir)
    np.testing.assert_array_equal(a.qg, b.qg)
    # unpacked with the default layout, the remapped frames are other numbers
    right = read_cycles(traced["remapped_trace"], load_machine(traced["remapped_machine"]).axes[0], 1e-3)
    wrong = read_cycles(traced["remapped_trace"], load_machine(traced["machine"]).axes[0], 1e-3)
    moving = np.isfinite(right.position) & (right.position != right.position[-1])
    assert np.mean(wrong.position[moving] != right.position[moving]) > 0.9
    # the axis went from 0 to 0.40 m (homed frame) and back, and pushed (feed-forward and
    # loop) hundreds of newtons
    assert np.ptp(a.qm) == pytest.approx(0.40, abs=1e-5)
    assert np.max(np.abs(a.vir)) > 100.0


def test_homing_shift_is_taken_out(traced: dict[str, Path]) -> None:
    """Method 37 makes the position where the axis stands (0.08 m, the emulator's start at 10 %
    of the travel) read 0: the experiment is in the plant's frame again, to a count."""
    exp = load_trace(traced["trace"], load_machine(traced["machine"]), "X1")
    assert exp.frame_offset_m == pytest.approx(-0.08, abs=2e-6)
    assert exp.qm[0] == pytest.approx(0.08, abs=2e-6)


def test_the_drive_replay_follows_the_trace_at_the_cia301_timing(traced: dict[str, Path]) -> None:
    """The true plant in the drive's own cascade, driven by the recorded RPDOs, follows the
    recorded TPDO positions to 2 counts over the whole run; one cycle off either way (the RPDO
    taken at the SYNC it was sent after, or one SYNC later) it does not."""
    machine = load_machine(traced["machine"])
    exp = load_trace(traced["trace"], machine, "X1")
    assert exp.loop is not None and exp.force_offset_n is not None and exp.vff_m_s is not None
    p = drive_axis_config(machine.axes[0], machine.cycle_s).plant_flat()
    q, _f = exp.replay(p)
    assert np.max(np.abs(q - exp.qm)) <= 2.5e-6
    for shift in (-1, 1):
        qg = np.roll(exp.qg, shift)
        q_off, _ = drive_replay_kernel(qg, np.roll(exp.vff_m_s, shift),
                                       np.roll(exp.force_offset_n, shift), p, exp.loop.pd,
                                       exp.loop.steps_per_cycle, float(exp.qm[0]), exp.hold_force_n)
        assert np.max(np.abs(q_off[5:-5] - exp.qm[5:-5])) > 50e-6


def test_a_socketcan_pcap_is_the_same_experiment(traced: dict[str, Path], tmp_path: Path) -> None:
    """The same frames written as a SocketCAN pcap (LINKTYPE_CAN_SOCKETCAN, our PcapTrace) are
    read by the pcap reader into the same experiment."""
    pcap = tmp_path / "x1.pcap"
    with PcapTrace(pcap) as out:
        for msg in read_trace(traced["trace"]):
            out.record(msg)
    machine = load_machine(traced["machine"])
    a = load_trace(traced["trace"], machine, "X1")
    b = load_trace(pcap, machine, "X1")
    np.testing.assert_array_equal(a.qm, b.qm)
    np.testing.assert_array_equal(a.vir, b.vir)
    np.testing.assert_allclose(a.t, b.t, atol=1e-9)


def test_bad_input_names_what_is_missing(traced: dict[str, Path], tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["twin", "fit", str(traced["trace"]), "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 2 and "--config" in res.output
    with pytest.raises(ConfigError, match="--axis"):
        load_trace(traced["trace"], load_machine(traced["machine"]), "X7")
    no_torque = write_machine(tmp_path / "no_torque.toml", NOMINAL_EFFECTS,
                              tpdo1=("statusword", "position_actual_value"))
    with pytest.raises(ConfigError, match=r"axes\.X1\.pdo\.tpdo"):
        load_trace(traced["trace"], load_machine(no_torque), "X1")
