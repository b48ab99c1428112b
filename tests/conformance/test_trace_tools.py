"""Our bus traces read by tools we did not write.

* candump logs: python-can's ``CanutilsLogReader`` and can-utils' ``log2long``;
* candump logs + ``dbc/servonet.dbc``: ``cantools decode``;
* pcap (LINKTYPE_CAN_SOCKETCAN): Wireshark's CANopen dissector through ``tshark``.

The frames are built by hand here, byte by byte from CiA 301, so that these
tests check the trace writers and not our own protocol code.
"""

from __future__ import annotations

import logging
import re
import shutil
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import can
import cantools
import pytest

from fieldbus.clock import SimClock
from fieldbus.trace.can_trace import (
    CAN_ERR_FLAG,
    LINKTYPE_CAN_SOCKETCAN,
    CandumpTrace,
    PcapTrace,
    TraceListener,
    fault_marker,
)

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "servonet.dbc"
EPOCH_S = 1_765_000_000.0  # a fixed Unix time, so traces are byte-for-byte repeatable


def tool(name: str) -> str:
    path = shutil.which(name)
    assert path is not None, f"{name} is not installed (Debian: apt-get install tshark can-utils)"
    return path


def cantools_exe() -> str:
    venv_bin = Path(sys.executable).parent / "cantools"
    return str(venv_bin) if venv_bin.exists() else tool("cantools")


def std(cob_id: int, data: bytes | list[int] = b"", **kw: object) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=bytes(data), is_extended_id=False, **kw)  # type: ignore[arg-type]


def varied_frames() -> list[tuple[float, can.Message]]:
    """(clock time, frame): base and extended IDs, DLC 0..8, remote frames with a DLC, rx and tx."""
    return [
        (0.0, std(0x000, [0x01, 0x05])),
        (0.000001, std(0x080)),
        (0.000999, std(0x605, [0x40, 0x17, 0x10, 0x00, 0, 0, 0, 0], is_rx=False)),
        (0.001500, std(0x585, [0x4B, 0x17, 0x10, 0x00, 0xE8, 0x03, 0x00, 0x00])),
        (0.123457, can.Message(arbitration_id=0x705, is_extended_id=False, is_remote_frame=True, dlc=1)),
        (0.2, can.Message(arbitration_id=0x185, is_extended_id=False, is_remote_frame=True, dlc=8)),
        (0.3, can.Message(arbitration_id=0x700, is_extended_id=False, is_remote_frame=True, dlc=0)),
        (1.0, can.Message(arbitration_id=0x1ABCDEF0 & 0x1FFFFFFF, data=b"\xde\xad\xbe\xef", is_extended_id=True)),
        (1.5, can.Message(arbitration_id=0x00000123, data=b"\x01", is_extended_id=True)),
        (2.0, std(0x7FF, bytes(range(8)))),
        (3.999999, std(0x705, [0x7F], is_rx=False)),
    ]


def write_candump(path: Path, frames: list[tuple[float, can.Message]], *, fault_at_s: float | None = None) -> None:
    clock = SimClock()
    with CandumpTrace(path, clock=clock, epoch_offset_s=EPOCH_S, channel="can1") as trace:
        for t_s, msg in frames:
            if fault_at_s is not None and t_s > fault_at_s:
                trace.mark_fault(fault_at_s, b"\x00\x04\x08\x00\x00\x00\x00\x00")
                fault_at_s = None
            clock.advance_to(t_s)
            trace.record(msg)  # the time comes from the clock


def expected_us(t_s: float) -> int:
    return round((EPOCH_S + t_s) * 1_000_000)


# --------------------------------------------------------------------------- candump


