"""The master on the EtherCAT-like bus, by configuration: ``[bus] kind = "ethercat"``.

The same :class:`MachineController` and the same CiA 402 drives as on CAN; between them the
CANopen-over-EtherCAT link (ETG.1000.6 5.6, CoE): CiA 301 SDO through each drive's mailbox,
NMT as AL states (ETG.1000.6 6.4.1), PDOs as the process image, DC SYNC0 on the master's SYNC
grid (ETG.1000.4 9), liveness from the working counter (ETG.1000.4, "working counter").
"""

from __future__ import annotations

import dataclasses
import json
import struct
import tomllib
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from cli.app import app
from emulator.bench import Bench, make_bench
from fieldbus.cia301.nmt import NmtCommand
from fieldbus.cia402.pds import PdsState
from fieldbus.ethercat.al import AlState, AlStatusCode
from fieldbus.ethercat.coe import CoeService, Mailbox, MailboxType, split_coe
from fieldbus.ethercat.frame import Command, EthercatFrame
from fieldbus.ethercat.link import SlaveLost, SlaveRecovered
from fieldbus.ethercat.master import MAILBOX_OUT_START, WorkingCounterFault
from fieldbus.trace.pcap import EthercatPcapTrace
from master.commands import CommandError, MachineState
from master.config import load_config, parse_config, replace_in

MOVE = {"X1": 0.3, "Y": 0.2}


ETHERCAT_FILE = Path(__file__).resolve().parents[2] / "master" / "machines" / "ethercat_gantry.toml"
AXES = ("X1", "X2", "Y")


def config_with(bus: str = "ethercat", **changes: Any):  # type: ignore[no-untyped-def]
    """The shipped EtherCAT gantry (or, with bus="can", the same machine on CAN) with changes."""
    data = tomllib.loads(ETHERCAT_FILE.read_text())
    if bus == "can":
        data["bus"] = {"kind": "can", "bitrate": 1_000_000}
    for dotted, value in changes.items():
        data = replace_in(data, dotted.replace("__", "."), value)
    return parse_config(data, "test")


def fast_homing(bus: str = "ethercat"):  # type: ignore[no-untyped-def]
    changes: dict[str, Any] = {}
    for axis in AXES:
        changes[f"axes__{axis}__homing__speed_switch_m_s"] = 0.05
        changes[f"axes__{axis}__homing__speed_zero_m_s"] = 0.004
        changes[f"axes__{axis}__homing__acceleration_m_s2"] = 2.0
    return config_with(bus, **changes)


def homed_bench(bus: str = "ethercat", **kw: Any) -> Bench:
    """Homing method 37 (CiA 402: the current position is home) on every axis: homed at once."""
    bench = make_bench(config_with(bus, **{f"axes__{a}__homing__method": 37 for a in AXES}), **kw)
    bench.bring_up()
    assert bench.master.homed
    return bench


def _pcap_frames(path: Path) -> list[EthercatFrame]:
    """The EtherCAT frames of a nanosecond pcap (LINKTYPE_ETHERNET), ethertype 0x88A4."""
    raw = path.read_bytes()
    assert struct.unpack_from("<I", raw)[0] == 0xA1B23C4D
    assert struct.unpack_from("<I", raw, 20)[0] == 1
    frames, at = [], 24
    while at < len(raw):
        _, _, n, _ = struct.unpack_from("<IIII", raw, at)
        packet = raw[at + 16:at + 16 + n]
        assert packet[12:14] == b"\x88\xa4"
        frames.append(EthercatFrame.decode(packet))
        at += 16 + n
    return frames


