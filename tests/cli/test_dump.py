"""``servonet dump``: a traced demo session, decoded with CiA 301 semantics, through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest
from typer.testing import CliRunner

from cli.app import app
from cli.dump import load_dbc
from emulator.demo import run_demo
from fieldbus.trace.can_trace import CandumpTrace, PcapTrace, fault_marker, read_trace
from fieldbus.trace.decode import decode

runner = CliRunner()


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The scripted demo session as a candump log and a pcap (same frames)."""
    root = tmp_path_factory.mktemp("session")
    log, pcap = root / "session.log", root / "session.pcap"
    run_demo(3, [CandumpTrace(log), PcapTrace(pcap)])
    return {"log": log, "pcap": pcap}


def dump_lines(*args: str) -> list[str]:
    result = runner.invoke(app, ["dump", *args])
    assert result.exit_code == 0, result.output
    return result.stdout.splitlines()


def test_sdo_lines_name_the_command_and_the_object(session: dict[str, Path]) -> None:
    """CiA 301 7.2.4.3: initiate upload of 0x1008:00, answered with the indicated size, then segments."""
    lines = dump_lines(str(session["log"]))
    request = next(ln for ln in lines if " 601 " in ln and "0x1008:00" in ln)
    assert "SDO C->S node 1 initiate upload 0x1008:00" in request
    answer = next(ln for ln in lines if " 581 " in ln and "0x1008:00" in ln)
    assert "S->C node 1 initiate upload 0x1008:00 size 20" in answer
    assert any("upload segment toggle 0 'node 1' last" in ln for ln in lines)
    assert any("initiate download 0x1A00:01 expedited 10 00 00 21 (0x21000010)" in ln for ln in lines)


def test_sdo_abort_carries_code_and_name(session: dict[str, Path]) -> None:
    """CiA 301 table 22: the upload of the missing 0x2FFF is aborted with 0x06020000."""
    lines = dump_lines(str(session["log"]))
    abort = [ln for ln in lines if " abort " in ln]
    assert len(abort) == 1
    assert "SDO S->C node 1 abort 0x2FFF:00 0x06020000 OBJECT_DOES_NOT_EXIST" in abort[0]


def test_emcy_nmt_sync_heartbeat_and_pdos(session: dict[str, Path]) -> None:
    """EMCY 0x8210 (CiA 301 table 21, PDO length) of node 3; NMT 7.2.8.3.1; boot-up 7.2.8.3.2; TPDO1 by the DBC."""
    lines = dump_lines(str(session["log"]))
    assert any("EMCY node 3 0x8210 PDO_LENGTH_ERROR register 0x11 (generic, communication)" in ln
               for ln in lines)
    assert any("NMT Reset node all nodes" in ln for ln in lines)
    assert any("NMT Start all nodes" in ln for ln in lines)
    assert any("NMT Stop all nodes" in ln for ln in lines)
    assert sum("BOOT-UP node " in ln for ln in lines) >= 3
    assert sum(ln.endswith(" SYNC") for ln in lines) == 3
    tpdo = [ln for ln in lines if "PDO TPDO1 node 1 " in ln]
    assert len(tpdo) == 3
    # The DBC's default TPDO1 layout; the demo re-mapped it to 6 bytes, which the line says.
    assert "Statusword=1 PositionActual=1000 (6 of the DBC's 8 bytes)" in tpdo[0]


def test_pcap_and_candump_dump_the_same(session: dict[str, Path]) -> None:
    """Both trace formats carry the same frames, so the decodes agree line for line."""
    assert dump_lines(str(session["pcap"])) == dump_lines(str(session["log"]))


