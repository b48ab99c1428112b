"""The EtherCAT application-layer state machine (ETG.1000.6, 6.4.1; ETG.1000.4 AL control/status).

States INIT 1, PRE-OP 2, BOOT 3, SAFE-OP 4, OP 8 (the AL status register's low
nibble). The master requests a state by writing AL control (0x0120); the slave
answers in AL status (0x0130), with bit 4 "error indication" set and the reason
in AL status code (0x0134) when it refuses.

Allowed transitions (ETG.1000.6, table "State transitions"): INIT->PRE-OP,
INIT->BOOT, BOOT->INIT, PRE-OP->SAFE-OP, SAFE-OP->OP, and every step down
(OP->SAFE-OP/PRE-OP/INIT, SAFE-OP->PRE-OP/INIT, PRE-OP->INIT). Anything else
(INIT->SAFE-OP, INIT->OP, PRE-OP->OP, BOOT->PRE-OP, ...) is refused with
0x0011 "invalid requested state change"; an undefined state code with 0x0012.

While the error indication is set, the slave leaves it only when the master
acknowledges (AL control bit 4); an unacknowledged request to a *lower* state
is still carried out (the error stays indicated), as the SSC does, so a master
can always bring a faulted slave down. Checks of a transition (mailbox,
process-data SyncManagers) are callbacks returning an AL status code or 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

from fieldbus.cia301.service import Event

AL_ERROR_INDICATION = 0x10
AL_STATE_MASK = 0x0F


class AlState(IntEnum):
    INIT = 0x01
    PRE_OP = 0x02
    BOOT = 0x03
    SAFE_OP = 0x04
    OP = 0x08


class AlStatusCode(IntEnum):
    """AL status codes (ETG.1000.6, table "AL Status Codes"), the ones this emulation gives."""

    NO_ERROR = 0x0000
    UNSPECIFIED_ERROR = 0x0001
    INVALID_REQUESTED_STATE_CHANGE = 0x0011
    UNKNOWN_REQUESTED_STATE = 0x0012
    BOOTSTRAP_NOT_SUPPORTED = 0x0013
    INVALID_MAILBOX_CONFIGURATION_PREOP = 0x0016
    INVALID_SYNC_MANAGER_CONFIGURATION = 0x0017
    SYNC_MANAGER_WATCHDOG = 0x001B
    INVALID_OUTPUT_CONFIGURATION = 0x001D
    INVALID_INPUT_CONFIGURATION = 0x001E
    INVALID_DC_SYNC_CONFIGURATION = 0x0030


_ALLOWED: frozenset[tuple[AlState, AlState]] = frozenset({
    (AlState.INIT, AlState.PRE_OP),
    (AlState.INIT, AlState.BOOT),
    (AlState.BOOT, AlState.INIT),
    (AlState.PRE_OP, AlState.SAFE_OP),
    (AlState.PRE_OP, AlState.INIT),
    (AlState.SAFE_OP, AlState.OP),
    (AlState.SAFE_OP, AlState.PRE_OP),
    (AlState.SAFE_OP, AlState.INIT),
    (AlState.OP, AlState.SAFE_OP),
    (AlState.OP, AlState.PRE_OP),
    (AlState.OP, AlState.INIT),
})

#: The order used for "lower state" (BOOT sits beside INIT, below PRE-OP).
_RANK = {AlState.INIT: 0, AlState.BOOT: 0, AlState.PRE_OP: 1, AlState.SAFE_OP: 2, AlState.OP: 3}

TransitionCheck = Callable[[AlState, AlState], int]


def transition_allowed(old: AlState, new: AlState) -> bool:
    return old == new or (old, new) in _ALLOWED


@dataclass(frozen=True)
class AlStateChanged(Event):
    old: AlState
    new: AlState


@dataclass(frozen=True)
class AlTransitionRefused(Event):
    state: AlState
    requested: int
    code: int


class AlStateMachine:
    """The slave side: AL control written -> AL status and AL status code.

    ``check(old, new)`` is asked before an allowed step up; a non-zero AL status
    code refuses it. ``supports_boot`` is False here (no firmware update), so
    INIT->BOOT is refused with 0x0013.
    """

    def __init__(self, check: TransitionCheck | None = None, *, supports_boot: bool = False) -> None:
        self.state = AlState.INIT
        self.error = False
        self.code = int(AlStatusCode.NO_ERROR)
        self.check = check
        self.supports_boot = supports_boot
        self.events: list[Event] = []

    @property
    def status(self) -> int:
        """The AL status register value (0x0130)."""
        return int(self.state) | (AL_ERROR_INDICATION if self.error else 0)

    def control(self, value: int) -> None:
        """AL control (0x0120) was written with ``value``."""
        ack = bool(value & AL_ERROR_INDICATION)
        requested = value & AL_STATE_MASK
        if self.error:
            if ack:
                self.error = False
                self.code = int(AlStatusCode.NO_ERROR)
            else:
                try:
                    target = AlState(requested)
                except ValueError:
                    return
                if _RANK[target] < _RANK[self.state] and transition_allowed(self.state, target):
                    self._enter(target)
                return
        try:
            target = AlState(requested)
        except ValueError:
            self._refuse(requested, AlStatusCode.UNKNOWN_REQUESTED_STATE)
            return
        if target == self.state:
            return
        if not transition_allowed(self.state, target):
            self._refuse(requested, AlStatusCode.INVALID_REQUESTED_STATE_CHANGE)
            return
        if target is AlState.BOOT and not self.supports_boot:
            self._refuse(requested, AlStatusCode.BOOTSTRAP_NOT_SUPPORTED)
            return
        if _RANK[target] > _RANK[self.state] and self.check is not None:
            code = int(self.check(self.state, target))
            if code:
                self._refuse(requested, code)
                return
        self._enter(target)

    def local_error(self, code: int, state: AlState = AlState.SAFE_OP) -> None:
        """The application fails (e.g. a watchdog): fall back to ``state`` (if lower) with the error set."""
        if _RANK[state] < _RANK[self.state]:
            self._enter(state)
        self.error = True
        self.code = int(code)

    def _refuse(self, requested: int, code: int) -> None:
        self.error = True
        self.code = int(code)
        self.events.append(AlTransitionRefused(self.state, requested, int(code)))

    def _enter(self, new: AlState) -> None:
        old, self.state = self.state, new
        self.events.append(AlStateChanged(old, new))

    def drain_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out
