"""The CiA 402 profile objects of one axis, and the SI <-> counts scaling.

Object types, access and PDO mapping follow CiA 402-2 clause 6..16 object
descriptions. Units: this drive's position unit is one encoder increment
("counts"), so 0x6064 and 0x6063 agree (no user scaling, factor group
0x608F/0x6091/0x6092 relates counts to the load). Velocities are counts/s,
accelerations counts/s^2, torques per mille of the motor rated torque 0x6076,
currents per mille of the motor rated current 0x6075.

SI inside, counts at the OD boundary: :class:`ScalingFactors` converts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from drives.cia402.homing import Homing
from drives.cia402.modes import ModesOfOperation, modes_in_mask, supported_modes_mask
from drives.cia402.profile import ProfilePosition, ProfileVelocity
from drives.cia402.state_machine import DeviceStateMachine
from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType, Variable

I8, I16, I32 = DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32
U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
RO, RW, RWW, RWR = AccessType.RO, AccessType.RW, AccessType.RWW, AccessType.RWR


@dataclass(frozen=True)
class AxisDefaults:
    """Defaults of the axis-dependent objects (a ball-screw linear axis)."""

    encoder_increments: int = 10_000  # 0x608F:1 per ...
    motor_revolutions: int = 1  # 0x608F:2
    gear_motor_revolutions: int = 1  # 0x6091:1
    gear_shaft_revolutions: int = 1  # 0x6091:2
    feed_um: int = 10_000  # 0x6092:1, µm of travel per ...
    feed_shaft_revolutions: int = 1  # 0x6092:2
    rated_torque_mnm: int = 1_000  # 0x6076
    rated_current_ma: int = 3_000  # 0x6075
    max_torque_per_mille: int = 3_000  # 0x6072
    max_current_per_mille: int = 3_000  # 0x6073
    max_profile_velocity: int = 5_000_000  # 0x607F counts/s (0.5 m/s at 1e6 counts/m)
    max_motor_speed_rpm: int = 3_000  # 0x6080
    profile_velocity: int = 1_000_000  # 0x6081 counts/s
    profile_acceleration: int = 10_000_000  # 0x6083 counts/s^2
    profile_deceleration: int = 10_000_000  # 0x6084 counts/s^2
    quick_stop_deceleration: int = 50_000_000  # 0x6085 counts/s^2
    following_error_window: int = 10_000  # 0x6065 counts
    following_error_timeout_ms: int = 10  # 0x6066
    position_window: int = 10  # 0x6067 counts
    position_window_time_ms: int = 1  # 0x6068
    velocity_window: int = 1_000  # 0x606D counts/s
    velocity_window_time_ms: int = 1  # 0x606E
    velocity_threshold: int = 100  # 0x606F counts/s
    velocity_threshold_time_ms: int = 1  # 0x6070
    homing_speed_switch: int = 200_000  # 0x6099:1 counts/s
    homing_speed_zero: int = 10_000  # 0x6099:2 counts/s
    homing_acceleration: int = 5_000_000  # 0x609A counts/s^2
    homing_method: int = 35  # 0x6098
    software_limit_min: int = -(2**31)  # 0x607D:1
    software_limit_max: int = 2**31 - 1  # 0x607D:2
    interpolation_period_value: int = 1  # 0x60C2:1
    interpolation_period_index: int = -3  # 0x60C2:2, period = value * 10^index s
    supported_modes: int = supported_modes_mask()  # 0x6502


def add_cia402_objects(od: ObjectDictionary, *, axis_defaults: AxisDefaults | None = None,
                       **overrides: Any) -> ObjectDictionary:
    """Add the CiA 402 objects of one axis to ``od`` (indices 0x603F..0x6502).

    ``overrides`` replace single fields of :class:`AxisDefaults` by name.
    """
    d = axis_defaults or AxisDefaults()
    if overrides:
        unknown = set(overrides) - set(AxisDefaults.__dataclass_fields__)
        if unknown:
            raise ValueError(f"add_cia402_objects: unknown axis default(s) {sorted(unknown)}")
        d = AxisDefaults(**{**d.__dict__, **overrides})

    def var(index: int, name: str, dt: DataType, access: AccessType, default: Any = 0, *,
            pdo: bool = False, unit: str = "", description: str = "", **kw: Any) -> Variable:
        return od.add_variable(index, name, dt, access=access, default=default, pdo_mappable=pdo,
                               unit=unit, description=description, **kw)

    def array(index: int, name: str, dt: DataType, subs: list[tuple[str, Any]], *,
              access: AccessType = RW, pdo: bool = False, unit: str = "") -> None:
        od.add_array(index, name, dt, len(subs), access=access, pdo_mappable=pdo, unit=unit)
        for sub, (sub_name, default) in enumerate(subs, start=1):
            v = od.find(index, sub)
            v.name = sub_name
            v.default = default
            v.value = default

    # --- device control (6.4, 6.5) ------------------------------------------------
    var(0x603F, "Error code", U16, RO, pdo=True,
        description="last fault, a CiA 301 EMCY error code")
    var(0x6040, "Controlword", U16, RWW, pdo=True)
    var(0x6041, "Statusword", U16, RO, pdo=True)
    var(0x605A, "Quick stop option code", I16, RW, 2, low_limit=-(2**15), high_limit=8)
    var(0x605B, "Shutdown option code", I16, RW, 0, low_limit=-(2**15), high_limit=1)
    var(0x605C, "Disable operation option code", I16, RW, 1, low_limit=-(2**15), high_limit=1)
    var(0x605D, "Halt option code", I16, RW, 1, low_limit=-(2**15), high_limit=4)
    var(0x605E, "Fault reaction option code", I16, RW, 2, low_limit=-(2**15), high_limit=4)
    modes = var(0x6060, "Modes of operation", I8, RWW, 0, pdo=True)
    var(0x6061, "Modes of operation display", I8, RO, 0, pdo=True)
    var(0x6502, "Supported drive modes", U32, RO, d.supported_modes,
        description="bit 0 pp, 2 pv, 5 hm, 7 csp, 8 csv, 9 cst")

    supported = {int(m) for m in modes_in_mask(d.supported_modes)}

    def check_mode(_v: Variable, value: Any) -> None:
        # 0 is "no mode assigned" (6.5.1); anything else must be in 0x6502.
        if int(value) != ModesOfOperation.NO_MODE and int(value) not in supported:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE,
                                f"0x6060 mode {int(value)} not in 0x6502 supported drive modes")

    modes.write_hooks.append(check_mode)

    # --- position (6.x factor group, 11, 14) ---------------------------------------
    var(0x6062, "Position demand value", I32, RO, pdo=True, unit="counts")
    var(0x6063, "Position actual internal value", I32, RO, pdo=True, unit="increments")
    var(0x6064, "Position actual value", I32, RO, pdo=True, unit="counts")
    var(0x6065, "Following error window", U32, RW, d.following_error_window, pdo=True,
        unit="counts", description="0xFFFFFFFF switches the check off")
    var(0x6066, "Following error time out", U16, RW, d.following_error_timeout_ms, pdo=True,
        unit="ms")
    var(0x6067, "Position window", U32, RW, d.position_window, pdo=True, unit="counts")
    var(0x6068, "Position window time", U16, RW, d.position_window_time_ms, pdo=True, unit="ms")
    var(0x607A, "Target position", I32, RWW, pdo=True, unit="counts")
    var(0x607C, "Home offset", I32, RW, unit="counts",
        description="position actual value at the home position after homing")
    array(0x607D, "Software position limit", I32,
          [("Min position limit", d.software_limit_min), ("Max position limit", d.software_limit_max)],
          unit="counts")
    var(0x60F4, "Following error actual value", I32, RO, pdo=True, unit="counts")

    # --- velocity (13, 15) ------------------------------------------------------------
    var(0x606B, "Velocity demand value", I32, RO, pdo=True, unit="counts/s")
    var(0x606C, "Velocity actual value", I32, RO, pdo=True, unit="counts/s")
    var(0x606D, "Velocity window", U16, RW, d.velocity_window, pdo=True, unit="counts/s")
    var(0x606E, "Velocity window time", U16, RW, d.velocity_window_time_ms, pdo=True, unit="ms")
    var(0x606F, "Velocity threshold", U16, RW, d.velocity_threshold, pdo=True, unit="counts/s")
    var(0x6070, "Velocity threshold time", U16, RW, d.velocity_threshold_time_ms, pdo=True,
        unit="ms")
    var(0x60FF, "Target velocity", I32, RWW, pdo=True, unit="counts/s")
    var(0x60B1, "Velocity offset", I32, RWW, pdo=True, unit="counts/s")

    # --- torque and current (16) -----------------------------------------------------------
    var(0x6071, "Target torque", I16, RWW, pdo=True, unit="per mille of rated torque")
    var(0x6072, "Max torque", U16, RWW, d.max_torque_per_mille, pdo=True,
        unit="per mille of rated torque")
    var(0x6073, "Max current", U16, RW, d.max_current_per_mille, pdo=True,
        unit="per mille of rated current")
    var(0x6075, "Motor rated current", U32, RW, d.rated_current_ma, unit="mA")
    var(0x6076, "Motor rated torque", U32, RW, d.rated_torque_mnm, unit="mNm")
    var(0x6077, "Torque actual value", I16, RO, pdo=True, unit="per mille of rated torque")
    var(0x6078, "Current actual value", I16, RO, pdo=True, unit="per mille of rated current")
    var(0x60B2, "Torque offset", I16, RWW, pdo=True, unit="per mille of rated torque")

    # --- profile (11, 13) ---------------------------------------------------------------------
    var(0x607F, "Max profile velocity", U32, RW, d.max_profile_velocity, pdo=True, unit="counts/s")
    var(0x6080, "Max motor speed", U32, RW, d.max_motor_speed_rpm, pdo=True, unit="rpm")
    var(0x6081, "Profile velocity", U32, RWW, d.profile_velocity, pdo=True, unit="counts/s")
    var(0x6083, "Profile acceleration", U32, RWW, d.profile_acceleration, pdo=True,
        unit="counts/s^2")
    var(0x6084, "Profile deceleration", U32, RWW, d.profile_deceleration, pdo=True,
        unit="counts/s^2")
    var(0x6085, "Quick stop deceleration", U32, RW, d.quick_stop_deceleration, pdo=True,
        unit="counts/s^2")
    var(0x6086, "Motion profile type", I16, RW, 0, pdo=True,
        description="0 = linear ramp (trapezoidal profile)")

    # --- homing (12) --------------------------------------------------------------------------
    var(0x6098, "Homing method", I8, RW, d.homing_method, pdo=True)
    array(0x6099, "Homing speeds", U32,
          [("Speed during search for switch", d.homing_speed_switch),
           ("Speed during search for zero", d.homing_speed_zero)], unit="counts/s")
    var(0x609A, "Homing acceleration", U32, RW, d.homing_acceleration, pdo=True,
        unit="counts/s^2")
    var(0x60FD, "Digital inputs", U32, RO, pdo=True,
        description="bit 0 negative limit switch, bit 1 positive limit switch, bit 2 home switch")

    # --- factor group (6.x) -------------------------------------------------------------------
    array(0x608F, "Position encoder resolution", U32,
          [("Encoder increments", d.encoder_increments), ("Motor revolutions", d.motor_revolutions)])
    array(0x6091, "Gear ratio", U32,
          [("Motor revolutions", d.gear_motor_revolutions),
           ("Shaft revolutions", d.gear_shaft_revolutions)])
    array(0x6092, "Feed constant", U32,
          [("Feed", d.feed_um), ("Shaft revolutions", d.feed_shaft_revolutions)], unit="µm")

    # --- interpolation (14-16) ---------------------------------------------------------------
    od.add_record(0x60C2, "Interpolation time period", ObjectType.RECORD)
    od.add_sub(0x60C2, 0, "Highest sub-index supported", U8, access=RO, default=2)
    od.add_sub(0x60C2, 1, "Interpolation time period value", U8, access=RW,
               default=d.interpolation_period_value)
    od.add_sub(0x60C2, 2, "Interpolation time index", I8, access=RW,
               default=d.interpolation_period_index, low_limit=-128, high_limit=63,
               description="period = value x 10^index s")
    return od


def interpolation_period_s(od: ObjectDictionary) -> float:
    """0x60C2: value x 10^index seconds."""
    return int(od.get(0x60C2, 1)) * 10.0 ** int(od.get(0x60C2, 2))


DIGITAL_INPUT_NEGATIVE_LIMIT = 1 << 0
DIGITAL_INPUT_POSITIVE_LIMIT = 1 << 1
DIGITAL_INPUT_HOME_SWITCH = 1 << 2


def digital_inputs(*, negative_limit: bool, positive_limit: bool, home_switch: bool) -> int:
    """The 0x60FD value for the three switch inputs CiA 402 defines."""
    return ((DIGITAL_INPUT_NEGATIVE_LIMIT if negative_limit else 0)
            | (DIGITAL_INPUT_POSITIVE_LIMIT if positive_limit else 0)
            | (DIGITAL_INPUT_HOME_SWITCH if home_switch else 0))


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
            encoder_increments=int(od.get(0x608F, 1)), motor_revolutions=int(od.get(0x608F, 2)),
            gear_motor_revolutions=int(od.get(0x6091, 1)),
            gear_shaft_revolutions=int(od.get(0x6091, 2)),
            feed_um=int(od.get(0x6092, 1)), feed_shaft_revolutions=int(od.get(0x6092, 2)),
            rated_torque_mnm=int(od.get(0x6076)),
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


# --- the profile objects configure the plain objects --------------------------------------------


def attach_state_machine_options(od: ObjectDictionary, machine: DeviceStateMachine) -> None:
    """Keep the machine's option codes equal to 0x605A..0x605E (now and on every write)."""
    attrs = {0x605A: "quick_stop_option_code", 0x605B: "shutdown_option_code",
             0x605C: "disable_operation_option_code", 0x605D: "halt_option_code",
             0x605E: "fault_reaction_option_code"}
    for index, attr in attrs.items():
        var = od.find(index)
        setattr(machine, attr, int(var.get()))
        var.change_hooks.append(lambda v, a=attr: setattr(machine, a, int(v.get())))


