"""Working-counter rules of the ESC, per command (ETG.1000.4, 5.x "Working counter"; ETG.1000.3 commands).

For n slaves on the line (each executing slave adds):
  BRD -> n, BWR -> n, BRW -> 3n; APRD/FPRD -> 1, APWR/FPWR -> 1, APRW/FPRW -> 3;
  an address nobody holds -> 0; LRD -> k, LWR -> k, LRW -> 3k for k slaves mapping inputs and outputs;
  ARMW/FRMW -> n (1 read by the addressed slave + 1 write by each of the n - 1 others).
"""

from __future__ import annotations

import struct

from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame, auto_increment_address
from fieldbus.ethercat.master import (
    LOGICAL_BASE,
    MAILBOX_BYTES,
    MAILBOX_IN_START,
    MAILBOX_OUT_START,
)
from fieldbus.ethercat.slave import Reg

N = 3


def one(line, dg: Datagram) -> Datagram:  # noqa: ANN001
    back = line.bus.transfer(EthercatFrame([dg]))
    assert back is not None
    return back.datagrams[0]


def test_brd_counts_every_slave_and_ors_their_data(make_line) -> None:  # noqa: ANN001
    """BRD: every slave executes it (WKC n) and ORs its register into the data; the master scans with it."""
    line = make_line(N)
    for bit, s in enumerate(line.slaves):
        s.mem[Reg.TYPE] = 1 << bit
    dg = one(line, Datagram.physical(Command.BRD, 0, Reg.TYPE, 1))
    assert dg.wkc == N
    assert dg.data[0] == 0b111
    assert dg.adp == N  # each slave incremented ADP


def test_bwr_and_brw(make_line) -> None:  # noqa: ANN001
    """BWR -> n (+1 each); BRW -> 3n (+1 read, +2 write each)."""
    line = make_line(N)
    assert one(line, Datagram.physical(Command.BWR, 0, Reg.DL_CONTROL, b"\x01\x00")).wkc == N
    assert all(s.read_register(Reg.DL_CONTROL, 2) == 1 for s in line.slaves)
    assert one(line, Datagram.physical(Command.BRW, 0, Reg.DL_CONTROL, b"\x00\x00")).wkc == 3 * N


def test_auto_increment_commands_address_one_position(make_line) -> None:  # noqa: ANN001
    """APWR/APRD/APRW execute only where ADP is 0 on arrival: WKC 1, 1, 3; a position past the end -> 0."""
    line = make_line(N)
    assert one(line, Datagram.physical(Command.APWR, auto_increment_address(1), Reg.STATION_ADDRESS,
                                       b"\x34\x12")).wkc == 1
    assert [s.station_address for s in line.slaves] == [0, 0x1234, 0]
    dg = one(line, Datagram.physical(Command.APRD, auto_increment_address(1), Reg.STATION_ADDRESS, 2))
    assert dg.wkc == 1 and bytes(dg.data) == b"\x34\x12"
    assert dg.adp == (N - 1) & 0xFFFF  # -1 + 3 increments
    dg = one(line, Datagram.physical(Command.APRW, auto_increment_address(2), Reg.STATION_ADDRESS, b"\x78\x56"))
    assert dg.wkc == 3 and bytes(dg.data) == b"\x00\x00"  # the old value comes back
    assert line.slaves[2].station_address == 0x5678
    assert one(line, Datagram.physical(Command.APRD, auto_increment_address(5), Reg.TYPE, 1)).wkc == 0


def test_configured_address_commands(make_line) -> None:  # noqa: ANN001
    """FPRD/FPWR/FPRW execute where ADP == 0x0010 (station address): 1, 1, 3; unknown station -> 0."""
    line = make_line(N)
    line.run(line.master.assign_station_addresses())
    assert [s.station_address for s in line.slaves] == [0x1001, 0x1002, 0x1003]
    assert one(line, Datagram.physical(Command.FPWR, 0x1002, Reg.DL_CONTROL, b"\x05\x00")).wkc == 1
    dg = one(line, Datagram.physical(Command.FPRD, 0x1002, Reg.DL_CONTROL, 2))
    assert dg.wkc == 1 and bytes(dg.data) == b"\x05\x00"
    dg = one(line, Datagram.physical(Command.FPRW, 0x1002, Reg.DL_CONTROL, b"\x07\x00"))
    assert dg.wkc == 3 and bytes(dg.data) == b"\x05\x00"
    assert one(line, Datagram.physical(Command.FPRD, 0x7777, Reg.TYPE, 1)).wkc == 0


