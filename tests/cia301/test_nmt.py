"""CiA 301 7.2.8.3.1 (NMT node control), 7.3.2 (NMT state machine) and the boot-up protocol."""

from __future__ import annotations

import itertools

import can
import pytest

from fieldbus.cia301.nmt import (
    CommObject,
    NmtCommand,
    NmtMaster,
    NmtResetRequested,
    NmtSlave,
    NmtState,
    NmtStateChanged,
    NodeBooted,
    NodeStateChanged,
    ResetKind,
    service_allowed,
)
from fieldbus.cia301.od import DataType, ObjectDictionary
from fieldbus.cia301.service import frame

NODE = 5


def nmt(cmd: int, node: int = NODE) -> can.Message:
    return frame(0x000, bytes((cmd, node)))


def booted(node: int = NODE) -> NmtSlave:
    slave = NmtSlave(node)
    slave.boot(0)
    slave.drain_events()
    return slave


def test_nmt_state_values_are_the_heartbeat_bytes() -> None:
    """CiA 301 7.2.8.3.2.2: the heartbeat's state byte."""
    assert [int(s) for s in (NmtState.INITIALISING, NmtState.STOPPED, NmtState.OPERATIONAL,
                             NmtState.PRE_OPERATIONAL)] == [0, 4, 5, 127]


def test_nmt_command_specifiers() -> None:
    """CiA 301 7.2.8.3.1.1: node-control command specifiers."""
    assert [int(c) for c in NmtCommand] == [0x01, 0x02, 0x80, 0x81, 0x82]


def test_7_2_8_3_2_3_boot_up_enters_pre_operational_and_sends_boot_up() -> None:
    slave = NmtSlave(NODE)
    assert slave.state is NmtState.INITIALISING
    out = slave.boot(0)
    assert len(out) == 1
    assert out[0].arbitration_id == 0x700 + NODE and bytes(out[0].data) == b"\x00"
    assert out[0].dlc == 1 and not out[0].is_extended_id
    assert slave.state is NmtState.PRE_OPERATIONAL
    assert slave.drain_events() == [NmtStateChanged(NmtState.INITIALISING, NmtState.PRE_OPERATIONAL)]
    assert slave.boot(100_000_000) == []  # already booted: nothing more


@pytest.mark.parametrize(
    ("start", "cmd", "end"),
    [
        (NmtState.PRE_OPERATIONAL, NmtCommand.START, NmtState.OPERATIONAL),
        (NmtState.PRE_OPERATIONAL, NmtCommand.STOP, NmtState.STOPPED),
        (NmtState.OPERATIONAL, NmtCommand.ENTER_PRE_OPERATIONAL, NmtState.PRE_OPERATIONAL),
        (NmtState.OPERATIONAL, NmtCommand.STOP, NmtState.STOPPED),
        (NmtState.STOPPED, NmtCommand.START, NmtState.OPERATIONAL),
        (NmtState.STOPPED, NmtCommand.ENTER_PRE_OPERATIONAL, NmtState.PRE_OPERATIONAL),
    ],
)
def test_7_3_2_1_nmt_state_transitions(start: NmtState, cmd: NmtCommand, end: NmtState) -> None:
    slave = booted()
    slave.state = start
    assert slave.on_frame(nmt(cmd), 1_000_000_000) == []
    assert slave.state is end
    assert slave.drain_events() == [NmtStateChanged(start, end)]


def test_7_3_2_1_command_to_the_current_state_changes_nothing() -> None:
    slave = booted()
    slave.on_frame(nmt(NmtCommand.ENTER_PRE_OPERATIONAL), 1_000_000_000)
    assert slave.state is NmtState.PRE_OPERATIONAL
    assert slave.drain_events() == []


def test_7_2_8_3_1_broadcast_and_other_node() -> None:
    slave = booted()
    slave.on_frame(nmt(NmtCommand.START, node=NODE + 1), 1_000_000_000)
    assert slave.state is NmtState.PRE_OPERATIONAL
    slave.on_frame(nmt(NmtCommand.START, node=0), 1_000_000_000)
    assert slave.state is NmtState.OPERATIONAL


@pytest.mark.parametrize(
    "msg",
    [
        frame(0x000, bytes((NmtCommand.START,))),  # DLC 1
        frame(0x000, bytes((NmtCommand.START, NODE, 0))),  # DLC 3
        frame(0x000, b""),
        frame(0x000, bytes((0x03, NODE))),  # no such command
        frame(0x000, bytes((0x00, NODE))),
        frame(0x000, bytes((NmtCommand.START, 200))),  # not a node ID
        frame(0x000, bytes((NmtCommand.START, NODE)), remote=True),
        can.Message(arbitration_id=0x000, data=bytes((NmtCommand.START, NODE)), is_extended_id=True),
        frame(0x001, bytes((NmtCommand.START, NODE))),
    ],
)
def test_7_2_8_3_1_malformed_nmt_command_is_ignored(msg: can.Message) -> None:
    """CiA 301 gives no answer to a malformed NMT frame: no reply, no state change."""
    slave = booted()
    assert slave.on_frame(msg, 1_000_000_000) == []
    assert slave.state is NmtState.PRE_OPERATIONAL
    assert slave.drain_events() == []


