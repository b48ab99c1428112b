"""The CiA 402 power drive system (PDS) finite state automaton.

IEC 61800-7-201 / CiA 402-2, 6.3 "PDS states": the transitions 0..16 of the state
diagram between the eight states, driven by the controlword (0x6040) commands, shown in the
state bits of the statusword (0x6041). The states, the command coding and the state coding
are the profile's vocabulary (:mod:`fieldbus.cia402.pds`), which a master decodes too.

The machine is a plain object: the drive feeds it controlword values and fault
notifications; it answers with the state, the statusword and, where a
transition needs the motor stopped, a :class:`StopAction` that the motion layer
carries out. The physics of the stop (the ramp itself) is not here: the motion
layer reports completion with :meth:`DeviceStateMachine.stop_done` and
:meth:`DeviceStateMachine.fault_reaction_done`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from fieldbus.cia402.pds import (
    STATE_PATTERNS,
    Command,
    Controlword,
    PdsState,
    StatuswordBit,
)

# The statusword bits this machine sets, as plain ints (see statusword()).
_STATE_VALUE = {state: value for state, (_mask, value) in STATE_PATTERNS.items()}
_SW_QUICK_STOP = int(StatuswordBit.QUICK_STOP)
_SW_VOLTAGE_ENABLED = int(StatuswordBit.VOLTAGE_ENABLED)
_SW_WARNING = int(StatuswordBit.WARNING)
_SW_REMOTE = int(StatuswordBit.REMOTE)
_SW_TARGET_REACHED = int(StatuswordBit.TARGET_REACHED)
_SW_INTERNAL_LIMIT = int(StatuswordBit.INTERNAL_LIMIT_ACTIVE)
_SW_BIT12 = int(StatuswordBit.OPERATION_MODE_SPECIFIC_12)
_SW_BIT13 = int(StatuswordBit.OPERATION_MODE_SPECIFIC_13)


# --- option codes: the decided reactions ---------------------------------------


class StopRamp(Enum):
    """Which deceleration the motion layer uses to stop."""

    NONE = "none"  # power stage off, motor coasts
    SLOW_DOWN = "slow down ramp"  # profile deceleration 0x6084
    QUICK_STOP = "quick stop ramp"  # quick stop deceleration 0x6085
    CURRENT_LIMIT = "current limit"  # maximal deceleration at max current 0x6073
    VOLTAGE_LIMIT = "voltage limit"  # maximal deceleration at the voltage limit


class AfterStop(Enum):
    DISABLE = "disable drive function"
    STAY = "stay in the state (quick stop active / operation enabled)"


@dataclass(frozen=True)
class StopAction:
    """What the motion layer must do now: ramp to zero with ``ramp``, then ``after``."""

    ramp: StopRamp
    after: AfterStop


_RAMP_BY_CODE = {
    0: StopRamp.NONE,
    1: StopRamp.SLOW_DOWN,
    2: StopRamp.QUICK_STOP,
    3: StopRamp.CURRENT_LIMIT,
    4: StopRamp.VOLTAGE_LIMIT,
}


def quick_stop_action(option_code: int) -> StopAction:
    """0x605A: codes 1..4 ramp then disable (transition 12); 5..8 ramp and stay (16 possible)."""
    code = int(option_code)
    if code in (0, 1, 2, 3, 4):
        return StopAction(_RAMP_BY_CODE[code], AfterStop.DISABLE)
    if code in (5, 6, 7, 8):
        return StopAction(_RAMP_BY_CODE[code - 4], AfterStop.STAY)
    # Manufacturer-specific (negative) or reserved codes: the safe reading.
    return StopAction(StopRamp.QUICK_STOP, AfterStop.DISABLE)


def shutdown_action(option_code: int) -> StopAction:
    """0x605B shutdown option code (transition 8): 0 disable at once, 1 slow down then disable."""
    ramp = StopRamp.SLOW_DOWN if int(option_code) == 1 else StopRamp.NONE
    return StopAction(ramp, AfterStop.DISABLE)


def disable_operation_action(option_code: int) -> StopAction:
    """0x605C disable operation option code (transition 5): 0 disable at once, 1 slow down then disable."""
    ramp = StopRamp.SLOW_DOWN if int(option_code) == 1 else StopRamp.NONE
    return StopAction(ramp, AfterStop.DISABLE)


def halt_action(option_code: int) -> StopAction:
    """0x605D halt option code (controlword bit 8): 1..4 ramp, stay in operation enabled."""
    code = int(option_code)
    ramp = _RAMP_BY_CODE[code] if code in (1, 2, 3, 4) else StopRamp.SLOW_DOWN
    return StopAction(ramp, AfterStop.STAY)


def fault_reaction_action(option_code: int) -> StopAction:
    """0x605E fault reaction option code: 0 coast, 1..4 ramp; then disable (transition 14)."""
    code = int(option_code)
    return StopAction(_RAMP_BY_CODE.get(code, StopRamp.QUICK_STOP), AfterStop.DISABLE)


# --- the machine --------------------------------------------------------------

#: Transition number -> (from, to); 13 leaves every non-fault state.
TRANSITIONS: dict[int, tuple[PdsState | None, PdsState]] = {
    0: (None, PdsState.NOT_READY_TO_SWITCH_ON),
    1: (PdsState.NOT_READY_TO_SWITCH_ON, PdsState.SWITCH_ON_DISABLED),
    2: (PdsState.SWITCH_ON_DISABLED, PdsState.READY_TO_SWITCH_ON),
    3: (PdsState.READY_TO_SWITCH_ON, PdsState.SWITCHED_ON),
    4: (PdsState.SWITCHED_ON, PdsState.OPERATION_ENABLED),
    5: (PdsState.OPERATION_ENABLED, PdsState.SWITCHED_ON),
    6: (PdsState.SWITCHED_ON, PdsState.READY_TO_SWITCH_ON),
    7: (PdsState.READY_TO_SWITCH_ON, PdsState.SWITCH_ON_DISABLED),
    8: (PdsState.OPERATION_ENABLED, PdsState.READY_TO_SWITCH_ON),
    9: (PdsState.OPERATION_ENABLED, PdsState.SWITCH_ON_DISABLED),
    10: (PdsState.SWITCHED_ON, PdsState.SWITCH_ON_DISABLED),
    11: (PdsState.OPERATION_ENABLED, PdsState.QUICK_STOP_ACTIVE),
    12: (PdsState.QUICK_STOP_ACTIVE, PdsState.SWITCH_ON_DISABLED),
    13: (None, PdsState.FAULT_REACTION_ACTIVE),
    14: (PdsState.FAULT_REACTION_ACTIVE, PdsState.FAULT),
    15: (PdsState.FAULT, PdsState.SWITCH_ON_DISABLED),
    16: (PdsState.QUICK_STOP_ACTIVE, PdsState.OPERATION_ENABLED),
}

_FAULT_STATES = (PdsState.FAULT_REACTION_ACTIVE, PdsState.FAULT)


class DeviceStateMachine:
    """The PDS state machine of one axis (CiA 402-2, 6.3).

    Construction is power-on: transition 0 enters NOT_READY_TO_SWITCH_ON, and
    transition 1 (self-test and initialisation done) follows at once unless
    ``auto_initialise=False``, in which case the drive calls :meth:`initialised`.

    Option codes are plain attributes (the node keeps them in step with
    0x605A..0x605E). ``transitions`` records the numbers taken, in order, for
    tests and traces; :attr:`stop_action` is what the motion layer must do now.
    """

    def __init__(self, *, auto_initialise: bool = True) -> None:
        self.state = PdsState.NOT_READY_TO_SWITCH_ON
        self.transitions: list[int] = [0]
        self.quick_stop_option_code = 2
        self.shutdown_option_code = 0
        self.disable_operation_option_code = 1
        self.halt_option_code = 1
        self.fault_reaction_option_code = 2
        #: 0x603F: the code of the last fault (CiA 301 EMCY error code), 0 after a reset.
        self.error_code = 0
        #: Statusword bit 4 follows the DC-link; the emulated supply is present.
        self.dc_link_present = True
        self.warning = False
        #: Set while the motion layer must stop the motor; cleared by stop_done().
        self.stop_action: StopAction | None = None
        self._quick_stop_after = AfterStop.DISABLE
        self._last_controlword = 0
        if auto_initialise:
            self.initialised()

    # --- inputs ----------------------------------------------------------------
    def initialised(self) -> None:
        """Transition 1: initialisation complete (automatic)."""
        if self.state is PdsState.NOT_READY_TO_SWITCH_ON:
            self._go(1)

    def apply(self, controlword: int | Controlword) -> PdsState:
        """Act on a controlword written to 0x6040; returns the new state."""
        cw = controlword if isinstance(controlword, Controlword) else Controlword(int(controlword))
        cmd = cw.command(self._last_controlword)
        self._last_controlword = cw.raw
        s = self.state
        if cmd is Command.FAULT_RESET:
            if s is PdsState.FAULT:
                self.error_code = 0
                self._go(15)
            else:
                # Outside FAULT the edge only acknowledges warnings.
                self.warning = False
            return self.state
        if cmd is Command.NONE or s in _FAULT_STATES or s is PdsState.NOT_READY_TO_SWITCH_ON:
            return self.state
        if s is PdsState.SWITCH_ON_DISABLED:
            if cmd is Command.SHUTDOWN:
                self._go(2)
        elif s is PdsState.READY_TO_SWITCH_ON:
            if cmd is Command.SWITCH_ON:
                self._go(3)
            elif cmd is Command.ENABLE_OPERATION:  # switch on + enable operation
                self._go(3)
                self._go(4)
            elif cmd in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
                self._go(7)
        elif s is PdsState.SWITCHED_ON:
            if cmd is Command.ENABLE_OPERATION:
                self._go(4)
            elif cmd is Command.SHUTDOWN:
                self._go(6)
            elif cmd in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
                self._go(10)
        elif s is PdsState.OPERATION_ENABLED:
            if cmd is Command.DISABLE_OPERATION:
                self.stop_action = disable_operation_action(self.disable_operation_option_code)
                self._go(5)
            elif cmd is Command.SHUTDOWN:
                self.stop_action = shutdown_action(self.shutdown_option_code)
                self._go(8)
            elif cmd is Command.DISABLE_VOLTAGE:
                # The power stage is switched off: the motor coasts whatever the options.
                self.stop_action = StopAction(StopRamp.NONE, AfterStop.DISABLE)
                self._go(9)
            elif cmd is Command.QUICK_STOP:
                action = quick_stop_action(self.quick_stop_option_code)
                self.stop_action = action
                # Latched: changing 0x605A during the stop does not change this reaction.
                self._quick_stop_after = action.after
                self._go(11)
                if action.ramp is StopRamp.NONE:
                    # Code 0: disable drive function at once, nothing to wait for.
                    self._go(12)
        elif s is PdsState.QUICK_STOP_ACTIVE:
            if cmd is Command.DISABLE_VOLTAGE:
                self.stop_action = StopAction(StopRamp.NONE, AfterStop.DISABLE)
                self._go(12)
            elif cmd is Command.ENABLE_OPERATION and self._quick_stop_stays():
                self.stop_action = None
                self._go(16)
        return self.state

    def stop_done(self) -> PdsState:
        """The motion layer reports the motor stopped after :attr:`stop_action`.

        In QUICK_STOP_ACTIVE with codes 1..4 this is transition 12; with 5..8 the
        machine stays (leave by enable operation, 16, or disable voltage, 12).
        The code is the one 0x605A held when the quick stop began.
        """
        self.stop_action = None
        if self.state is PdsState.QUICK_STOP_ACTIVE and not self._quick_stop_stays():
            self._go(12)
        return self.state

    def fault(self, error_code: int) -> StopAction | None:
        """A fault is detected (transition 13); returns the reaction to carry out.

        In FAULT_REACTION_ACTIVE or FAULT a further fault changes nothing but is
        not lost: the first error code is kept (it names the cause).
        """
        if self.state in _FAULT_STATES:
            return None
        moving = self.state in (PdsState.OPERATION_ENABLED, PdsState.QUICK_STOP_ACTIVE)
        action = (fault_reaction_action(self.fault_reaction_option_code) if moving
                  else StopAction(StopRamp.NONE, AfterStop.DISABLE))
        self.error_code = int(error_code)
        self.stop_action = action
        self._go(13)
        return action

    def fault_reaction_done(self) -> PdsState:
        """The fault reaction's stop is complete (transition 14)."""
        if self.state is PdsState.FAULT_REACTION_ACTIVE:
            self.stop_action = None
            self._go(14)
        return self.state

    # --- outputs ---------------------------------------------------------------
    @property
    def drive_function_enabled(self) -> bool:
        """The loops act on the motor (torque may be applied)."""
        s = self.state
        if s in (PdsState.OPERATION_ENABLED, PdsState.QUICK_STOP_ACTIVE):
            return True
        if s is PdsState.FAULT_REACTION_ACTIVE:
            return self.stop_action is not None and self.stop_action.ramp is not StopRamp.NONE
        return False

    @property
    def power_stage_on(self) -> bool:
        """High voltage applied to the motor stage (switched on and beyond)."""
        return self.state in (PdsState.SWITCHED_ON, PdsState.OPERATION_ENABLED,
                              PdsState.QUICK_STOP_ACTIVE) or self.drive_function_enabled

    def statusword(self, *, target_reached: bool = False, internal_limit: bool = False,
                   bit12: bool = False, bit13: bool = False, manufacturer: int = 0) -> int:
        """Statusword 0x6041: state bits from the state, the rest from the arguments.

        ``manufacturer`` supplies bits 8, 14 and 15 (others in it are ignored).
        """
        s = self.state
        # Plain ints: IntFlag arithmetic costs microseconds and this runs every cycle.
        word = _STATE_VALUE[s] | _SW_REMOTE
        if s is not PdsState.QUICK_STOP_ACTIVE:
            word |= _SW_QUICK_STOP  # active low: 1 = no quick stop
        if self.dc_link_present:
            word |= _SW_VOLTAGE_ENABLED
        if self.warning:
            word |= _SW_WARNING
        if target_reached:
            word |= _SW_TARGET_REACHED
        if internal_limit:
            word |= _SW_INTERNAL_LIMIT
        if bit12:
            word |= _SW_BIT12
        if bit13:
            word |= _SW_BIT13
        return word | (manufacturer & 0xC100)

    # --- internals ---------------------------------------------------------------
    def _quick_stop_stays(self) -> bool:
        return self._quick_stop_after is AfterStop.STAY

    def _go(self, number: int) -> None:
        src, dst = TRANSITIONS[number]
        if src is not None and src is not self.state:
            raise AssertionError(f"transition {number} taken from {self.state}")
        self.state = dst
        self.transitions.append(number)
