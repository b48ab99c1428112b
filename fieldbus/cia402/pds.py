"""The power drive system (PDS) states, the statusword that shows them and the controlword
that commands them (CiA 402-2, 6.3 and 6.4).

The state machine itself, which decides the transitions, is the drive's
(``drives/cia402/state_machine.py``); a master decodes the statusword with
:func:`state_from_statusword` and writes the command words of :data:`COMMAND_WORDS`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntFlag


class PdsState(Enum):
    """The PDS states (CiA 402-2, 6.3.1)."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# --- controlword -------------------------------------------------------------


class ControlwordBit(IntFlag):
    """Bits of the controlword 0x6040 (CiA 402-2, 6.4.1)."""

    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2  # active low: 0 = quick stop requested
    ENABLE_OPERATION = 1 << 3
    OPERATION_MODE_SPECIFIC_4 = 1 << 4
    OPERATION_MODE_SPECIFIC_5 = 1 << 5
    OPERATION_MODE_SPECIFIC_6 = 1 << 6
    FAULT_RESET = 1 << 7  # acts on its 0 -> 1 edge
    HALT = 1 << 8
    OPERATION_MODE_SPECIFIC_9 = 1 << 9


class Command(Enum):
    """The device control commands (CiA 402-2, table "Command coding").

    Two pairs share one bit pattern; the state decides which is meant:
    ``SWITCH_ON`` (0 0111) is "disable operation" in OPERATION_ENABLED, and
    ``ENABLE_OPERATION`` (0 1111) is "switch on + enable operation" in
    READY_TO_SWITCH_ON. The aliases name the same members.
    """

    SHUTDOWN = "shutdown"  # 0 x110
    SWITCH_ON = "switch on"  # 0 0111
    ENABLE_OPERATION = "enable operation"  # 0 1111
    DISABLE_VOLTAGE = "disable voltage"  # 0 xx0x
    QUICK_STOP = "quick stop"  # 0 x01x
    FAULT_RESET = "fault reset"  # 0->1 xxxx
    #: Bit 7 held at 1 (after its edge): the table has bit 7 = 0 in every other
    #: command, so no command is given.
    NONE = "none"

    DISABLE_OPERATION = "switch on"  # alias of SWITCH_ON
    SWITCH_ON_ENABLE_OPERATION = "enable operation"  # alias of ENABLE_OPERATION


#: The word a master writes for each command: the table's bits 0..3 and 7 with every "x" at 0
#: (CiA 402-2, table "Command coding"). FAULT_RESET is the word after the edge: the bit must
#: have been 0 in the word before it.
COMMAND_WORDS: dict[Command, int] = {
    Command.SHUTDOWN: ControlwordBit.ENABLE_VOLTAGE | ControlwordBit.QUICK_STOP,  # 0x06
    Command.SWITCH_ON: (ControlwordBit.SWITCH_ON | ControlwordBit.ENABLE_VOLTAGE
                        | ControlwordBit.QUICK_STOP),  # 0x07
    Command.ENABLE_OPERATION: (ControlwordBit.SWITCH_ON | ControlwordBit.ENABLE_VOLTAGE
                               | ControlwordBit.QUICK_STOP | ControlwordBit.ENABLE_OPERATION),  # 0x0F
    Command.DISABLE_VOLTAGE: 0x00,
    Command.QUICK_STOP: ControlwordBit.ENABLE_VOLTAGE,  # 0x02
    Command.FAULT_RESET: ControlwordBit.FAULT_RESET,  # 0x80
}


def command_word(command: Command, mode_bits: int = 0) -> int:
    """The controlword for ``command`` with the mode-specific bits 4, 5, 6, 8, 9 of ``mode_bits``."""
    return int(COMMAND_WORDS[command]) | (mode_bits & 0x0370)


