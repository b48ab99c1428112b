"""Where each mode of operation's set-points enter the drive's control loops.

:func:`loop_setpoints` says where the set-points and the offset objects enter the control
loops (the "overview" figures of CiA 402-2 clauses 14, 15 and 16). The mode codes and the
meaning of the mode-specific bits are the profile's vocabulary (:mod:`fieldbus.cia402.modes`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from fieldbus.cia402.modes import ModesOfOperation

if TYPE_CHECKING:
    from fieldbus.cia301.od import ObjectDictionary
    from fieldbus.cia402.scaling import ScalingFactors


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
