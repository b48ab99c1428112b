"""A real EtherCAT master drives the emulated servo drives: SOEM (pysoem) over a veth pair.

``servonet run --config master/machines/ethercat_gantry.toml --drives-only --ethercat-iface B``
serves the three drives (X1, X2, Y) as a line of ESCs on one end of a veth pair; SOEM, which we did
not write, is the master on the other end. What is checked is what SOEM concludes:

* ``ecx_config_init`` (BRD 0x0000 count, APWR station addresses, the SII EEPROM through
  0x0502..0x050F: vendor 0x0008, product 0x000A, revision 0x000C, mailbox 0x0018..0x001C, the
  general / strings / SM / FMMU categories; ETG.1000.6 5.4) finds three slaves, our name and
  product code, their station aliases (SII word 4) the node IDs;
* ``ecx_config_map`` (CoE complete access to 0x1C00, 0x1C12/0x1C13 and 0x1600/0x1A00, ETG.1000.6
  5.6.7.4) gives 3 x (8 + 8) bytes; every slave reaches OP; every cyclic LRW returns the working
  counter 3 x (2 + 1) = 9 (ETG.1000.4, "working counter");
* CoE SDO (ETG.1000.6 5.6.2): 0x1018 (CiA 301 7.5.2.21) as in the OD, 0x3000 aborts with
  0x06020000 (CiA 301 table 22), 0x1008 read segmented through 32-byte mailboxes;
* CiA 402-2 through the process data at 1 kHz on wall time: 0x06 / 0x07 / 0x0F to OPERATION
  ENABLED (statusword xx37 with remote, 0x0237), then a csp move of Y by 10 mm;
* the cable pulled (the master's socket closed): the SM watchdog drops the slaves to SAFE-OP with
  AL status code 0x001B, and SOEM's ``ecatcheck`` sequence (acknowledge, SAFE-OP -> OP) brings
  them back to OP.

Timing is never judged: a busy host loses frames and stretches cycles; the verdicts are states,
counters of the frames that did come back, and positions.
"""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

pysoem = pytest.importorskip("pysoem")

sys.path.insert(0, str(Path(__file__).parent))
import soem_kit  # noqa: E402
from soem_kit import LineProcess, VethPair, can_make_veth, generous_soem_timeouts  # noqa: E402

from drives.node import build_drive_od  # noqa: E402
from fieldbus.cia301.device import SERVONET_VENDOR_ID  # noqa: E402
from fieldbus.ethercat.slave import assign_valid_pdos  # noqa: E402

why_not = can_make_veth()
pytestmark = [pytest.mark.skipif(why_not is not None, reason=why_not or ""), pytest.mark.timeout(900)]

PRODUCT_CODE = 0x402
AXES = ("X1", "X2", "Y")
NODE_IDS = (1, 2, 3)
EXPECTED_WKC = 3 * (2 + 1)
RECEIVE_TIMEOUT_US = 20_000
CYCLE_S = 0.001
RXPDO = struct.Struct("<Hih")  # 0x6040 controlword, 0x607A target position, 0x60B2 torque offset
TXPDO = struct.Struct("<Hih")  # 0x6041 statusword, 0x6064 position actual value, 0x6077 torque actual
#: Process-data watchdog for these tests: 0x0420 = 50000 x 100 us (divider 2498 at 0x0400) = 5 s (a
#: busy host may stall the master for a second; the drives stay in OP through it);
#: the pulled-cable test waits longer than that.
WATCHDOG_TICKS = 50_000
COUNTS_PER_M = 1_000_000  # 10 000 increments per 10 mm of screw lead


@pytest.fixture(scope="module")
def veth() -> Iterator[VethPair]:
    pair = VethPair("t")
    try:
        yield pair
    finally:
        pair.close()


@pytest.fixture(scope="module")
def pcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("line") / "line.pcap"


@pytest.fixture(scope="module")
def line(veth: VethPair, pcap: Path) -> Iterator[LineProcess]:
    proc = LineProcess(veth.line_end, "--trace", str(pcap))
    try:
        proc.wait_ready()
        yield proc
    finally:
        code = proc.stop()
        assert code == 0, proc.output()


@dataclass
class Cyclic:
    """The master's cyclic exchange, paced at about 1 kHz; keeps the working counter of every frame."""

    master: object
    wkcs: list[int] = field(default_factory=list)
    _next: float = 0.0

    def cycle(self) -> int:
        now = time.perf_counter()
        if self._next > now:
            time.sleep(self._next - now)
        self._next = max(self._next + CYCLE_S, time.perf_counter())
        self.master.send_processdata()
        wkc = self.master.receive_processdata(RECEIVE_TIMEOUT_US)
        self.wkcs.append(wkc)
        return wkc

    def returned(self) -> list[int]:
        """Working counters of the frames that came back (a lost frame reads as <= 0)."""
        return [w for w in self.wkcs if w > 0]


