"""Arbitrary frames into the NMT, heartbeat, SYNC and EMCY services.

A bus can carry anything. Whatever arrives, a CiA 301 service must not raise
(bus-caused errors are events, never exceptions), the NMT slave must stay in a
state of CiA 301 7.3.2, and it may move only along the NMT state diagram:
e.g. STOPPED -> OPERATIONAL only on a well-formed START addressed to it.
"""

from __future__ import annotations

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldbus.cia301.emcy import EmcyConsumer, EmcyReceived, MalformedEmcy
from fieldbus.cia301.heartbeat import HeartbeatConsumer, add_heartbeat_objects, consumer_entry
from fieldbus.cia301.nmt import NmtCommand, NmtSlave, NmtState
from fieldbus.cia301.od import ObjectDictionary
from fieldbus.cia301.sync import SyncConsumer, SyncLengthError, SyncReceived, add_sync_objects

NODE = 5
SETTINGS = settings(max_examples=150, deadline=None)


@st.composite
def any_frame(draw: st.DrawFn) -> can.Message:
    # NMT, SYNC/EMCY and heartbeat identifiers are drawn often, so the interesting paths are hit.
    cob = draw(st.one_of(st.sampled_from([0x000, 0x080, 0x085, 0x700 + NODE, 0x709]),
                         st.integers(0, 0x7FF)))
    dlc = draw(st.integers(0, 8))
    data = draw(st.binary(min_size=dlc, max_size=dlc))
    remote = draw(st.booleans()) and draw(st.booleans())
    return can.Message(arbitration_id=cob, data=data, dlc=dlc, is_remote_frame=remote,
                       is_extended_id=draw(st.integers(0, 9)) == 0)


@st.composite
def nmt_like_frame(draw: st.DrawFn) -> can.Message:
    """Mostly well-formed NMT commands, to us, to all, or to another node; some with a wrong DLC."""
    data = bytes([draw(st.sampled_from([*NmtCommand, 0x00, 0x03, 0xFF])),
                  draw(st.sampled_from([0, NODE, NODE + 1, 0x80]))])
    data += draw(st.sampled_from([b"", b"", b"", b"\x00"]))
    if draw(st.integers(0, 5)) == 0:
        data = data[:1]
    return can.Message(arbitration_id=0x000, data=data, is_extended_id=False)


frames = st.one_of(any_frame(), nmt_like_frame())


_C, _S = NmtCommand, NmtState
_RESETS = {_C.RESET_NODE, _C.RESET_COMMUNICATION}
# CiA 301 7.3.2.1, figure "NMT state diagram": (from, to) -> the commands that make that move.
ALLOWED: dict[tuple[NmtState, NmtState], set[NmtCommand]] = {
    (_S.PRE_OPERATIONAL, _S.OPERATIONAL): {_C.START},
    (_S.PRE_OPERATIONAL, _S.STOPPED): {_C.STOP},
    (_S.OPERATIONAL, _S.PRE_OPERATIONAL): {_C.ENTER_PRE_OPERATIONAL},
    (_S.OPERATIONAL, _S.STOPPED): {_C.STOP},
    (_S.STOPPED, _S.OPERATIONAL): {_C.START},
    (_S.STOPPED, _S.PRE_OPERATIONAL): {_C.ENTER_PRE_OPERATIONAL},
    (_S.PRE_OPERATIONAL, _S.INITIALISING): _RESETS,
    (_S.OPERATIONAL, _S.INITIALISING): _RESETS,
    (_S.STOPPED, _S.INITIALISING): _RESETS,
}


def _well_formed_command(msg: can.Message) -> NmtCommand | None:
    if msg.arbitration_id or msg.is_extended_id or msg.is_remote_frame or len(msg.data) != 2:
        return None
    if msg.data[1] not in (0, NODE) or msg.data[0] not in set(NmtCommand):
        return None
    return NmtCommand(msg.data[0])


steps = st.lists(st.tuples(frames, st.integers(0, 500_000_000)), min_size=1, max_size=40)  # (frame, dt_ns)
# only well-formed commands to us or to all: walks the whole state diagram in a few examples
command_steps = st.lists(
    st.tuples(st.builds(lambda c, n: can.Message(arbitration_id=0, data=bytes((c, n)), is_extended_id=False),
                        st.sampled_from(NmtCommand), st.sampled_from([0, NODE])),
              st.integers(0, 500_000_000)),
    min_size=2, max_size=20,
)


@SETTINGS
@given(st.one_of(steps, command_steps))
def test_nmt_slave_only_moves_along_the_state_diagram(seq: list[tuple[can.Message, int]]) -> None:
    slave = NmtSlave(NODE)
    slave.boot(0)
    now = 0
    for msg, dt in seq:
        now += dt
        before = slave.state
        out = slave.on_frame(msg, now)
        assert out == []  # CiA 301: NMT commands are never answered
        assert isinstance(slave.state, NmtState)
        cmd = _well_formed_command(msg)
        after = slave.state
        if after is not before:
            assert cmd in ALLOWED[(before, after)]
        elif cmd is not None:
            # a command that names a move from this state must have made it
            assert all(cmd not in cmds for (frm, _), cmds in ALLOWED.items() if frm is before)
        if slave.state is NmtState.INITIALISING:
            # the boot-up follows the reset at once
            boot = slave.process(now)
            assert [(m.arbitration_id, bytes(m.data)) for m in boot] == [(0x700 + NODE, b"\x00")]
            assert slave.state is NmtState.PRE_OPERATIONAL
        assert slave.next_deadline_ns() is None


@SETTINGS
@given(steps)
def test_consumers_never_raise(seq: list[tuple[can.Message, int]]) -> None:
    od = ObjectDictionary(node_id=1)
    add_heartbeat_objects(od)
    add_sync_objects(od)
    od.set(0x1016, 1, consumer_entry(NODE, 100))
    od.set(0x1016, 2, consumer_entry(9, 50))
    od.set(0x1019, 0, 8)
    od.set(0x1006, 0, 1000)
    hb = HeartbeatConsumer(od)
    sync = SyncConsumer(od, loss_periods=2)
    emcy = EmcyConsumer()
    now = 0
    for msg, dt in seq:
        now += dt
        for service in (hb, sync, emcy):
            assert service.on_frame(msg, now) == []
            assert service.process(now) == []
            deadline = service.next_deadline_ns()
            assert deadline is None or deadline > now
        for state in (hb.state_of(NODE), hb.state_of(9)):
            assert state is None or isinstance(state, NmtState)
    for ev in sync.drain_events():
        if isinstance(ev, SyncReceived):
            assert ev.counter is not None and 0 <= ev.counter <= 255
        elif isinstance(ev, SyncLengthError):
            assert ev.expected_length == 1 and ev.length != 1
    for ev in emcy.drain_events():
        if isinstance(ev, EmcyReceived):
            assert 1 <= ev.node_id <= 127 and len(ev.data) == 5
        else:
            assert isinstance(ev, MalformedEmcy) and len(ev.data) != 8