def test_candump_log_reads_back_intact_in_python_can(tmp_path: Path) -> None:
    """CanutilsLogReader gets every frame back: ID, IDE, DLC, data, RTR, direction, time to 1 us."""
    frames = varied_frames()
    path = tmp_path / "trace.log"
    write_candump(path, frames)
    got = list(can.CanutilsLogReader(path))
    assert len(got) == len(frames)
    for (t_s, sent), read in zip(frames, got, strict=True):
        assert read.arbitration_id == sent.arbitration_id
        assert read.is_extended_id == sent.is_extended_id
        assert read.is_remote_frame == sent.is_remote_frame
        assert read.dlc == sent.dlc, sent
        assert bytes(read.data or b"") == bytes(sent.data)
        assert read.is_rx == sent.is_rx
        assert read.channel == "can1"
        assert round(read.timestamp * 1_000_000) == expected_us(t_s)


LOG2LONG_LINE = re.compile(
    r"^\((?P<ts>\d+\.\d{6})\)\s+(?P<chan>\S+)\s+(?P<id>[0-9A-F]+)\s+\[(?P<dlc>\d)\]\s*(?P<rest>.*)$"
)


def log2long(path: Path) -> list[dict[str, str]]:
    out = subprocess.run([tool("log2long")], stdin=path.open(), capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    rows = []
    for line in out.stdout.splitlines():
        m = LOG2LONG_LINE.match(line)
        assert m, f"log2long printed {line!r}"
        rows.append(m.groupdict())
    return rows


def test_candump_log_reads_back_intact_in_log2long(tmp_path: Path) -> None:
    """can-utils log2long parses every line: ID (3 or 8 hex digits), DLC, data bytes, remote request."""
    frames = varied_frames()
    path = tmp_path / "trace.log"
    write_candump(path, frames)
    rows = log2long(path)
    assert len(rows) == len(frames)
    for (t_s, sent), row in zip(frames, rows, strict=True):
        assert round(float(row["ts"]) * 1_000_000) == expected_us(t_s)
        assert row["chan"] == "can1"
        assert int(row["id"], 16) == sent.arbitration_id
        assert len(row["id"]) == (8 if sent.is_extended_id else 3)
        assert int(row["dlc"]) == sent.dlc
        if sent.is_remote_frame:
            assert row["rest"].startswith("remote request")
        else:
            shown = row["rest"].split("'")[0].split()
            assert bytes(int(b, 16) for b in shown) == bytes(sent.data)


def test_fault_markers_are_error_frames_both_readers_accept(tmp_path: Path) -> None:
    """Neither reader has a comment syntax, so a fault is marked by a CAN error frame (CAN_ERR_FLAG)."""
    frames = varied_frames()
    path = tmp_path / "faulted.log"
    write_candump(path, frames, fault_at_s=1.2)
    read = list(can.CanutilsLogReader(path))
    assert len(read) == len(frames) + 1
    errors = [m for m in read if m.is_error_frame]
    assert len(errors) == 1 and round(errors[0].timestamp * 1_000_000) == expected_us(1.2)
    assert [m.arbitration_id for m in read if not m.is_error_frame] == [m.arbitration_id for _, m in frames]
    rows = log2long(path)
    assert len(rows) == len(frames) + 1
    marked = [r for r in rows if "ERRORFRAME" in r["rest"]]
    assert len(marked) == 1
    assert int(marked[0]["id"], 16) & CAN_ERR_FLAG
    assert marked[0]["rest"].split()[:3] == ["00", "04", "08"]


def test_simulated_time_traces_are_repeatable(tmp_path: Path) -> None:
    """Timestamps come from the SimClock, so two runs give the same bytes."""
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    write_candump(a, varied_frames(), fault_at_s=0.5)
    write_candump(b, varied_frames(), fault_at_s=0.5)
    assert a.read_bytes() == b.read_bytes()
    first = a.read_text().splitlines()[0]
    assert first.startswith(f"({EPOCH_S + 0.0:.6f}) can1 000#0105")


def test_flush_every_n_frames_and_on_demand(tmp_path: Path) -> None:
    path = tmp_path / "flush.log"
    trace = CandumpTrace(path, clock=SimClock(), flush_every=3)
    lines = lambda: len(path.read_text().splitlines())  # noqa: E731
    trace.record(std(0x181, [1]), 0.0)
    trace.record(std(0x181, [2]), 0.001)
    assert lines() == 0
    trace.record(std(0x181, [3]), 0.002)
    assert lines() == 3
    trace.record(std(0x181, [4]), 0.003)
    assert lines() == 3
    trace.flush()
    assert lines() == 4
    trace.close()
    with pytest.raises(ValueError, match=r"CandumpTrace .*flush\.log is closed"):
        trace.record(std(0x181, [5]), 0.004)


def test_flush_interval_is_trace_time(tmp_path: Path) -> None:
    path = tmp_path / "interval.pcap"
    trace = PcapTrace(path, flush_every=None, flush_interval_s=0.010)
    trace.record(std(0x181, [1]), 0.000)
    trace.record(std(0x181, [2]), 0.009)
    assert path.stat().st_size == 24
    trace.record(std(0x181, [3]), 0.010)
    assert path.stat().st_size == 24 + 3 * 32
    trace.close()


def test_trace_listener_on_a_python_can_notifier(tmp_path: Path) -> None:
    """TraceListener is a can.Listener: on a Notifier it writes what a real (virtual) bus carries."""
    log, pcap = tmp_path / "bus.log", tmp_path / "bus.pcap"
    sent = [std(0x080), std(0x185, b"\x37\x06\x10\x27\x00\x00\x00\x00"), std(0x705, [0x05])]
    with can.Bus(interface="virtual", channel="trace-test", receive_own_messages=False) as rx, \
            can.Bus(interface="virtual", channel="trace-test") as tx:
        listener = TraceListener([CandumpTrace(log, flush_every=1), PcapTrace(pcap, flush_every=1)])
        done = can.BufferedReader()
        notifier = can.Notifier(rx, [listener, done])
        try:
            for msg in sent:
                tx.send(msg)
            received = [done.get_message(timeout=5.0) for _ in sent]
        finally:
            notifier.stop()  # stops the listeners too: the traces are closed
    assert all(m is not None for m in received)
    read = list(can.CanutilsLogReader(log))
    assert [(m.arbitration_id, bytes(m.data)) for m in read] == [(m.arbitration_id, bytes(m.data)) for m in sent]
    # Without a clock the bus's own receive timestamps are written, to the microsecond.
    assert [round(m.timestamp * 1e6) for m in read] == [round(m.timestamp * 1e6) for m in received]  # type: ignore[union-attr]
    assert pcap.stat().st_size == 24 + 3 * 32


# --------------------------------------------------------------------------- DBC


def test_servonet_dbc_loads_without_warnings(caplog: pytest.LogCaptureFixture) -> None:
    with warnings.catch_warnings(), caplog.at_level(logging.DEBUG):
        warnings.simplefilter("error")
        db = cantools.database.load_file(DBC, strict=True)
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []
    for n in range(1, 9):
        for name, cob in (("RPDO1", 0x200), ("TPDO1", 0x180), ("RPDO2", 0x300), ("TPDO2", 0x280),
                          ("Heartbeat", 0x700), ("EMCY", 0x080)):
            assert db.get_message_by_name(f"{name}_node{n}").frame_id == cob + n
    assert db.get_message_by_frame_id(0x080).name == "SYNC"


def test_dbc_pdo_layout_is_the_cia301_little_endian_mapping() -> None:
    """The DBC decodes exactly what struct packs little-endian in the default PDO mapping order."""
    db = cantools.database.load_file(DBC)
    rpdo1 = struct.pack("<HiH", 0x000F, -123456, 0)[:6] + struct.pack("<h", -250)
    assert db.decode_message("RPDO1_node2", rpdo1) == {
        "Controlword": 0x000F, "TargetPosition": -123456, "TorqueOffset": -250}
    tpdo1 = struct.pack("<Hih", 0x1637, 2**31 - 1, 1000)
    assert db.decode_message("TPDO1_node2", tpdo1) == {
        "Statusword": 0x1637, "PositionActual": 2**31 - 1, "TorqueActual": 1000}
    assert db.decode_message("RPDO2_node8", struct.pack("<ii", -50000, 7)) == {
        "TargetVelocity": -50000, "VelocityOffset": 7}
    assert db.decode_message("TPDO2_node1", struct.pack("<ii", 49999, -3)) == {
        "VelocityActual": 49999, "FollowingErrorActual": -3}


def test_cantools_decode_reads_our_candump_log(tmp_path: Path) -> None:
    """`cantools decode dbc/servonet.dbc` on a candump log we wrote names the signals and their values."""
    path = tmp_path / "pdo.log"
    clock = SimClock()
    with CandumpTrace(path, clock=clock, epoch_offset_s=EPOCH_S) as trace:
        trace.record(std(0x000, [0x01, 0x00]), 0.0)
        trace.record(std(0x080), 0.001)
        trace.record(std(0x202, struct.pack("<Hih", 0x000F, -123456, -250)), 0.001)
        trace.record(std(0x182, struct.pack("<Hih", 0x1637, 98765, 321)), 0.0012)
        trace.record(std(0x302, struct.pack("<ii", -50000, 12)), 0.002)
        trace.record(std(0x282, struct.pack("<ii", -49990, -10)), 0.0022)
        trace.record(std(0x702, [0x05]), 0.1)
        trace.mark_fault(0.2)
    out = subprocess.run(
        [cantools_exe(), "decode", "--single-line", str(DBC)],
        stdin=path.open(), capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "NMT(NmtCommand: StartRemoteNode, NmtNodeId: 0)" in text
    assert "SYNC()" in text
    assert "RPDO1_node2(Controlword: 15, TargetPosition: -123456 counts, TorqueOffset: -250 permille)" in text
    assert "TPDO1_node2(Statusword: 5687, PositionActual: 98765 counts, TorqueActual: 321 permille)" in text
    assert "RPDO2_node2(TargetVelocity: -50000 counts/s, VelocityOffset: 12 counts/s)" in text
    assert "TPDO2_node2(VelocityActual: -49990 counts/s, FollowingErrorActual: -10 counts)" in text
    assert "Heartbeat_node2(NmtState: Operational)" in text


# --------------------------------------------------------------------------- pcap / Wireshark

CANOPEN_SESSION = [
    # (time, COB-ID, data, what Wireshark's CANopen dissector should call it)
    (0.000, 0x000, [0x01, 0x05], "NMT"),
    (0.001, 0x080, [], "SYNC"),
    (0.002, 0x605, [0x40, 0x17, 0x10, 0x00, 0x00, 0x00, 0x00, 0x00], "Default-SDO (rx)"),
    (0.003, 0x585, [0x4B, 0x17, 0x10, 0x00, 0xE8, 0x03, 0x00, 0x00], "Default-SDO (tx)"),
    (0.004, 0x605, [0x40, 0x00, 0x20, 0x03, 0x00, 0x00, 0x00, 0x00], "Default-SDO (rx)"),
    (0.005, 0x585, [0x80, 0x00, 0x20, 0x03, 0x00, 0x00, 0x02, 0x06], "Default-SDO (tx)"),
    (0.006, 0x085, [0x10, 0x82, 0x11, 0x00, 0x00, 0x00, 0x00, 0x00], "EMCY"),
    (0.007, 0x185, [0x37, 0x16, 0x40, 0xE2, 0x01, 0x00, 0x0A, 0x00], "PDO1 (tx)"),
    (0.008, 0x205, [0x0F, 0x00, 0x40, 0xE2, 0x01, 0x00, 0x00, 0x00], "PDO1 (rx)"),
    (0.009, 0x705, [0x05], "NMT Error Control"),
    (0.010123, 0x285, [0x10, 0x27, 0x00, 0x00, 0xFF, 0xFF, 0xFF, 0xFF], "PDO2 (tx)"),
]


def write_session_pcap(path: Path) -> None:
    with PcapTrace(path, clock=SimClock(), epoch_offset_s=EPOCH_S) as trace:
        for t_s, cob, data, _ in CANOPEN_SESSION:
            trace.record(std(cob, data), t_s)
        trace.record(can.Message(arbitration_id=0x12345678, data=b"\xaa", is_extended_id=True), 0.011)
        trace.record(can.Message(arbitration_id=0x705, is_extended_id=False, is_remote_frame=True, dlc=1), 0.012)
        trace.record(fault_marker(b"\x00\x00\x08"), 0.013)


def tshark(*args: str) -> str:
    out = subprocess.run([tool("tshark"), *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_pcap_header_is_linktype_can_socketcan(tmp_path: Path) -> None:
    """pcap 2.4, microsecond magic, network 227; each record 16 bytes, can_id big-endian."""
    path = tmp_path / "s.pcap"
    write_session_pcap(path)
    raw = path.read_bytes()
    magic, major, minor, _, _, _, network = struct.unpack_from("<IHHiIII", raw)
    assert (magic, major, minor, network) == (0xA1B2C3D4, 2, 4, LINKTYPE_CAN_SOCKETCAN)
    sec, usec, incl, orig = struct.unpack_from("<IIII", raw, 24)
    assert (incl, orig) == (16, 16)
    assert sec * 1_000_000 + usec == expected_us(0.0)
    can_id, length = struct.unpack_from(">IB", raw, 40)
    assert (can_id, length, raw[45:48], raw[48:50]) == (0x000, 2, b"\x00\x00\x00", b"\x01\x05")
    assert len(raw) == 24 + (len(CANOPEN_SESSION) + 3) * 32


def test_tshark_reads_can_flags_ids_and_microsecond_times(tmp_path: Path) -> None:
    path = tmp_path / "s.pcap"
    write_session_pcap(path)
    rows = [line.split("\t") for line in tshark(
        "-r", str(path), "-T", "fields", "-e", "frame.time_epoch", "-e", "can.id", "-e", "can.len",
        "-e", "can.flags.xtd", "-e", "can.flags.rtr", "-e", "can.flags.err",
    ).splitlines()]
    assert len(rows) == len(CANOPEN_SESSION) + 3
    for (t_s, cob, data, _), row in zip(CANOPEN_SESSION, rows, strict=False):
        assert round(float(row[0]) * 1_000_000) == expected_us(t_s)
        assert int(row[1], 0) == cob and int(row[2]) == len(data)
    assert rows[-1][0] and int(rows[-3][1], 0) == 0x12345678 and rows[-3][3] in ("1", "True")
    assert int(rows[-2][1], 0) == 0x705 and rows[-2][4] in ("1", "True") and int(rows[-2][2]) == 1
    assert rows[-1][5] in ("1", "True")


def test_tshark_canopen_dissector_decodes_the_session(tmp_path: Path) -> None:
    """Wireshark's CANopen dissector (decode-as can.subdissector) sees CiA 301 in our pcap."""
    path = tmp_path / "s.pcap"
    write_session_pcap(path)
    decode_as = ("-d", "can.subdissector,canopen")
    fields = [line.split("\t") for line in tshark(
        "-r", str(path), *decode_as, "-T", "fields",
        "-e", "canopen.function_code", "-e", "canopen.node_id",
        "-e", "canopen.sdo.ccs", "-e", "canopen.sdo.scs", "-e", "canopen.sdo.main_idx",
        "-e", "canopen.sdo.sub_idx", "-e", "canopen.sdo.abort_code", "-e", "canopen.nmt_ctrl.cd",
        "-e", "canopen.nmt_ctrl.node_id", "-e", "canopen.nmt_guard.state", "-e", "canopen.em.err_code",
        "-e", "canopen.em.err_reg", "-e", "canopen.sdo.data.bytes",
    ).splitlines()]
    by_frame = dict(enumerate(fields))
    (fc, node, ccs, scs, idx, sub, abort, nmt_cs, nmt_node, hb_state, emcy, err_reg, sdo_data) = range(13)

    def f(frame: int, col: int) -> int:
        return int(by_frame[frame][col], 0)

    # NMT: function code 0, command 1 (start remote node) for node 5.
    assert (f(0, fc), f(0, nmt_cs), f(0, nmt_node)) == (0, 1, 5)
    # SYNC: function code 1, node 0.
    assert (f(1, fc), f(1, node)) == (1, 0)
    # SDO expedited upload 0x1017:00 -> ccs 2 (initiate upload) / scs 2 with 1000 ms.
    assert (f(2, fc), f(2, node), f(2, ccs), f(2, idx), f(2, sub)) == (0xC, 5, 2, 0x1017, 0)
    assert (f(3, fc), f(3, scs), f(3, idx), f(3, sub)) == (0xB, 2, 0x1017, 0)
    assert by_frame[3][sdo_data] == "e8030000"
    # SDO abort of 0x2000:03 with 0x06020000 "object does not exist" (scs 4).
    assert (f(4, ccs), f(4, idx), f(4, sub)) == (2, 0x2000, 3)
    assert (f(5, scs), f(5, idx), f(5, sub), f(5, abort)) == (4, 0x2000, 3, 0x06020000)
    # EMCY of node 5: error code 0x8210, error register 0x11.
    assert (f(6, fc), f(6, node), f(6, emcy), f(6, err_reg)) == (1, 5, 0x8210, 0x11)
    # PDOs: TPDO1 = function code 3, RPDO1 = 4, TPDO2 = 5; heartbeat = 0xE with state 5 (operational).
    assert (f(7, fc), f(8, fc), f(10, fc)) == (3, 4, 5)
    assert (f(9, fc), f(9, node), f(9, hb_state)) == (0xE, 5, 5)

    text = tshark("-r", str(path), *decode_as, "-V")
    types = re.findall(r"^    Type: (.+)$", text, re.M)
    assert types == [what for *_, what in CANOPEN_SESSION]
    assert "Start remote node" in text
    assert "Client command specifier: Initiate upload request" in text
    assert "Server command specifier: Initiate upload response" in text
    assert "Server command specifier: Abort transfer" in text
    assert "OD main-index: Producer heartbeat time (0x1017)" in text
    assert "OD sub-index: 0x03" in text
    assert "Abort code: Object does not exist in the object dictionary (0x06020000)" in text
    assert "State: Operational (0x05)" in text
    assert "Error Message Flag: True" in text  # the fault marker


def test_tshark_reads_a_can_fd_record(tmp_path: Path) -> None:
    """A CAN FD frame goes out as a 72-byte canfd_frame record, which Wireshark recognises by its length."""
    path = tmp_path / "fd.pcap"
    with PcapTrace(path) as trace:
        trace.record(can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True, bitrate_switch=True,
                                 is_extended_id=False), 1.0)
    text = tshark("-r", str(path), "-V")
    assert "Controller Area Network FD, ID: 291 (0x123), Length: 12" in text
    assert "Data: 000102030405060708090a0b" in text
    assert path.stat().st_size == 24 + 16 + 72


def test_a_caller_opened_file_stays_open(tmp_path: Path) -> None:
    """close() flushes a file the caller opened but leaves closing it to the caller."""
    with (tmp_path / "own.log").open("w") as f:
        trace = CandumpTrace(f, flush_every=None)
        trace.record(std(0x181, [1]), 0.5)
        trace.close()
        assert not f.closed
        f.write("")
    assert (tmp_path / "own.log").read_text() == "(0.500000) can0 181#01 R\n"