def run_until(cyc: Cyclic, done: Callable[[], bool], *, limit_s: float = 60.0,
              each: Callable[[], None] | None = None) -> bool:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if each is not None:
            each()
        cyc.cycle()
        if done():
            return True
    return False


@pytest.fixture(scope="module")
def master(line: LineProcess, veth: VethPair) -> Iterator[object]:
    generous_soem_timeouts()
    m = pysoem.Master()
    m.open(veth.master_end)
    try:
        yield m
    finally:
        m.close()


def register(s, address: int, size: int = 0, *, data: bytes | None = None) -> bytes:  # noqa: ANN001
    """FPRD (or FPWR of ``data``) of an ESC register; sent again when the answer came too late (a
    register read, and this write, are idempotent)."""
    for _ in range(50):
        try:
            if data is None:
                return bytes(s._fprd(address, size, RECEIVE_TIMEOUT_US))
            s._fpwr(address, data, RECEIVE_TIMEOUT_US)
            return data
        except pysoem.WkcError:
            continue
    raise AssertionError(f"register 0x{address:04X} of slave {s.name} never answered in time")


def scan(master) -> int:  # noqa: ANN001
    """ecx_config_init; once more when a frame came back later than SOEM waited (SOEM then keeps
    zeros for what it did not get: a busy host, not the line, is at fault), at most 5 times."""
    n = 0
    for _ in range(5):
        n = master.config_init()
        if n == 3 and all(s.id == PRODUCT_CODE and s.name.startswith("servonet") for s in master.slaves):
            break
    return n


def test_config_init_finds_the_three_drives(master) -> None:  # noqa: ANN001
    """ecx_config_init: three slaves; SII name, vendor, product code, revision; alias = node ID."""
    assert scan(master) == 3
    names = [s.name for s in master.slaves]
    assert names == ["servonet CiA 402 drive"] * 3
    assert [s.man for s in master.slaves] == [SERVONET_VENDOR_ID] * 3
    assert [s.id for s in master.slaves] == [PRODUCT_CODE] * 3
    assert [s.rev for s in master.slaves] == [0x00010000] * 3
    # the configured station alias (0x0012, loaded from SII word 4) is each drive's node ID
    assert [struct.unpack("<H", register(s, 0x0012, 2))[0] for s in master.slaves] == list(NODE_IDS)
    # config_init asks PRE-OP of every slave
    assert master.state_check(pysoem.PREOP_STATE, 5_000_000) == pysoem.PREOP_STATE


def mailboxes(s, size: int) -> None:  # noqa: ANN001
    """pysoem's amend_mbx (SM0/SM1 to ``size`` bytes) with its fixed 2 ms frame timeout: the writes
    are idempotent, so a frame the line answered late is sent again."""
    for direction, start in (("out", 0x1000), ("in", 0x1080)):
        for _ in range(50):
            try:
                s.amend_mbx(direction, start, size)
                break
            except pysoem.WkcError:
                continue
        else:
            raise AssertionError(f"amend_mbx({direction!r}) never answered in time")


def test_coe_identity_abort_and_segmented_name(master) -> None:  # noqa: ANN001
    """CoE SDO: 0x1018 is the OD's identity (vendor, product, serial = node ID); a missing object
    aborts with 0x06020000; through 32-byte mailboxes (16 bytes of data after the initiate response's
    header, 23 in a segment) the 24-byte unit name 0x1008 comes in an initiate response and one
    segment (the trace test sees the segment request)."""
    for s, node in zip(master.slaves, NODE_IDS, strict=True):
        assert struct.unpack("<I", s.sdo_read(0x1018, 1))[0] == SERVONET_VENDOR_ID == s.man
        assert struct.unpack("<I", s.sdo_read(0x1018, 2))[0] == PRODUCT_CODE
        assert struct.unpack("<I", s.sdo_read(0x1018, 4))[0] == node
    with pytest.raises(pysoem.SdoError) as err:
        master.slaves[0].sdo_read(0x3000, 0)
    assert err.value.abort_code == 0x06020000
    s = master.slaves[2]
    # a normal transfer through the 128-byte mailboxes of the SII
    assert s.sdo_read(0x1008, 0) == b"servonet CiA 402 drive Y"
    # the master sets smaller mailboxes (in INIT), as it may: the name no longer fits one
    s.state = pysoem.INIT_STATE
    s.write_state()
    assert s.state_check(pysoem.INIT_STATE, 5_000_000) == pysoem.INIT_STATE
    mailboxes(s, 32)
    s.state = pysoem.PREOP_STATE
    s.write_state()
    assert s.state_check(pysoem.PREOP_STATE, 5_000_000) == pysoem.PREOP_STATE
    assert s.sdo_read(0x1008, 0) == b"servonet CiA 402 drive Y"
    assert master.slaves[0].sdo_read(0x1008, 0) == b"servonet CiA 402 drive X1"
    s.state = pysoem.INIT_STATE
    s.write_state()
    assert s.state_check(pysoem.INIT_STATE, 5_000_000) == pysoem.INIT_STATE
    mailboxes(s, 128)
    s.state = pysoem.PREOP_STATE
    s.write_state()
    assert s.state_check(pysoem.PREOP_STATE, 5_000_000) == pysoem.PREOP_STATE


