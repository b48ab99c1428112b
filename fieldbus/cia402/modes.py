"""Modes of operation (0x6060/0x6061/0x6502) and the meaning of their mode-specific bits.

CiA 402-2 clauses: 6.4.1/6.4.2 (mode-specific controlword bits 4, 5, 6, 8, 9 and statusword
bits 10, 12, 13), 6.5 (modes of operation and supported drive modes), 11 profile position,
12 homing, 13 profile velocity, 14-16 cyclic synchronous position / velocity / torque.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from fieldbus.cia402.pds import ControlwordBit, StatuswordBit


class ModesOfOperation(IntEnum):
    """Values of 0x6060 / 0x6061 (CiA 402-2, 6.5.1); 0 = no mode assigned."""

    NO_MODE = 0
    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    HOMING = 6
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


#: Bit of 0x6502 supported drive modes for each mode (CiA 402-2, 6.5.3).
SUPPORTED_MODE_BIT: dict[ModesOfOperation, int] = {
    ModesOfOperation.PROFILE_POSITION: 0,
    ModesOfOperation.PROFILE_VELOCITY: 2,
    ModesOfOperation.HOMING: 5,
    ModesOfOperation.CYCLIC_SYNC_POSITION: 7,
    ModesOfOperation.CYCLIC_SYNC_VELOCITY: 8,
    ModesOfOperation.CYCLIC_SYNC_TORQUE: 9,
}


def supported_modes_mask(modes: list[ModesOfOperation] | tuple[ModesOfOperation, ...] | None = None) -> int:
    """The 0x6502 value for ``modes`` (all six modes above by default)."""
    if modes is None:
        modes = tuple(SUPPORTED_MODE_BIT)
    mask = 0
    for m in modes:
        mask |= 1 << SUPPORTED_MODE_BIT[ModesOfOperation(m)]
    return mask


def modes_in_mask(mask: int) -> list[ModesOfOperation]:
    return [m for m, bit in SUPPORTED_MODE_BIT.items() if mask >> bit & 1]


# --- the mode-specific bits a master uses, by name -------------------------------------------
#: Homing mode, controlword bit 4: homing operation start (rising edge), CiA 402-2 12.x.
HOMING_OPERATION_START = ControlwordBit.OPERATION_MODE_SPECIFIC_4
#: Homing mode, statusword bit 12: homing attained; bit 13: homing error (CiA 402-2 12.x).
HOMING_ATTAINED = StatuswordBit.OPERATION_MODE_SPECIFIC_12
HOMING_ERROR = StatuswordBit.OPERATION_MODE_SPECIFIC_13


@dataclass(frozen=True)
class ModeBits:
    """The meaning of the mode-specific bits in one mode (None = reserved)."""

    controlword: dict[int, str]
    statusword: dict[int, str]


#: Mode-specific controlword / statusword bits (CiA 402-2: 11.x pp, 12.x hm,
#: 13.x pv, 14-16 csp/csv/cst). Statusword bit 10 is listed where its meaning
#: depends on the mode.
MODE_BITS: dict[ModesOfOperation, ModeBits] = {
    ModesOfOperation.PROFILE_POSITION: ModeBits(
        controlword={4: "new set-point (rising edge)", 5: "change set immediately",
                     6: "absolute (0) / relative (1)", 8: "halt", 9: "change on set-point"},
        statusword={10: "target reached", 12: "set-point acknowledge", 13: "following error"},
    ),
    ModesOfOperation.PROFILE_VELOCITY: ModeBits(
        controlword={8: "halt"},
        # Bit 12 "speed": 1 = speed is zero (|v| within 0x606F for 0x6070), 0 = not zero.
        statusword={10: "target reached", 12: "speed", 13: "max slippage error"},
    ),
    ModesOfOperation.HOMING: ModeBits(
        controlword={4: "homing operation start (rising edge)", 8: "halt"},
        statusword={10: "target reached", 12: "homing attained", 13: "homing error"},
    ),
    ModesOfOperation.CYCLIC_SYNC_POSITION: ModeBits(
        controlword={8: "halt"},
        statusword={12: "drive follows the command value (0 = target position ignored)",
                    13: "following error"},
    ),
    ModesOfOperation.CYCLIC_SYNC_VELOCITY: ModeBits(
        controlword={8: "halt"},
        statusword={12: "drive follows the command value (0 = target velocity ignored)"},
    ),
    ModesOfOperation.CYCLIC_SYNC_TORQUE: ModeBits(
        controlword={8: "halt"},
        statusword={12: "drive follows the command value (0 = target torque ignored)"},
    ),
}