def _off_grid_ns(dt_ns: int, cycle_ns: int = 1_000_000) -> int:
    """How far ``dt_ns`` is from a whole number of cycles."""
    return abs((dt_ns + cycle_ns // 2) % cycle_ns - cycle_ns // 2)


def test_machine_file_selects_the_ethercat_bus() -> None:
    """master/machines/ethercat_gantry.toml: the default gantry with [bus] kind = "ethercat"."""
    cfg = load_config(ETHERCAT_FILE)
    assert cfg.bus.kind == "ethercat" and cfg.bus.bitrate == 100_000_000
    assert [a.name for a in cfg.axes] == list(AXES) and cfg.gantry is not None
    bench = make_bench(cfg)
    assert bench.line is not None and list(bench.line.slaves) == list(AXES)
    assert bench.master.net.transport is bench.line.link


def test_boot_reaches_op_with_the_sdo_configuration_over_coe(tmp_path: Path) -> None:
    """NMT reset -> INIT..PRE-OP and a boot-up per slave; every SDO of the configuration is a CoE
    SDO request in a drive's mailbox (SM0 at 0x1000, FPWR); NMT start -> SAFE-OP -> OP with DC
    SYNC0 on the master's 1 ms grid. The drives do not consume a master heartbeat (0x1016:01
    stays 0): their SM2 watchdog supervises the master."""
    pcap = tmp_path / "boot.pcap"
    trace = EthercatPcapTrace(pcap)
    bench = make_bench(config_with(), traces=[trace])
    m = bench.master
    assert bench.line is not None

    async def run() -> None:
        await m.boot()
        await m.enable()

    bench.run(run())
    trace.close()
    assert all(s.state is AlState.OP for s in bench.line.slaves.values())
    assert all(d.state is PdsState.OPERATION_ENABLED for d in bench.drives.values())
    reference = [e.true_ns for e in bench.line.slaves["X1"].sync0_events]
    for name, drive in bench.drives.items():
        assert drive.od.get(0x6060) == 8  # csp, written over CoE
        assert drive.od.get(0x1017) == 50
        assert drive.od.get(0x1016, 1) == 0
        assert drive.od.get(0x1600, 0) == 3 and drive.od.get(0x1A00, 0) == 3
        sync0 = bench.line.slaves[name].sync0_events
        assert len(sync0) > 5
        # SYNC0 on one 1 ms grid in every slave (to the DC's few ns: their crystals drift apart
        # between two drift-compensation datagrams), 20 us before each of the master's SYNCs
        assert all(_off_grid_ns(e.true_ns - reference[0]) <= 50 for e in sync0)
    master_sync = bench.line.link.last_sync_ns
    assert master_sync is not None and _off_grid_ns(master_sync - 20_000 - reference[0]) <= 50
    # from the wire: CoE SDO download requests of 0x6060 to each drive's station
    downloads = set()
    for f in _pcap_frames(pcap):
        for dg in f.datagrams:
            if dg.cmd is Command.FPWR and dg.ado == MAILBOX_OUT_START and dg.wkc == 1:
                mbx = Mailbox.decode(dg.data)
                service, _, sdo = split_coe(mbx.data)
                if mbx.type == MailboxType.COE and service == CoeService.SDO_REQUEST and sdo[1:4] == b"\x60\x60\x00":
                    downloads.add(dg.adp)
    assert downloads == {0x1001, 0x1002, 0x1003}


def test_homing_and_gantry_squaring_over_ethercat() -> None:
    """CiA 402 homing (methods 3 and 1 with the index pulse) through the process image, then the
    gantry squared: X2's 0.4 mm reference skew corrected to a few counts."""
    bench = make_bench(fast_homing(), start_positions_m={"X1": 0.03, "X2": 0.031, "Y": 0.02})
    m = bench.master
    texts: list[str] = []
    m.on_event.append(lambda ev: texts.append(str(ev["text"])))

    async def run() -> None:
        await m.boot()
        await m.enable()
        await m.home()

    bench.run(run())
    assert m.homed and m.state is MachineState.OPERATIONAL
    assert any(t.startswith("gantry squared") for t in texts)
    assert abs(bench.truth_m("X1") - bench.truth_m("X2")) <= 3e-6
    assert all(d.homed for d in bench.drives.values())


def test_following_error_of_a_move_is_that_of_can() -> None:
    """The same move on both buses: inputs sampled at SYNC k reach the master before its step, the
    set-points of that step take effect at SYNC k+1 on either, so the following error (target of
    the last cycle against the position now) is of the same size; no late TPDO, no overrun."""
    figures = {}
    for bus in ("can", "ethercat"):
        bench = homed_bench(bus)
        m = bench.master
        for ax in m.axes.values():  # without the set-point lead: an error well above the counts
            ax.set_terms(dataclasses.replace(ax.feedforward.terms, timing=False))
        m.reset_figures()
        bench.run(m.move({"X1": 0.25, "Y": 0.2}))
        figures[bus] = m.figures()
        assert m.stats.overruns == 0
        if bus == "ethercat":
            assert m.stats.late_tpdos == 0
            assert bench.line is not None and bench.line.link.events == []
    can_rms, ecat_rms = (figures[b]["following_error_rms_m"] for b in ("can", "ethercat"))
    for axis in AXES:
        assert can_rms[axis] > 1e-6  # a real move, with a real following error
        assert 0.67 * can_rms[axis] < ecat_rms[axis] < 1.5 * can_rms[axis], (axis, can_rms, ecat_rms)


def _all_stopped(bench: Bench) -> bool:
    return all(abs(d.sim.truth().motor_velocity_m_s) < 1e-4 for d in bench.drives.values())


def _refuses_motion(bench: Bench) -> None:
    async def refused() -> None:
        with pytest.raises(CommandError, match="reset first"):
            await bench.master.move({"X1": 0.1})

    bench.run(refused())


def test_a_powered_off_slave_is_a_working_counter_fault_that_stops_the_machine() -> None:
    """Y (last on the line) loses power: the LRD comes back with a working counter one short, and
    the BRD of the SM1 status is answered by two slaves; Y's synthesized heartbeat stops, and the master's heartbeat consumer
    (CiA 301 7.2.8.3.2.2) stops every axis and latches FAULT."""
    bench = homed_bench()
    assert bench.line is not None
    link = bench.line.link
    bench.move_with_fault(MOVE, bench.line.slaves["Y"].power_off)
    m = bench.master
    # (its TPDO1, synthesized from the LRD, stops too: the master's TPDO supervision, 3 cycles,
    # is first; the heartbeat consumer would have followed)
    assert m.fault_reason == "no TPDO1 from Y for 3 cycles"
    faults = [e for e in link.events if isinstance(e, WorkingCounterFault)]
    assert faults and faults[0].command is Command.LRD and faults[0].expected - faults[0].got == 1
    assert [e.node_id for e in link.events if isinstance(e, SlaveLost)] == [3]
    assert m.state is MachineState.FAULT and _all_stopped(bench)
    assert all(bench.drives[a].state is not PdsState.OPERATION_ENABLED for a in ("X1", "X2"))
    _refuses_motion(bench)


def test_a_slave_dropping_out_of_op_stops_the_machine_until_reset() -> None:
    """X2 falls back to SAFE-OP with an AL error (0x001B, SM watchdog): its outputs no longer count
    in the LWR's working counter (fault), its drive leaves NMT operational while enabled and stops
    itself (EMCY 0x8130 as a CoE emergency, to the master as 0x82). FAULT, all axes stopped,
    motion refused; once the link has brought X2 back to OP (error acknowledged), a reset
    (CiA 402 transition 15) enables the machine again (X2 stopped on its own ramp: the gantry
    then needs squaring before it moves again, as on CAN)."""
    bench = homed_bench()
    assert bench.line is not None
    link = bench.line.link
    x2 = bench.line.slaves["X2"]
    bench.move_with_fault(MOVE, lambda: x2.local_error(AlStatusCode.SYNC_MANAGER_WATCHDOG))
    m = bench.master
    assert m.state is MachineState.FAULT
    assert m.fault_reason in ("EMCY 0x8130 from X2", "heartbeat of X2 lost")
    faults = [e for e in link.events if isinstance(e, WorkingCounterFault)]
    assert faults and faults[0].command is Command.LWR and faults[0].expected - faults[0].got == 1
    assert [e.node_id for e in link.events if isinstance(e, SlaveLost)] == [2]
    assert [e.node_id for e in link.events if isinstance(e, SlaveRecovered)] == [2]
    assert x2.state is AlState.OP
    assert _all_stopped(bench)
    _refuses_motion(bench)

    bench.run(m.reset())
    assert m.state is MachineState.OPERATIONAL
    assert all(d.state is PdsState.OPERATION_ENABLED for d in bench.drives.values())


def test_demo_runs_the_gantry_on_ethercat_and_writes_the_ethernet_pcap(tmp_path: Path) -> None:
    """``servonet demo --config master/machines/ethercat_gantry.toml``: boot, home with squaring,
    the moves; the figures as on CAN; the trace is the pcap of the line (a candump is refused)."""
    out, pcap = tmp_path / "figures.json", tmp_path / "line.pcap"
    runner = CliRunner()
    refused = runner.invoke(app, ["demo", "--quiet", "--config", str(ETHERCAT_FILE), "--trace",
                                  str(tmp_path / "x.log")])
    assert refused.exit_code != 0 and "pcap" in refused.output
    result = runner.invoke(app, ["demo", "--quiet", "--config", str(ETHERCAT_FILE), "--json", str(out),
                                 "--trace", str(pcap)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    assert figures["homed"] is True and figures["overruns"] == 0 and figures["cycles"] > 1000
    assert set(figures["following_error_peak_m"]) == set(AXES)
    assert max(figures["following_error_peak_m"].values()) < 100e-6
    assert figures["inter_axis_offset_peak_m"] < 10e-6
    assert 0.0 < figures["bus_load"] < 0.05
    frames = _pcap_frames(pcap)
    assert len(frames) > 2 * figures["cycles"]  # LRD and LWR every cycle, both ways
    assert any(dg.cmd is Command.LWR for f in frames for dg in f.datagrams)


def _fin_on(bus: str) -> tuple[Bench, dict[str, Any]]:
    """The fin actuator (master/machines/fin_actuator.toml: cst, two TPDOs: the motor encoder in
    TPDO1, the fin encoder 0x60E4:01 and the torque in TPDO2) on ``bus``, its default motion."""
    from master.config import shipped_machine_path
    from tests.fieldbus.equivalence_scenarios import default_moves, session

    data = tomllib.loads(shipped_machine_path("fin_actuator.toml").read_text())
    data["bus"] = {"kind": bus, "bitrate": 100_000_000 if bus == "ethercat" else 1_000_000}
    bench = make_bench(parse_config(data, f"fin actuator on {bus}"))
    return bench, session(bench, default_moves)[0]


def test_a_second_tpdo_the_master_configures_is_assigned_and_exchanged() -> None:
    """CiA 301 7.2.2.4 on CAN, ETG.1000.6 5.6.7.4 on EtherCAT: the master makes TPDO2 valid
    (0x1801:01 bit 31 clear) in PRE-OP; behind the ESC that PDO is exchanged only once 0x1A01 is
    assigned to SM3 in 0x1C13, which the link writes at NMT start. Without it the fin's TPDO2
    never came, the master's loop never ran (it steps on a cycle's whole set of TPDOs) and the
    first move ended in the master's following-error fault at its 2 mm window. With it the fin
    moves as it does on CAN: the same following error (the link keeps CAN's timing), and the
    fin encoder's position arrives in the master."""
    figures = {}
    for bus in ("can", "ethercat"):
        bench, figures[bus] = _fin_on(bus)
        assert "fault" not in figures[bus]
        assert bench.master.stats.late_tpdos == 0
    drive = bench.drives["FIN"]
    assert [drive.od.get(0x1C13, k) for k in range(3)] == [2, 0x1A00, 0x1A01]
    assert [drive.od.get(0x1C12, k) for k in range(2)] == [1, 0x1600]
    slave = bench.line.slaves["FIN"] if bench.line is not None else None
    assert slave is not None and slave.input_bytes == 8 + 6
    can_fe, ecat_fe = (figures[b]["following_error_rms_m"]["FIN"] for b in ("can", "ethercat"))
    assert can_fe > 1e-5
    assert abs(ecat_fe - can_fe) < 0.05 * can_fe


def test_a_pdo_the_master_makes_invalid_is_no_longer_assigned() -> None:
    """The other way (CiA 301 7.2.2.4: a PDO whose COB-ID has bit 31 set does not exist): TPDO1
    of an axis disabled in PRE-OP by the master leaves 0x1C13 at the next start, and TPDO1 made
    valid again comes back; a PDO the master never touched keeps its default assignment."""
    bench = homed_bench()
    m = bench.master
    line = bench.line
    assert line is not None
    node = m.axes["Y"].node_id
    drive = bench.drives["Y"]
    tpdo1 = list(m.axes["Y"].config.pdo.tpdo[0].entries)

    async def remap(enabled: bool) -> None:
        m.net.command(NmtCommand.ENTER_PRE_OPERATIONAL, node)
        await bench.clock.sleep(0.05)
        await m.net.configure_pdo(node, "tpdo", 1, tpdo1, enabled=enabled)
        m.net.command(NmtCommand.START, node)
        await bench.clock.sleep(0.05)

    bench.run(remap(False))
    assert drive.od.get(0x1C13, 0) == 0
    assert line.slaves["Y"].input_bytes == 0
    assert drive.od.get(0x1C12, 0) == 1  # (RxPDO1: not touched by this remap)
    bench.run(remap(True))
    assert [drive.od.get(0x1C13, k) for k in range(2)] == [1, 0x1A00]
    assert line.slaves["Y"].input_bytes == 8