def test_sdo_information_through_soem(master) -> None:  # noqa: ANN001
    """SDO information (ETG.1000.6 5.6.3) as SOEM reads it: the OD list (in fragments) holds every
    object of Y's OD, and the object and entry descriptions of 0x1018 and 0x6041 are the OD's."""
    from emulator.build import drive_config
    from master.config import load_config

    config = load_config(soem_kit.GANTRY)
    axis = config.axes[2]
    expected = build_drive_od(axis.node_id, drive_config(axis, config.cycle_s))
    assign_valid_pdos(expected)
    od = master.slaves[2].od
    assert [o.index for o in od] == sorted(e.index for e in expected)
    ident = next(o for o in od if o.index == 0x1018)
    assert (ident.name, ident.object_code) == (b"Identity object", 9)
    assert [e.name.decode() for e in ident.entries] == [v.name for v in expected[0x1018]]
    sw = next(o for o in od if o.index == 0x6041)
    assert (sw.name, sw.data_type, sw.object_code) == (b"Statusword", 0x0006, 7)
    assert sw.bit_length == 16  # a VAR: pysoem keeps its one entry's description on the object


@pytest.fixture(scope="module")
def operational(master) -> Cyclic:  # noqa: ANN001
    """config_map, DC with SYNC0 at 1 ms, SAFE-OP, then OP with the cyclic exchange running."""
    assert master.config_map() == 3 * (8 + 8)
    assert master.expected_wkc == EXPECTED_WKC
    assert [(len(s.output), len(s.input)) for s in master.slaves] == [(8, 8)] * 3
    assert master.state_check(pysoem.SAFEOP_STATE, 5_000_000) == pysoem.SAFEOP_STATE
    assert master.config_dc()
    for s in master.slaves:
        s.dc_sync(True, 1_000_000)
        register(s, 0x0420, data=struct.pack("<H", WATCHDOG_TICKS))
        s.sdo_write(0x6060, 0, struct.pack("<b", 8))  # csp
    cyc = Cyclic(master)
    for s in master.slaves:
        s.output = RXPDO.pack(0, 0, 0)
    master.state = pysoem.OP_STATE
    master.write_state()
    assert run_until(cyc, lambda: master.read_state() == pysoem.OP_STATE), \
        [hex(s.state) for s in master.slaves]
    return cyc


def test_every_slave_reaches_op_and_every_frame_counts_nine(master, operational: Cyclic) -> None:  # noqa: ANN001
    """All three in OP (AL status 0x08, no error); 500 frames that came back, each with WKC 9."""
    assert [s.state for s in master.slaves] == [pysoem.OP_STATE] * 3
    assert [s.al_status for s in master.slaves] == [0] * 3
    start = len(operational.wkcs)
    assert run_until(operational, lambda: len([w for w in operational.wkcs[start:] if w > 0]) >= 500)
    back = [w for w in operational.wkcs[start:] if w > 0]
    assert set(back) == {EXPECTED_WKC}


def inputs(s) -> tuple[int, int, int]:  # noqa: ANN001
    return TXPDO.unpack(bytes(s.input))