@pytest.mark.parametrize(
    ("cmd", "kind"),
    [(NmtCommand.RESET_NODE, ResetKind.NODE), (NmtCommand.RESET_COMMUNICATION, ResetKind.COMMUNICATION)],
)
def test_7_3_2_2_1_reset_asks_owner_then_boots_again(cmd: NmtCommand, kind: ResetKind) -> None:
    slave = booted()
    slave.on_frame(nmt(NmtCommand.START), 1_000_000_000)
    slave.drain_events()
    assert slave.on_frame(nmt(cmd), 2_000_000_000) == []
    assert slave.state is NmtState.INITIALISING
    assert slave.drain_events() == [
        NmtStateChanged(NmtState.OPERATIONAL, NmtState.INITIALISING),
        NmtResetRequested(kind),
    ]
    # the boot is due at once; a host calls process then
    assert slave.next_deadline_ns() == 2_000_000_000
    out = slave.process(2_000_000_000)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x700 + NODE, b"\x00")]
    assert slave.state is NmtState.PRE_OPERATIONAL
    assert slave.next_deadline_ns() is None
    assert slave.process(3_000_000_000) == []


def test_7_3_2_2_1_owner_restores_od_then_boots() -> None:
    """Reset communication restores 0x1000..0x1FFF; reset node also the application area."""
    od = ObjectDictionary(node_id=NODE)
    comm = od.add_variable(0x1017, "Producer heartbeat time", DataType.UNSIGNED16, default=0)
    app = od.add_variable(0x6060, "Modes of operation", DataType.INTEGER8, default=0)
    comm.set(100)
    app.set(8)
    slave = booted()
    slave.on_frame(nmt(NmtCommand.RESET_COMMUNICATION), 1_000_000_000)
    for ev in slave.drain_events():
        if isinstance(ev, NmtResetRequested):
            if ev.kind is ResetKind.NODE:
                od.reset_application()
            od.reset_communication()
            out = slave.boot(1_000_000_000)
    assert comm.get() == 0 and app.get() == 8
    assert bytes(out[0].data) == b"\x00"
    assert slave.next_deadline_ns() is None  # the owner's boot took the pending one


def test_commands_while_initialising_are_not_acted_on() -> None:
    slave = NmtSlave(NODE)
    slave.on_frame(nmt(NmtCommand.START), 0)
    assert slave.state is NmtState.INITIALISING


# CiA 301 7.3.2.2, table "NMT states and communication objects".
_TABLE = {
    CommObject.PDO: {NmtState.OPERATIONAL},
    CommObject.SDO: {NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL},
    CommObject.SYNC: {NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL},
    CommObject.TIME: {NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL},
    CommObject.EMCY: {NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL},
    CommObject.NMT: set(NmtState),
    CommObject.BOOT_UP: {NmtState.INITIALISING},
    CommObject.ERROR_CONTROL: {NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL, NmtState.STOPPED},
}


@pytest.mark.parametrize(("state", "obj"), list(itertools.product(NmtState, CommObject)))
def test_7_3_2_2_nmt_states_and_communication_objects_table(state: NmtState, obj: CommObject) -> None:
    assert service_allowed(state, obj) is (state in _TABLE[obj])


def test_slave_allows_follows_its_state() -> None:
    slave = booted()
    assert not slave.allows(CommObject.PDO) and slave.allows(CommObject.SDO)
    slave.on_frame(nmt(NmtCommand.STOP), 1_000_000_000)
    assert not slave.allows(CommObject.SDO) and slave.allows(CommObject.ERROR_CONTROL)


def test_master_command_frames() -> None:
    """CiA 301 7.2.8.3.1.1: COB-ID 0, [command specifier, node ID]."""
    master = NmtMaster()
    msg = master.command(NmtCommand.START, 3)
    assert msg.arbitration_id == 0 and bytes(msg.data) == b"\x01\x03" and msg.dlc == 2
    assert bytes(master.command(NmtCommand.RESET_COMMUNICATION).data) == b"\x82\x00"
    with pytest.raises(ValueError, match="node ID 128"):
        master.command(NmtCommand.STOP, 128)
    with pytest.raises(ValueError):
        master.command(0x55, 1)  # type: ignore[arg-type]


def test_master_command_drives_a_slave() -> None:
    master, slave = NmtMaster(), booted()
    slave.on_frame(master.command(NmtCommand.START, NODE), 500_000_000)
    assert slave.state is NmtState.OPERATIONAL


def test_master_tracks_boot_up_and_heartbeat_states() -> None:
    """Boot-up (state 0) means the node is now pre-operational (CiA 301 7.2.8.3.2.3)."""
    master = NmtMaster()
    assert master.state_of(NODE) is None
    master.on_frame(frame(0x700 + NODE, b"\x00"), 0)
    assert master.state_of(NODE) is NmtState.PRE_OPERATIONAL
    assert master.drain_events() == [NodeBooted(NODE), NodeStateChanged(NODE, NmtState.PRE_OPERATIONAL)]
    master.on_frame(frame(0x700 + NODE, b"\x7f"), 100_000_000)
    assert master.drain_events() == []  # same state: no event
    master.on_frame(frame(0x700 + NODE, b"\x05"), 200_000_000)
    assert master.state_of(NODE) is NmtState.OPERATIONAL
    assert master.drain_events() == [NodeStateChanged(NODE, NmtState.OPERATIONAL)]
    # a boot-up from a node already pre-operational is still reported
    master.on_frame(frame(0x700 + NODE, b"\x7f"), 300_000_000)
    master.drain_events()
    master.on_frame(frame(0x700 + NODE, b"\x00"), 400_000_000)
    assert master.drain_events() == [NodeBooted(NODE)]
    assert master.nodes == {NODE: NmtState.PRE_OPERATIONAL}


@pytest.mark.parametrize(
    "msg",
    [frame(0x700 + NODE, b"\x05\x00"), frame(0x700 + NODE, b""), frame(0x700 + NODE, b"\x03"),
     frame(0x700, b"\x05"), frame(0x700 + NODE, b"\x05", remote=True)],
)
def test_master_ignores_malformed_error_control(msg: can.Message) -> None:
    master = NmtMaster()
    master.on_frame(msg, 0)
    assert master.nodes == {} and master.drain_events() == []