@dataclass(frozen=True)
class Controlword:
    """A controlword value with its bits named (0x6040)."""

    raw: int

    def __post_init__(self) -> None:
        if not 0 <= self.raw <= 0xFFFF:
            raise ValueError(f"controlword 0x6040 is UNSIGNED16, got {self.raw}")

    def bit(self, flag: ControlwordBit) -> bool:
        return bool(self.raw & flag)

    @property
    def switch_on(self) -> bool:
        return self.bit(ControlwordBit.SWITCH_ON)

    @property
    def enable_voltage(self) -> bool:
        return self.bit(ControlwordBit.ENABLE_VOLTAGE)

    @property
    def quick_stop(self) -> bool:
        """True when a quick stop is *requested* (bit 2 is active low)."""
        return not self.bit(ControlwordBit.QUICK_STOP)

    @property
    def enable_operation(self) -> bool:
        return self.bit(ControlwordBit.ENABLE_OPERATION)

    @property
    def fault_reset(self) -> bool:
        return self.bit(ControlwordBit.FAULT_RESET)

    @property
    def halt(self) -> bool:
        return self.bit(ControlwordBit.HALT)

    @property
    def mode_bits(self) -> int:
        """Bits 4, 5, 6 and 9 as they stand in the word (mode specific, see modes.py)."""
        return self.raw & 0x0270

    def command(self, previous: Controlword | int | None = None) -> Command:
        """Decode bits 0..3 and 7 per the command table; bit 7 needs its rising edge."""
        prev = previous.raw if isinstance(previous, Controlword) else (previous or 0)
        if self.fault_reset:
            return Command.FAULT_RESET if not prev & ControlwordBit.FAULT_RESET else Command.NONE
        low = self.raw & 0x0F
        if not low & 0b0010:
            return Command.DISABLE_VOLTAGE  # 0 xx0x
        if not low & 0b0100:
            return Command.QUICK_STOP  # 0 x01x
        if not low & 0b0001:
            return Command.SHUTDOWN  # 0 x110
        if not low & 0b1000:
            return Command.SWITCH_ON  # 0 0111
        return Command.ENABLE_OPERATION  # 0 1111


# --- statusword --------------------------------------------------------------


class StatuswordBit(IntFlag):
    """Bits of the statusword 0x6041 (CiA 402-2, 6.4.2)."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # active low: 1 = not in quick stop
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    MANUFACTURER_8 = 1 << 8
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    OPERATION_MODE_SPECIFIC_12 = 1 << 12
    OPERATION_MODE_SPECIFIC_13 = 1 << 13
    MANUFACTURER_14 = 1 << 14
    MANUFACTURER_15 = 1 << 15


#: (mask, value) of the state bits, CiA 402-2 table "State coding".
STATE_PATTERNS: dict[PdsState, tuple[int, int]] = {
    PdsState.NOT_READY_TO_SWITCH_ON: (0b0100_1111, 0b0000_0000),  # x0xx 0000
    PdsState.SWITCH_ON_DISABLED: (0b0100_1111, 0b0100_0000),  # x1xx 0000
    PdsState.READY_TO_SWITCH_ON: (0b0110_1111, 0b0010_0001),  # x01x 0001
    PdsState.SWITCHED_ON: (0b0110_1111, 0b0010_0011),  # x01x 0011
    PdsState.OPERATION_ENABLED: (0b0110_1111, 0b0010_0111),  # x01x 0111
    PdsState.QUICK_STOP_ACTIVE: (0b0110_1111, 0b0000_0111),  # x00x 0111
    PdsState.FAULT_REACTION_ACTIVE: (0b0100_1111, 0b0000_1111),  # x0xx 1111
    PdsState.FAULT: (0b0100_1111, 0b0000_1000),  # x0xx 1000
}


def _match_state_pattern(statusword: int) -> PdsState | None:
    for state, (mask, value) in STATE_PATTERNS.items():
        if statusword & mask == value:
            return state
    return None


#: Every pattern's mask lies within the low seven bits: the first match for each of their 128
#: values, worked out once (a master asks for every axis's state several times a cycle).
_STATE_BY_LOW_BITS: tuple[PdsState | None, ...] = tuple(_match_state_pattern(low) for low in range(0x80))


def state_from_statusword(statusword: int) -> PdsState | None:
    """The state a statusword shows, or None if it matches no pattern (a master's view)."""
    return _STATE_BY_LOW_BITS[statusword & 0x7F]


@dataclass(frozen=True)
class Statusword:
    """A statusword value with its bits named (0x6041)."""

    raw: int

    def bit(self, flag: StatuswordBit) -> bool:
        return bool(self.raw & flag)

    @property
    def state(self) -> PdsState | None:
        return state_from_statusword(self.raw)

    @property
    def target_reached(self) -> bool:
        return self.bit(StatuswordBit.TARGET_REACHED)

    @property
    def bit12(self) -> bool:
        return self.bit(StatuswordBit.OPERATION_MODE_SPECIFIC_12)

    @property
    def bit13(self) -> bool:
        return self.bit(StatuswordBit.OPERATION_MODE_SPECIFIC_13)
