"""Modes of operation (0x6060/0x6061/0x6502) and their mode-specific bits.

CiA 402-2 clauses: 6.4.1/6.4.2 (mode-specific controlword bits 4, 5, 6, 8, 9
and statusword bits 10, 12, 13), 11 profile position, 12 homing, 13 profile
velocity, 14-16 cyclic synchronous position / velocity / torque.

:func:`loop_setpoints` says where the set-points and the offset objects enter
the control loops (the "overview" figures of clauses 14, 15 and 16).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # objects.py imports this module at run time
    from drives.cia402.objects import ScalingFactors
    from fieldbus.cia301.od import ObjectDictionary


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
    """The 0x6502 value for ``modes`` (all six this drive implements by default)."""
    if modes is None:
        modes = tuple(SUPPORTED_MODE_BIT)
    mask = 0
    for m in modes:
        mask |= 1 << SUPPORTED_MODE_BIT[ModesOfOperation(m)]
    return mask


def modes_in_mask(mask: int) -> list[ModesOfOperation]:
    return [m for m, bit in SUPPORTED_MODE_BIT.items() if mask >> bit & 1]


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


def is_cyclic(mode: int) -> bool:
    return mode in (ModesOfOperation.CYCLIC_SYNC_POSITION, ModesOfOperation.CYCLIC_SYNC_VELOCITY,
                    ModesOfOperation.CYCLIC_SYNC_TORQUE)


@dataclass(frozen=True)
class LoopSetpoints:
    """What the cascade gets this cycle, in SI.

    ``position_m`` is None when the position loop is open (csv, cst, pv);
    ``velocity_m_s`` is the velocity feed-forward when the position loop is
    closed, the velocity demand when it is not (None when open, cst);
    ``force_n`` is the torque feed-forward (or demand in cst), as force at the load.
    """

    position_m: float | None
    velocity_m_s: float | None
    force_n: float


def loop_setpoints(
    mode: int,
    *,
    target_position_m: float = 0.0,
    target_velocity_m_s: float = 0.0,
    target_force_n: float = 0.0,
    velocity_offset_m_s: float = 0.0,
    force_offset_n: float = 0.0,
    profile_position_m: float | None = None,
    profile_velocity_m_s: float = 0.0,
) -> LoopSetpoints:
    """Where the set-points and 0x60B1/0x60B2 enter the loops, per mode.

    CiA 402-2, clause 14 (csp overview figure): target position 0x607A is the
    position demand; velocity offset 0x60B1 is added as velocity feed-forward
    and torque offset 0x60B2 as torque feed-forward. Clause 15 (csv): the
    velocity demand is 0x60FF + 0x60B1; 0x60B2 is the torque feed-forward.
    Clause 16 (cst): the torque demand is 0x6071 + 0x60B2. Profile modes
    (clauses 11, 13): the trajectory generator's position and velocity are the
    demand and the feed-forward; this drive adds 0x60B1/0x60B2 there too (the
    standard defines them for the cyclic modes only; adding a zero is harmless).

    Values are SI (m, m/s, N); convert the OD's counts with ScalingFactors first.
    """
    m = int(mode)
    if m == ModesOfOperation.CYCLIC_SYNC_POSITION:
        return LoopSetpoints(target_position_m, velocity_offset_m_s, force_offset_n)
    if m == ModesOfOperation.CYCLIC_SYNC_VELOCITY:
        return LoopSetpoints(None, target_velocity_m_s + velocity_offset_m_s, force_offset_n)
    if m == ModesOfOperation.CYCLIC_SYNC_TORQUE:
        return LoopSetpoints(None, None, target_force_n + force_offset_n)
    if m in (ModesOfOperation.PROFILE_POSITION, ModesOfOperation.HOMING):
        return LoopSetpoints(profile_position_m, profile_velocity_m_s + velocity_offset_m_s,
                             force_offset_n)
    if m == ModesOfOperation.PROFILE_VELOCITY:
        return LoopSetpoints(None, profile_velocity_m_s + velocity_offset_m_s, force_offset_n)
    raise ValueError(f"modes of operation 0x6060 = {m} has no set-point path")


def loop_setpoints_from_od(od: ObjectDictionary, scaling: ScalingFactors, mode: int | None = None,
                           *, profile_position_m: float | None = None,
                           profile_velocity_m_s: float = 0.0) -> LoopSetpoints:
    """:func:`loop_setpoints` reading 0x607A, 0x60FF, 0x6071, 0x60B1, 0x60B2 (and 0x6061) from ``od``."""
    get, sc = od.get, scaling
    if mode is None:
        mode = int(get(0x6061))
    return loop_setpoints(
        mode,
        target_position_m=sc.counts_to_position(get(0x607A)),
        target_velocity_m_s=sc.counts_to_velocity(get(0x60FF)),
        target_force_n=sc.per_mille_to_force(get(0x6071)),
        velocity_offset_m_s=sc.counts_to_velocity(get(0x60B1)),
        force_offset_n=sc.per_mille_to_force(get(0x60B2)),
        profile_position_m=profile_position_m,
        profile_velocity_m_s=profile_velocity_m_s,
    )