def test_json_lines_carry_the_fields(session: dict[str, Path]) -> None:
    records = [json.loads(ln) for ln in dump_lines(str(session["log"]), "--json")]
    assert len(records) == len(list(can.CanutilsLogReader(session["log"])))
    abort = next(r for r in records if r.get("abort_code"))
    assert (abort["service"], abort["node"], abort["index"], abort["subindex"]) == ("SDO", 1, 0x2FFF, 0)
    assert abort["abort_name"] == "OBJECT_DOES_NOT_EXIST" and abort["abort_code"] == 0x06020000
    emcy = next(r for r in records if r["service"] == "EMCY")
    assert (emcy["node"], emcy["code"], emcy["error_register"]) == (3, 0x8210, 0x11)
    tpdo = next(r for r in records if r.get("message") == "TPDO1_node2")
    assert tpdo["signals"] == {"Statusword": 1, "PositionActual": 2000}


def test_dbc_override_and_pdo_missing_from_dbc(session: dict[str, Path], tmp_path: Path) -> None:
    """``--dbc``: a DBC without TPDO1 of node 1 leaves that PDO as raw hex."""
    dbc = tmp_path / "only_node2.dbc"
    dbc.write_text(
        'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: Node2\n\n'
        "BO_ 386 MyTpdo: 6 Node2\n"
        ' SG_ Counter : 0|16@1+ (1,0) [0|65535] "" Vector__XXX\n'
        ' SG_ Echo : 16|32@1- (1,0) [-2147483648|2147483647] "" Vector__XXX\n'
    )
    lines = dump_lines(str(session["log"]), "--dbc", str(dbc))
    assert any("PDO TPDO1 node 2 Counter=1 Echo=2000" in ln for ln in lines)
    assert any("PDO TPDO1 node 1 01 00 E8 03 00 00 (not in the DBC)" in ln for ln in lines)


def test_error_frames_and_guarding_in_a_candump_log(tmp_path: Path) -> None:
    """An error frame keeps its SocketCAN class and details (linux/can/error.h); an RTR on 0x700+n
    is a node-guarding request (CiA 301 7.2.8.3.1.1)."""
    log = tmp_path / "faults.log"
    with CandumpTrace(log) as trace:
        trace.record(fault_marker(bytes([0, 0x10, 0x04, 0, 0, 0, 0, 0])), 1.0)
        trace.record(can.Message(arbitration_id=0x705, is_remote_frame=True, dlc=1, is_extended_id=False), 2.0)
        trace.record(can.Message(arbitration_id=0x705, data=b"\x85", is_extended_id=False), 2.001)
    lines = dump_lines(str(log))
    assert "ERROR-FRAME class 0x080 bus-error (rx-passive, stuff)" in lines[0]
    assert "NODE-GUARD request node 5" in lines[1]
    assert "HEARTBEAT node 5 Operational toggle 1" in lines[2]


def test_blf_is_read_by_python_cans_reader(tmp_path: Path) -> None:
    blf = tmp_path / "bus.blf"
    with can.BLFWriter(blf) as writer:
        writer.on_message_received(can.Message(timestamp=1.0, arbitration_id=0x000, data=b"\x80\x02",
                                               is_extended_id=False))
    lines = dump_lines(str(blf))
    assert len(lines) == 1 and "NMT Enter pre-operational node 2" in lines[0]


def test_decode_without_dbc_prints_pdos_raw() -> None:
    msg = can.Message(arbitration_id=0x281, data=b"\x01\x02", is_extended_id=False)
    assert decode(msg, None).text == "TPDO2 node 1 01 02 (no DBC)"
    assert decode(msg, load_dbc(None)).service == "PDO"


def test_unknown_suffix_and_bad_pcap_are_user_errors(tmp_path: Path) -> None:
    bad = tmp_path / "x.pcap"
    bad.write_bytes(b"not a pcap at all, not even close")
    result = runner.invoke(app, ["dump", str(bad)], env={"COLUMNS": "200"})
    assert result.exit_code != 0 and "not a pcap file" in result.output
    with pytest.raises(ValueError, match="x.weird"):
        list(read_trace(tmp_path / "x.weird"))