def profile_position_from_od(od: ObjectDictionary, scaling: ScalingFactors,
                             position_m: float = 0.0) -> ProfilePosition:
    """A pp generator in SI from 0x6081, 0x6083, 0x6084, 0x607F, 0x6067, 0x6068."""
    sc = scaling
    return ProfilePosition(
        profile_velocity=sc.counts_to_velocity(od.get(0x6081)),
        profile_acceleration=sc.counts_to_acceleration(od.get(0x6083)),
        profile_deceleration=sc.counts_to_acceleration(od.get(0x6084)),
        max_profile_velocity=sc.counts_to_velocity(od.get(0x607F)),
        position_window=sc.counts_to_position(od.get(0x6067)),
        position_window_time_s=od.get(0x6068) * 1e-3,
        position=position_m,
    )


def profile_velocity_from_od(od: ObjectDictionary, scaling: ScalingFactors,
                             position_m: float = 0.0) -> ProfileVelocity:
    """A pv generator in SI from 0x6083, 0x6084, 0x607F, 0x606D..0x6070."""
    sc = scaling
    return ProfileVelocity(
        profile_acceleration=sc.counts_to_acceleration(od.get(0x6083)),
        profile_deceleration=sc.counts_to_acceleration(od.get(0x6084)),
        max_profile_velocity=sc.counts_to_velocity(od.get(0x607F)),
        velocity_window=sc.counts_to_velocity(od.get(0x606D)),
        velocity_window_time_s=od.get(0x606E) * 1e-3,
        velocity_threshold=sc.counts_to_velocity(od.get(0x606F)),
        velocity_threshold_time_s=od.get(0x6070) * 1e-3,
        position=position_m,
    )


def homing_from_od(od: ObjectDictionary, *, timeout_s: float | None = None) -> Homing:
    """A homing run in counts from 0x6098, 0x6099, 0x609A, 0x607C (read when homing starts)."""
    return Homing(int(od.get(0x6098)), (float(od.get(0x6099, 1)), float(od.get(0x6099, 2))),
                  float(od.get(0x609A)), int(od.get(0x607C)), timeout_s=timeout_s)