def test_cia402_enable_and_csp_move_of_y(master, operational: Cyclic) -> None:  # noqa: ANN001
    """CiA 402-2 6.3 through the process data: shutdown, switch on, enable operation; then csp
    (0x6060 = 8): Y follows a 10 mm move over 1000 cycles within its following-error window
    (0x6065) and ends where commanded."""
    y = master.slaves[2]
    window = struct.unpack("<I", y.sdo_read(0x6065, 0))[0]
    start = inputs(y)[1]
    target = start

    def send(cw: int) -> Callable[[], None]:
        return lambda: setattr(y, "output", RXPDO.pack(cw, target, 0))

    for cw, mask, pattern in ((0x06, 0x006F, 0x0021), (0x07, 0x006F, 0x0023), (0x0F, 0x006F, 0x0027)):
        assert run_until(operational, lambda m=mask, p=pattern: inputs(y)[0] & m == p, each=send(cw)), \
            hex(inputs(y)[0])
    assert inputs(y)[0] & 0x027F == 0x0237  # operation enabled, voltage enabled, quick stop off, remote
    distance = round(0.010 * COUNTS_PER_M)
    steps = 1000
    errors: list[int] = []
    log: list[tuple[int, int, int, int, int]] = []
    for k in range(1, steps + 300):
        frac = min(1.0, k / steps)
        commanded = target
        target = start + round(distance * frac * frac * (3 - 2 * frac))
        y.output = RXPDO.pack(0x0F, target, 0)
        wkc = operational.cycle()
        status, actual, _ = inputs(y)
        log.append((k, wkc, commanded, actual, status))
        if wkc > 0:
            assert status & 0x0008 == 0, f"fault, statusword 0x{status:04X}: {log[-12:]}"
            errors.append(actual - commanded)
    assert len(errors) > 100
    worst = max(range(len(log)), key=lambda i: abs(log[i][3] - log[i][2]) if log[i][1] > 0 else 0)
    assert max(abs(e) for e in errors) < window, log[max(0, worst - 5):worst + 5]
    for _ in range(2000):  # the end: at rest on the last target
        operational.cycle()
        if abs(inputs(y)[1] - (start + distance)) <= 10:
            break
    assert abs(inputs(y)[1] - (start + distance)) <= 10
    assert inputs(y)[0] & 0x1000  # csp: the drive follows the command value (CiA 402-2 statusword bit 12)
    assert set(operational.returned()) == {EXPECTED_WKC}


def test_pulled_cable_drops_to_safeop_and_ecatcheck_recovers_op(master, operational: Cyclic, veth) -> None:  # noqa: ANN001
    """Closing the master's socket stops the frames: each slave's SM watchdog (0x0420) expires,
    SAFE-OP + error, AL status code 0x001B. Plugged back, SOEM's ecatcheck steps (write SAFE-OP +
    ACK to a slave in SAFE-OP with error, then OP) bring every slave back to OP, WKC 9 again."""
    master.close()
    time.sleep(1.2 * WATCHDOG_TICKS * 100e-6)
    master.open(veth.master_end)
    # Reading AL status writes no outputs, so the watchdog runs on: wait for it in the machine's time
    # (on a busy host the emulated machine's clock slips over the stalls of its process).
    deadline = time.monotonic() + 120.0
    dropped = pysoem.SAFEOP_STATE | pysoem.STATE_ERROR
    while time.monotonic() < deadline:
        master.read_state()
        if all(s.state == dropped for s in master.slaves):
            break
        time.sleep(0.2)
    assert [s.state for s in master.slaves] == [dropped] * 3
    assert [s.al_status for s in master.slaves] == [0x001B] * 3
    start = len(operational.wkcs)

    def ecatcheck() -> None:
        master.read_state()
        for s in master.slaves:
            if s.state == pysoem.SAFEOP_STATE | pysoem.STATE_ERROR:
                s.state = pysoem.SAFEOP_STATE | pysoem.STATE_ACK
                s.write_state()
            elif s.state == pysoem.SAFEOP_STATE:
                s.state = pysoem.OP_STATE
                s.write_state()

    assert run_until(operational, lambda: all(s.state == pysoem.OP_STATE for s in master.slaves)
                     and operational.wkcs[-1] == EXPECTED_WKC, each=ecatcheck)
    lower = [w for w in operational.wkcs[start:] if 0 < w < EXPECTED_WKC]
    assert lower, "the master saw no drop in the working counter"
    assert [s.al_status for s in master.slaves] == [0] * 3


TSHARK = shutil.which("tshark") or "/usr/bin/tshark"


def tshark_fields(capture: Path, display_filter: str, *names: str) -> list[list[str]]:
    args = [TSHARK, "-r", str(capture), "-Y", display_filter, "-T", "fields"]
    for n in names:
        args += ["-e", n]
    out = subprocess.run(args, capture_output=True, text=True, timeout=300, check=True).stdout
    return [row.split("\t") for row in out.splitlines()]