def test_read_only_register_is_not_changed_by_a_write(make_line) -> None:  # noqa: ANN001
    """AL status (0x0130) belongs to the slave: a write passes (WKC 1) but does not change it."""
    line = make_line(1)
    assert one(line, Datagram.physical(Command.APWR, 0, Reg.AL_STATUS, b"\x08\x00")).wkc == 1
    assert line.slaves[0].read_register(Reg.AL_STATUS, 2) == AlState.INIT


def test_logical_commands_through_fmmus(make_line) -> None:  # noqa: ANN001
    """With k = n slaves mapping outputs (FMMU write) and inputs (FMMU read): LRW -> 3k, LRD -> k, LWR -> k."""
    line = make_line(N)
    line.run(line.master.bring_up())
    m = line.master
    size = len(m.outputs) + len(m.inputs)
    assert m.expected_wkc == 3 * N
    assert one(line, Datagram.logical(Command.LRW, LOGICAL_BASE, size)).wkc == 3 * N
    assert one(line, Datagram.logical(Command.LRD, LOGICAL_BASE, size)).wkc == N
    assert one(line, Datagram.logical(Command.LWR, LOGICAL_BASE, size)).wkc == N


def test_lrw_over_inputs_only_or_outputs_only(make_line) -> None:  # noqa: ANN001
    """LRW through only read FMMUs -> +1 per slave; only write FMMUs -> +2 per slave; unmapped range -> 0."""
    line = make_line(N)
    line.run(line.master.bring_up())
    m = line.master
    outputs = one(line, Datagram.logical(Command.LRW, LOGICAL_BASE, len(m.outputs)))
    assert outputs.wkc == 2 * N
    inputs = one(line, Datagram.logical(Command.LRW, LOGICAL_BASE + len(m.outputs), len(m.inputs)))
    assert inputs.wkc == N
    # the first slave's inputs are Actual (4 bytes) and Status 0x0101
    assert struct.unpack_from("<iH", inputs.data, 0)[1] == 0x0101
    assert one(line, Datagram.logical(Command.LRW, 0x00F00000, 16)).wkc == 0


def test_lrw_to_a_slave_not_in_op_counts_only_its_inputs(make_line) -> None:  # noqa: ANN001
    """SAFE-OP: the outputs SyncManager is off (ETG.1000.6: outputs in safe state), so LRW -> 3(n-1) + 1."""
    line = make_line(N)
    line.run(line.master.bring_up())
    line.run(line.master.request_state(AlState.SAFE_OP, [1]))
    size = len(line.master.outputs) + len(line.master.inputs)
    assert one(line, Datagram.logical(Command.LRW, LOGICAL_BASE, size)).wkc == 3 * (N - 1) + 1


def test_armw_and_frmw_read_once_and_write_everywhere_else(make_line) -> None:  # noqa: ANN001
    """ARMW/FRMW on 0x0910: the reference reads (+1), the n - 1 others write (+1 each): WKC n."""
    line = make_line(N)
    line.run(line.master.assign_station_addresses())
    assert one(line, Datagram.physical(Command.ARMW, 0, Reg.DC_SYSTEM_TIME, 8)).wkc == N
    assert one(line, Datagram.physical(Command.FRMW, 0x1001, Reg.DC_SYSTEM_TIME, 8)).wkc == N


def test_mailbox_syncmanagers_refuse_access_while_empty_or_full(make_line) -> None:  # noqa: ANN001
    """SM1 (slave -> master) reads only while full (WKC 0 = no mail); SM0 accepts a write only while empty."""
    line = make_line(1)
    line.run(line.master.assign_station_addresses())
    line.run(line.master.configure_mailboxes())
    read = Datagram.physical(Command.FPRD, 0x1001, MAILBOX_IN_START, MAILBOX_BYTES)
    assert one(line, read).wkc == 0  # INIT: the firmware keeps the mailbox off, and it is empty anyway
    line.run(line.master.request_state(AlState.PRE_OP))
    assert one(line, Datagram.physical(Command.FPRD, 0x1001, MAILBOX_IN_START, MAILBOX_BYTES)).wkc == 0
    # two mails in one frame: the firmware takes the first only after the frame, so SM0 is still full
    mail = bytes(MAILBOX_BYTES)
    back = line.bus.transfer(EthercatFrame([
        Datagram.physical(Command.FPWR, 0x1001, MAILBOX_OUT_START, mail),
        Datagram.physical(Command.FPWR, 0x1001, MAILBOX_OUT_START, mail),
    ]))
    assert back is not None
    assert [d.wkc for d in back.datagrams] == [1, 0]
    # the empty mail was answered (a mailbox error reply), so SM1 is full now and reads once
    assert one(line, Datagram.physical(Command.FPRD, 0x1001, MAILBOX_IN_START, MAILBOX_BYTES)).wkc == 1
    assert one(line, Datagram.physical(Command.FPRD, 0x1001, MAILBOX_IN_START, MAILBOX_BYTES)).wkc == 0
