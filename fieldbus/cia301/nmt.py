"""Network management: the NMT slave state machine and the NMT master (CiA 301, 7.2.8.3.1, 7.3.2).

The NMT slave is the state machine every CANopen device carries: it boots into
pre-operational (sending the boot-up message), follows the master's node-control
commands, and on a reset asks its owner to restore the object dictionary before
it boots again. Which communication objects may run in which state is
:func:`service_allowed` (CiA 301 7.3.2.2, "NMT states and communication objects").

The NMT master builds node-control frames and follows every node's state from the
boot-up and heartbeat frames it hears.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum

import can

from fieldbus.cia301.cobid import (
    BROADCAST_NODE_ID,
    COB_ID_NMT,
    NODE_ID_MAX,
    NODE_ID_MIN,
    FunctionCode,
    check_node_id,
)
from fieldbus.cia301.service import Event, Service, frame


class NmtState(IntEnum):
    """NMT states, valued as the heartbeat/boot-up frame carries them (CiA 301, 7.2.8.3.2.2)."""

    INITIALISING = 0  # only ever seen on the bus as the boot-up message
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


class NmtCommand(IntEnum):
    """Node-control command specifiers (CiA 301, 7.2.8.3.1.1)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class CommObject(Enum):
    """The communication objects of CiA 301 table "NMT states and communication objects"."""

    PDO = "PDO"
    SDO = "SDO"
    SYNC = "SYNC"
    TIME = "TIME"
    EMCY = "EMCY"
    NMT = "NMT"  # node control
    BOOT_UP = "boot-up"
    ERROR_CONTROL = "error control"  # heartbeat / node guarding


_S = NmtState
_ALLOWED: dict[CommObject, frozenset[NmtState]] = {
    CommObject.PDO: frozenset({_S.OPERATIONAL}),
    CommObject.SDO: frozenset({_S.PRE_OPERATIONAL, _S.OPERATIONAL}),
    CommObject.SYNC: frozenset({_S.PRE_OPERATIONAL, _S.OPERATIONAL}),
    CommObject.TIME: frozenset({_S.PRE_OPERATIONAL, _S.OPERATIONAL}),
    CommObject.EMCY: frozenset({_S.PRE_OPERATIONAL, _S.OPERATIONAL}),
    CommObject.NMT: frozenset(NmtState),
    CommObject.BOOT_UP: frozenset({_S.INITIALISING}),
    CommObject.ERROR_CONTROL: frozenset({_S.PRE_OPERATIONAL, _S.OPERATIONAL, _S.STOPPED}),
}


# The same table by state: the services usable in it. Asked for every frame and every
# deadline query, so it is keyed by the state's int value and held as tuples: a lookup
# then needs no NmtState(...) conversion and no hash of a CommObject (a plain Enum,
# whose hash runs Python code).
_SERVICES_IN_STATE: dict[int, tuple[CommObject, ...]] = {
    int(state): tuple(obj for obj, states in _ALLOWED.items() if state in states) for state in NmtState
}


def service_allowed(state: NmtState, service: CommObject) -> bool:
    """Whether ``service`` may be used in NMT ``state`` (CiA 301, 7.3.2.2)."""
    services = _SERVICES_IN_STATE.get(state)
    if services is not None and service in services:
        return True
    # Not allowed, or not a valid state/service: the table proper (and its errors).
    return NmtState(state) in _ALLOWED[service]


# The node-control transitions of CiA 301 figure "NMT state diagram": (state, command) -> state.
# Resets are handled apart: from every booted state they lead to initialising.
_TRANSITIONS: dict[tuple[NmtState, NmtCommand], NmtState] = {
    (_S.PRE_OPERATIONAL, NmtCommand.START): _S.OPERATIONAL,
    (_S.PRE_OPERATIONAL, NmtCommand.STOP): _S.STOPPED,
    (_S.OPERATIONAL, NmtCommand.ENTER_PRE_OPERATIONAL): _S.PRE_OPERATIONAL,
    (_S.OPERATIONAL, NmtCommand.STOP): _S.STOPPED,
    (_S.STOPPED, NmtCommand.START): _S.OPERATIONAL,
    (_S.STOPPED, NmtCommand.ENTER_PRE_OPERATIONAL): _S.PRE_OPERATIONAL,
}


def next_state(state: NmtState, command: NmtCommand) -> NmtState:
    """The state a booted node is in after ``command`` (same state if the command does not move it)."""
    if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
        return NmtState.INITIALISING
    return _TRANSITIONS.get((state, command), state)


class ResetKind(Enum):
    """What an NMT reset restores (CiA 301, 7.3.2.2.1)."""

    #: Reset application: manufacturer and profile areas, then communication.
    NODE = "node"
    #: Reset communication: the communication area 0x1000..0x1FFF only.
    COMMUNICATION = "communication"


@dataclass(frozen=True)
class NmtStateChanged(Event):
    old: NmtState
    new: NmtState


@dataclass(frozen=True)
class NmtResetRequested(Event):
    """The owner restores the OD (``od.reset_application()`` and/or ``od.reset_communication()``).

    The slave then boots again: at the owner's call to :meth:`NmtSlave.boot`, or
    on its own at the next ``process``.
    """

    kind: ResetKind


