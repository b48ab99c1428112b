"""The factor group (0x608F, 0x6091, 0x6092) and the rated torque 0x6076: SI at the load <-> the
drive's counts and per mille (CiA 402-2, 6.x "factor group").

The drive converts its OD values with it; the master converts its set-points with the same
factors, so both agree on what a count is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fieldbus.cia402.objects import (
    FEED_CONSTANT,
    GEAR_RATIO,
    MOTOR_RATED_TORQUE,
    POSITION_ENCODER_RESOLUTION,
)

if TYPE_CHECKING:
    from fieldbus.cia301.od import ObjectDictionary


@dataclass(frozen=True)
class ScalingFactors:
    """SI at the load <-> counts (encoder increments) via the factor group.

    counts per metre = (0x608F:1 / 0x608F:2) x (0x6091:1 / 0x6091:2) / (feed / 0x6092:2),
    with the feed 0x6092:1 in µm. Force at the load <-> motor torque through the
    lead: torque = force x lead / (2 pi), lead = metres of travel per motor
    revolution; 0x6071/0x6077 are per mille of 0x6076 (mNm).
    """

    encoder_increments: int = 10_000
    motor_revolutions: int = 1
    gear_motor_revolutions: int = 1
    gear_shaft_revolutions: int = 1
    feed_um: int = 10_000
    feed_shaft_revolutions: int = 1
    rated_torque_mnm: int = 1_000

    def __post_init__(self) -> None:
        for name in ("encoder_increments", "motor_revolutions", "gear_motor_revolutions",
                     "gear_shaft_revolutions", "feed_um", "feed_shaft_revolutions",
                     "rated_torque_mnm"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"ScalingFactors.{name} must be positive, got {getattr(self, name)}")

    @classmethod
    def from_od(cls, od: ObjectDictionary) -> ScalingFactors:
        return cls(
            encoder_increments=int(od.get(POSITION_ENCODER_RESOLUTION, 1)),
            motor_revolutions=int(od.get(POSITION_ENCODER_RESOLUTION, 2)),
            gear_motor_revolutions=int(od.get(GEAR_RATIO, 1)),
            gear_shaft_revolutions=int(od.get(GEAR_RATIO, 2)),
            feed_um=int(od.get(FEED_CONSTANT, 1)), feed_shaft_revolutions=int(od.get(FEED_CONSTANT, 2)),
            rated_torque_mnm=int(od.get(MOTOR_RATED_TORQUE)),
        )

    @property
    def counts_per_motor_rev(self) -> float:
        return self.encoder_increments / self.motor_revolutions

    @property
    def lead_m_per_motor_rev(self) -> float:
        """Travel of the load per motor revolution."""
        shaft_per_motor = self.gear_shaft_revolutions / self.gear_motor_revolutions
        feed_m_per_shaft = self.feed_um * 1e-6 / self.feed_shaft_revolutions
        return shaft_per_motor * feed_m_per_shaft

    @property
    def counts_per_m(self) -> float:
        return self.counts_per_motor_rev / self.lead_m_per_motor_rev

    # position, velocity, acceleration: the same factor; rounding only for OD integers
    def position_to_counts(self, position_m: float) -> int:
        return round(position_m * self.counts_per_m)

    def counts_to_position(self, counts: float) -> float:
        return counts / self.counts_per_m

    def velocity_to_counts(self, velocity_m_s: float) -> int:
        return round(velocity_m_s * self.counts_per_m)

    def counts_to_velocity(self, counts_s: float) -> float:
        return counts_s / self.counts_per_m

    def acceleration_to_counts(self, acceleration_m_s2: float) -> int:
        return round(acceleration_m_s2 * self.counts_per_m)

    def counts_to_acceleration(self, counts_s2: float) -> float:
        return counts_s2 / self.counts_per_m

    @property
    def newton_per_mille(self) -> float:
        """Force at the load that one per mille of rated torque makes."""
        torque_nm = self.rated_torque_mnm * 1e-3 * 1e-3
        return torque_nm * 2.0 * math.pi / self.lead_m_per_motor_rev

    def force_to_per_mille(self, force_n: float) -> int:
        return round(force_n / self.newton_per_mille)

    def per_mille_to_force(self, per_mille: float) -> float:
        return per_mille * self.newton_per_mille

    def torque_to_per_mille(self, torque_nm: float) -> int:
        return round(torque_nm / (self.rated_torque_mnm * 1e-6))

    def per_mille_to_torque(self, per_mille: float) -> float:
        return per_mille * self.rated_torque_mnm * 1e-6