@pytest.mark.skipif(not Path(TSHARK).exists(), reason="tshark is not installed (.ci/run installs it)")
def test_the_line_as_wireshark_decodes_it(master, line: LineProcess, pcap: Path) -> None:  # noqa: ANN001
    """--trace line.pcap: every frame of the session, as received and as sent back, is an EtherCAT
    frame to Wireshark's ecat dissector, none malformed: the SII reads of 0x0502/0x0508, the CoE
    mailboxes (the segmented upload of 0x1008: an upload segment request, ccs 3), the LRW with
    working counter 9 going out 0 and coming back 9, the returned frames' source MAC with bit 1 set."""
    master.state = pysoem.INIT_STATE
    master.write_state()
    assert line.stop() == 0, line.output()  # the trace is complete and closed
    frames = tshark_fields(pcap, "frame", "frame.protocols")
    assert len(frames) > 1000
    assert {row[0] for row in frames} <= {"eth:ethertype:ecatf:ecat", "eth:ethertype:ecatf:ecat:ecat_mailbox"}
    assert tshark_fields(pcap, "_ws.malformed || _ws.expert.severity >= error", "frame.number") == []
    eeprom = tshark_fields(pcap, "ecat.cmd == 0x04 && ecat.ado == 0x0508", "ecat.cnt")
    assert eeprom and {"0", "1"} >= {r[0] for r in eeprom}
    assert tshark_fields(pcap, "ecat_mailbox.coe.sdoccsus", "frame.number"), "no upload segment request"
    assert tshark_fields(pcap, "ecat_mailbox.coe.sdoscsus", "frame.number"), "no upload segment response"
    # the cyclic frame: LRW (then SOEM's FRMW 0x0910 of the DC time); the LRW's counter first
    lrw = [(r[0].split(",")[0], r[1]) for r in tshark_fields(pcap, "ecat.cmd == 0x0c", "ecat.cnt", "eth.src")]
    assert {c for c, _src in lrw} >= {"0", "9"}
    assert all(int(src.split(":")[0], 16) & 0x02 for c, src in lrw if c == "9")


def test_the_canopen_view_of_soems_capture(line: LineProcess, pcap: Path) -> None:
    """The line's capture of this session, read back as CiA 301 frames by
    :class:`fieldbus.trace.ethercat_view.EthercatCanopenReader` (what ``servonet twin fit`` reads
    an EtherCAT trace with), learns the configuration SOEM wrote, not ours: SOEM's station
    addresses (APWR 0x0010: 0x1001..0x1003), the aliases of SII word 4 as node IDs, the FMMUs of
    ``ecx_config_map`` (8 bytes out, 8 in per slave, one LRW for all); SOEM's CoE SDO requests and
    our answers (the 0x6065 read of the csp test); and per LRW the slaves' inputs as TPDO1 and
    SOEM's outputs as RPDO1: Y enabled in csp, its targets 10 mm apart end to end, and its
    position actual ending on the last target (the test above)."""
    from fieldbus.trace.ethercat_view import EthercatCanopenReader

    assert line.stop() == 0  # the trace complete (the test above stopped the line already)
    reader = EthercatCanopenReader(pcap, {n: ([8], [8]) for n in NODE_IDS})
    frames = list(reader)
    assert reader.capture.node_ids() == {0x1001: 1, 0x1002: 2, 0x1003: 3}
    for s in reader.capture.slaves.values():
        assert s.outputs is not None and s.outputs[1] == 8
        assert s.inputs is not None and s.inputs[1] == 8
    sdo = [bytes(m.data) for m in frames if m.arbitration_id == 0x603]
    assert any(d[0] == 0x40 and d[1:3] == (0x6065).to_bytes(2, "little") for d in sdo)  # upload
    assert any(m.arbitration_id == 0x583 for m in frames)
    commands = [RXPDO.unpack(bytes(m.data)) for m in frames if m.arbitration_id == 0x203]
    actual = [TXPDO.unpack(bytes(m.data)) for m in frames if m.arbitration_id == 0x183]
    assert len(commands) > 1000 and len(actual) > 1000
    assert any(status & 0x006F == 0x0027 for status, _, _ in actual)  # operation enabled
    enabled = [target for cw, target, _ in commands if cw == 0x0F]  # the csp move's targets
    assert abs(max(enabled) - min(enabled) - round(0.010 * COUNTS_PER_M)) <= 1
    assert abs(actual[-1][1] - enabled[-1]) <= 10
