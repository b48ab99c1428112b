"""The AL state machine (ETG.1000.6, 6.4.1 state transitions; AL status codes, table "AL Status Codes")."""

from __future__ import annotations

import struct

import pytest

from fieldbus.ethercat.al import (
    AL_ERROR_INDICATION,
    AlState,
    AlStateMachine,
    AlStatusCode,
    transition_allowed,
)
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame
from fieldbus.ethercat.master import AlStateError
from fieldbus.ethercat.slave import SM_BYTES, SM_OUTPUTS, Reg

INIT, P, B, S, OP = AlState.INIT, AlState.PRE_OP, AlState.BOOT, AlState.SAFE_OP, AlState.OP


def at(state: AlState) -> AlStateMachine:
    sm = AlStateMachine()
    path = {INIT: [], P: [P], S: [P, S], OP: [P, S, OP]}[state]
    for step in path:
        sm.control(step)
    assert sm.state is state and not sm.error
    return sm


@pytest.mark.parametrize(("old", "new"), [(INIT, P), (P, S), (S, OP), (OP, S), (OP, P), (OP, INIT), (S, P), (S, INIT), (P, INIT)])
def test_allowed_transitions(old: AlState, new: AlState) -> None:
    """ETG.1000.6 6.4.1: one step up at a time, any step down."""
    sm = at(old)
    sm.control(new)
    assert sm.state is new and not sm.error
    assert sm.status == int(new) and sm.code == 0


@pytest.mark.parametrize(("old", "new"), [(INIT, S), (INIT, OP), (P, OP)])
def test_skipping_a_state_is_refused_with_0x0011(old: AlState, new: AlState) -> None:
    """INIT->SAFE-OP, INIT->OP, PRE-OP->OP: the slave stays, sets the error indication, code 0x0011."""
    sm = at(old)
    sm.control(new)
    assert sm.state is old
    assert sm.status == int(old) | AL_ERROR_INDICATION
    assert sm.code == AlStatusCode.INVALID_REQUESTED_STATE_CHANGE
    assert not transition_allowed(old, new)


def test_unknown_state_is_0x0012_and_bootstrap_is_0x0013() -> None:
    sm = at(INIT)
    sm.control(0x05)
    assert sm.error and sm.code == AlStatusCode.UNKNOWN_REQUESTED_STATE
    sm = at(INIT)
    sm.control(B)
    assert sm.state is INIT and sm.code == AlStatusCode.BOOTSTRAP_NOT_SUPPORTED


def test_error_is_left_only_with_acknowledge_but_a_step_down_is_always_done() -> None:
    """While the error indication is set, up-requests wait for the master's ack (AL control bit 4)."""
    sm = at(P)
    sm.control(OP)  # refused
    sm.control(S)  # not acknowledged: ignored
    assert sm.state is P and sm.error
    sm.control(S | AL_ERROR_INDICATION)  # ack clears the error, and the request is carried out
    assert sm.state is S and not sm.error and sm.code == 0
    sm.local_error(AlStatusCode.SYNC_MANAGER_WATCHDOG, INIT)
    assert sm.state is INIT and sm.error and sm.code == AlStatusCode.SYNC_MANAGER_WATCHDOG


def test_local_error_drops_op_to_safe_op() -> None:
    sm = at(OP)
    sm.local_error(AlStatusCode.SYNC_MANAGER_WATCHDOG)
    assert sm.status == int(S) | AL_ERROR_INDICATION and sm.code == 0x001B
    sm.control(INIT)  # a step down without ack is carried out, the error stays indicated
    assert sm.state is INIT and sm.error


def test_pre_op_needs_the_mailbox_syncmanagers_0x0016(make_line) -> None:  # noqa: ANN001
    """INIT->PRE-OP without SM0/SM1 configured as mailboxes: refused, 0x0016 (invalid mailbox config)."""
    line = make_line(2)
    m = line.master
    line.run(m.assign_station_addresses())
    with pytest.raises(AlStateError, match=r"slave 0 \(station 0x1001\) refused PRE_OP.*0x0016"):
        line.run(m.request_state(AlState.PRE_OP))
    statuses = line.run(m.request_state(AlState.PRE_OP, raise_on_error=False))
    assert all(st.error and st.code == 0x0016 and st.state == INIT for st in statuses)
    line.run(m.configure_mailboxes())
    line.run(m.request_state(AlState.PRE_OP, ack=True))
    assert all(s.state is P for s in line.slaves)


def test_safe_op_checks_the_process_data_syncmanagers_0x001d(make_line) -> None:  # noqa: ANN001
    """PRE-OP->SAFE-OP with SM2's length not the RxPDO length (4 bytes): 0x001D invalid output configuration."""
    line = make_line(1)
    m = line.master
    line.run(m.assign_station_addresses())
    line.run(m.configure_mailboxes())
    line.run(m.request_state(AlState.PRE_OP))
    line.run(m.configure_process_data())
    wrong = struct.pack("<HHBBBB", 0x1100, 6, 0x64, 0, 1, 0)
    line.bus.transfer(EthercatFrame([Datagram.physical(Command.FPWR, 0x1001, Reg.SM + SM_BYTES * SM_OUTPUTS, wrong)]))
    (st,) = line.run(m.request_state(AlState.SAFE_OP, raise_on_error=False))
    assert (st.state, st.error, st.code) == (P, True, AlStatusCode.INVALID_OUTPUT_CONFIGURATION)
    assert line.slaves[0].read_register(Reg.AL_STATUS_CODE, 2) == 0x001D


def test_refused_transition_seen_by_the_master_as_al_status_and_code(make_line) -> None:  # noqa: ANN001
    """PRE-OP->OP through AL control 0x0120: AL status 0x12 (PRE-OP + error), AL status code 0x0011."""
    line = make_line(1)
    m = line.master
    line.run(m.assign_station_addresses())
    line.run(m.configure_mailboxes())
    line.run(m.request_state(AlState.PRE_OP))
    with pytest.raises(AlStateError) as err:
        line.run(m.request_state(AlState.OP))
    assert err.value.status == 0x12 and err.value.code == 0x0011
