"""Issue 14, item 4 on the EtherCAT-like bus: the line's capture plus its machine file is an
experiment, read back as the CiA 301 frames the link carried (CANopen over EtherCAT, ETG.1000.6
CoE: PDOs as slices of the process image mapped by the FMMUs the master wrote, SDOs as CoE
mailbox messages; :mod:`fieldbus.trace.ethercat_view`).

Checked against the physics, not against the reader: the true plant in the drive's cascade,
driven by the RPDOs read from the capture, follows the TPDO positions read from it to 2 counts,
and one cycle off either way it does not (the same CiA 301 timing as a CAN trace: an RPDO
written in cycle k acts at the next SYNC0, the inputs read at SYNC k are what the drive
sampled there); and the fit of the capture finds the plant the fit of a CAN trace of the same
session finds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emulator.build import drive_axis_config
from emulator.machine_file import load_machine
from fieldbus.trace.ethercat_view import EthercatCanopenReader
from tests.twin.trace_session import NOMINAL_EFFECTS, VALIDATION_MOVES, record, write_machine
from twin.diagnose import identify
from twin.drive_replay import drive_replay_kernel
from twin.trace import load_trace


@pytest.fixture(scope="module")
def captured(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("ethercat_trace")
    eth = write_machine(d / "x1_ethercat.toml", NOMINAL_EFFECTS, bus="ethercat")
    can = write_machine(d / "x1_can.toml", NOMINAL_EFFECTS)
    return {"machine": eth, "capture": record(eth, d / "x1.pcap", VALIDATION_MOVES),
            "can_machine": can, "can_trace": record(can, d / "x1.log", VALIDATION_MOVES)}


def test_the_reader_learns_the_line_from_the_capture(captured: dict[str, Path]) -> None:
    reader = EthercatCanopenReader(captured["capture"], {1: ([8], [8])})
    ids = {m.arbitration_id for m in reader}
    # SYNC, TPDO1, RPDO1, and the SDO exchange of the master's bring-up (0x6060 among them)
    assert {0x080, 0x181, 0x201, 0x601, 0x581} <= ids
    (slave,) = reader.capture.slaves.values()
    assert reader.capture.node_ids() == {slave.station: 1}
    assert slave.outputs is not None and slave.outputs[1] == 8  # controlword, target, offset
    assert slave.inputs is not None and slave.inputs[1] == 8  # statusword, position, torque
    wrong = EthercatCanopenReader(captured["capture"], {1: ([8, 4], [8])})
    with pytest.raises(ValueError, match="node 1: the RxPDO PDOs of \\[8, 4\\] bytes do not fit"):
        list(wrong)


def test_the_drive_replay_follows_the_capture_at_the_cia301_timing(captured: dict[str, Path]) -> None:
    machine = load_machine(captured["machine"])
    exp = load_trace(captured["capture"], machine, "X1")
    assert exp.n > 2000 and exp.loop is not None
    assert exp.force_offset_n is not None and exp.vff_m_s is not None
    assert np.ptp(exp.qm) == pytest.approx(0.40, abs=1e-5)
    p = drive_axis_config(machine.axes[0], machine.cycle_s).plant_flat()
    q, _f = exp.replay(p)
    assert np.max(np.abs(q - exp.qm)) <= 2.5e-6
    for shift in (-1, 1):
        q_off, _ = drive_replay_kernel(np.roll(exp.qg, shift), np.roll(exp.vff_m_s, shift),
                                       np.roll(exp.force_offset_n, shift), p, exp.loop.pd,
                                       exp.loop.steps_per_cycle, float(exp.qm[0]), exp.hold_force_n)
        assert np.max(np.abs(q_off[5:-5] - exp.qm[5:-5])) > 50e-6


def test_the_capture_fits_to_the_plant_a_can_trace_fits_to(captured: dict[str, Path]) -> None:
    eth = load_trace(captured["capture"], load_machine(captured["machine"]), "X1")
    can = load_trace(captured["can_trace"], load_machine(captured["can_machine"]), "X1")
    a, b = identify(eth, eth), identify(can, can)
    assert set(a.final.effects) == set(b.final.effects)
    assert a.final.mass_kg == pytest.approx(b.final.mass_kg, rel=0.02)
    got = a.final.params()
    for name, value in b.final.params().items():
        assert got[name] == pytest.approx(value, rel=0.1, abs=0.5), name
