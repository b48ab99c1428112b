"""A real session of our nodes, traced, read by tools nobody here wrote.

The scripted demo session (boot, SDO reads, PDO re-mapping, an SDO abort, an
EMCY, SYNC-driven PDO exchange) is written as a pcap (LINKTYPE_CAN_SOCKETCAN)
and as a candump log. Wireshark's CANopen dissector must recognise what we meant
(CiA 301 SDO command specifiers, indices, abort code 0x06020000, EMCY 0x8210,
NMT, SYNC, PDO), and python-can's reader and can-utils' ``log2long`` must read
every frame back.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import can
from typer.testing import CliRunner

from cli.app import app
from emulator.demo import run_demo
from fieldbus.trace.can_trace import CandumpTrace, PcapTrace


def _tool(name: str) -> str:
    path = shutil.which(name)
    assert path is not None, f"{name} is not installed (.ci/run installs it with apt-get)"
    return path


def test_demo_session_pcap_is_decoded_by_wiresharks_canopen_dissector(tmp_path: Path) -> None:
    pcap = tmp_path / "session.pcap"
    result = run_demo(3, [PcapTrace(pcap)])
    assert result["aborts"] == [0x06020000]
    assert result["emcy"] == [(3, 0x8210)]
    out = subprocess.run(
        [_tool("tshark"), "-r", str(pcap), "-d", "can.subdissector,canopen", "-T", "fields",
         "-e", "can.id", "-e", "canopen.function_code", "-e", "canopen.sdo.ccs", "-e", "canopen.sdo.scs",
         "-e", "canopen.sdo.main_idx", "-e", "canopen.sdo.sub_idx", "-e", "canopen.sdo.abort_code",
         "-e", "canopen.em.err_code", "-e", "canopen.nmt_ctrl.cd"],
        capture_output=True, text=True, timeout=120, check=True,
    ).stdout
    rows = [line.split("\t") for line in out.splitlines()]

    def ints(row: list[str]) -> list[int | None]:
        return [int(v.split(",")[0], 0) if v else None for v in row]

    decoded = [ints(r) for r in rows]
    # CiA 301 7.2.4.3.3: expedited/segmented upload of 0x1008 (ccs 2 = initiate upload)
    assert [0x601, 0xC, 2, None, 0x1008, 0, None, None, None] in decoded
    # the abort of the read of the missing object 0x2FFF:00 (scs 4, 0x06020000)
    assert any(r[0] == 0x581 and r[3] == 4 and r[4] == 0x2FFF and r[6] == 0x06020000 for r in decoded)
    # EMCY 0x8210 from node 3 (RPDO of the wrong length)
    assert any(r[0] == 0x083 and r[7] == 0x8210 for r in decoded)
    # NMT reset node (0x81) and start (0x01); SYNC (function code 1, COB-ID 0x080); TPDO1 (3); RPDO1 (4)
    assert {r[8] for r in decoded if r[0] == 0} >= {0x81, 0x01, 0x02}
    assert any(r[0] == 0x080 and r[1] == 1 for r in decoded)
    assert any(r[0] == 0x181 and r[1] == 3 for r in decoded)
    assert any(r[0] == 0x201 and r[1] == 4 for r in decoded)


def test_demo_candump_log_is_read_back_by_python_can_and_log2long(tmp_path: Path) -> None:
    log = tmp_path / "session.log"
    frames: list[can.Message] = []

    class Collect(CandumpTrace):
        def _write(self, msg: can.Message, timestamp_s: float) -> None:
            frames.append(msg)
            super()._write(msg, timestamp_s)

    run_demo(3, [Collect(log)])
    back = list(can.CanutilsLogReader(str(log)))
    assert len(back) == len(frames) > 100
    for sent, read in zip(frames, back, strict=True):
        assert (read.arbitration_id, bytes(read.data), read.is_extended_id) == (
            sent.arbitration_id, bytes(sent.data), sent.is_extended_id)
    with log.open() as f:
        long = subprocess.run([_tool("log2long")], stdin=f, capture_output=True, text=True, timeout=60,
                              check=True).stdout.splitlines()
    assert len(long) == len(frames)
    assert long[0].split()[2:5] == ["000", "[2]", "81"]  # NMT reset node, broadcast


def test_servonet_demo_trace_option_writes_the_session(tmp_path: Path) -> None:
    """``servonet demo --basic --trace FILE`` writes the same session as a candump log."""
    log = tmp_path / "demo.log"
    result = CliRunner().invoke(app, ["demo", "--basic", "--quiet", "--trace", str(log)])
    assert result.exit_code == 0, result.output
    assert "booted 3 nodes" in result.output
    lines = log.read_text().splitlines()
    assert lines[0].endswith("can0 000#8100 R") or " can0 000#8100" in lines[0]
    assert any(" can0 080#" in line for line in lines)