def boot_up_frame(node_id: int) -> can.Message:
    """The boot-up message: the heartbeat COB-ID carrying state 0 (CiA 301, 7.2.8.3.2.3)."""
    return frame(FunctionCode.NMT_ERROR_CONTROL + check_node_id(node_id), b"\x00")


class NmtSlave(Service):
    """The NMT state machine of one device.

    ``state`` starts at INITIALISING; :meth:`boot` leaves it. After a reset
    command the slave is INITIALISING again with a boot pending: the owner
    drains :class:`NmtResetRequested`, restores its OD, and calls :meth:`boot`;
    if it does not, ``process`` boots at once (``next_deadline_ns`` says so).
    """

    def __init__(self, node_id: int) -> None:
        super().__init__()
        self.node_id = check_node_id(node_id)
        self.state = NmtState.INITIALISING
        self._boot_due_ns: int | None = None
        self.has_deadline = False  # (Service.has_deadline) a boot is due: _boot_due_ns is set

    def allows(self, service: CommObject) -> bool:
        # service_allowed's fast path, inline: the device asks this for every frame and deadline.
        services = _SERVICES_IN_STATE.get(self.state)
        if services is not None and service in services:
            return True
        return service_allowed(self.state, service)

    def _set_state(self, new: NmtState) -> None:
        if new is not self.state:
            old, self.state = self.state, new
            self.events.append(NmtStateChanged(old, new))

    def enter(self, state: NmtState) -> None:
        """A state change the device makes itself, not by an NMT command: the error behaviour
        0x1029 on a communication error (CiA 301, 7.5.2.32) takes an operational device to
        pre-operational or stopped. Only between the states an NMT command links."""
        if self.state is NmtState.INITIALISING or state is NmtState.INITIALISING:
            raise ValueError(f"NMT state {state.name}: only by a reset or the boot")
        self._set_state(state)

    def schedule_boot(self, due_ns: int) -> None:
        """Initialisation ends at ``due_ns``: ``process`` then boots (a device's reset takes time)."""
        self._boot_due_ns = due_ns
        self.has_deadline = True

    def boot(self, now_ns: int) -> list[can.Message]:
        """Initialisation done: enter pre-operational and send the boot-up message."""
        self._boot_due_ns = None
        self.has_deadline = False
        if self.state is not NmtState.INITIALISING:
            return []
        self._set_state(NmtState.PRE_OPERATIONAL)
        return [boot_up_frame(self.node_id)]

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if msg.arbitration_id != COB_ID_NMT or msg.is_extended_id or msg.is_remote_frame:
            return []
        data = bytes(msg.data)
        # CiA 301 gives a malformed NMT command no answer: it is dropped.
        if len(data) != 2:
            return []
        try:
            command = NmtCommand(data[0])
        except ValueError:
            return []
        if data[1] not in (BROADCAST_NODE_ID, self.node_id):
            return []
        if self.state is NmtState.INITIALISING:
            return []  # not listening yet (and a reset is already under way)
        new = next_state(self.state, command)
        self._set_state(new)
        if new is NmtState.INITIALISING:
            kind = ResetKind.NODE if command is NmtCommand.RESET_NODE else ResetKind.COMMUNICATION
            self.events.append(NmtResetRequested(kind))
            self._boot_due_ns = now_ns
            self.has_deadline = True
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        if self._boot_due_ns is not None and now_ns >= self._boot_due_ns:
            return self.boot(now_ns)
        return []

    def next_deadline_ns(self) -> int | None:
        return self._boot_due_ns


@dataclass(frozen=True)
class NodeBooted(Event):
    node_id: int


@dataclass(frozen=True)
class NodeStateChanged(Event):
    node_id: int
    state: NmtState


class NmtMaster(Service):
    """Builds node-control commands and follows each node's NMT state from its error-control frames.

    A boot-up means the node has just entered pre-operational (CiA 301,
    7.2.8.3.2.3), so that is the state recorded for it.
    """

    def __init__(self) -> None:
        super().__init__()
        self._states: dict[int, NmtState] = {}

    def command(self, cmd: NmtCommand, node_id: int = BROADCAST_NODE_ID) -> can.Message:
        """The NMT node-control frame; node ID 0 addresses every node."""
        cmd = NmtCommand(cmd)
        if node_id != BROADCAST_NODE_ID:
            check_node_id(node_id)
        return frame(COB_ID_NMT, bytes((cmd, node_id)))

    def state_of(self, node_id: int) -> NmtState | None:
        """The last state heard from ``node_id`` (None if never heard)."""
        return self._states.get(node_id)

    @property
    def nodes(self) -> dict[int, NmtState]:
        return dict(self._states)

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        cob = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or cob & 0x780 != FunctionCode.NMT_ERROR_CONTROL:
            return []
        node_id = cob & 0x7F
        if not NODE_ID_MIN <= node_id <= NODE_ID_MAX or len(msg.data) != 1:
            return []
        try:
            # bit 7 is node guarding's toggle bit; a heartbeat sends it as 0
            heard = NmtState(msg.data[0] & 0x7F)
        except ValueError:
            return []
        if heard is NmtState.INITIALISING:
            self.events.append(NodeBooted(node_id))
            heard = NmtState.PRE_OPERATIONAL
        if self._states.get(node_id) is not heard:
            self._states[node_id] = heard
            self.events.append(NodeStateChanged(node_id, heard))
        return []
