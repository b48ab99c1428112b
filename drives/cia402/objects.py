"""The CiA 402 profile objects of one axis, and the SI <-> counts scaling.

Object types, access and PDO mapping follow CiA 402-2 clause 6..16 object
descriptions. Units: this drive's position unit is one encoder increment
("counts"), so 0x6064 and 0x6063 agree (no user scaling, factor group
0x608F/0x6091/0x6092 relates counts to the load). Velocities are counts/s,
accelerations counts/s^2, torques per mille of the motor rated torque 0x6076,
currents per mille of the motor rated current 0x6075.

SI inside, counts at the OD boundary: :class:`fieldbus.cia402.scaling.ScalingFactors`
converts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drives.cia402.homing import Homing
from drives.cia402.profile import ProfilePosition, ProfileVelocity
from drives.cia402.state_machine import DeviceStateMachine
from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType, Variable
from fieldbus.cia402 import objects as cia402
from fieldbus.cia402.modes import ModesOfOperation, modes_in_mask, supported_modes_mask
from fieldbus.cia402.scaling import ScalingFactors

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
    # CiA 402-2 0x6007: what the drive does on a communication error (bus-off, heartbeat or
    # life guarding loss, NMT leaving operational): 0 no action, 1 fault signal (transition 13,
    # the fault reaction 0x605E), 2 disable voltage, 3 quick stop; default 1
    var(cia402.ABORT_CONNECTION_OPTION_CODE, "Abort connection option code", I16, RW, 1,
        low_limit=-(2**15), high_limit=3,
        description="0 no action, 1 fault, 2 disable voltage, 3 quick stop")
    var(cia402.ERROR_CODE, "Error code", U16, RO, pdo=True,
        description="last fault, a CiA 301 EMCY error code")
    var(cia402.CONTROLWORD, "Controlword", U16, RWW, pdo=True)
    var(cia402.STATUSWORD, "Statusword", U16, RO, pdo=True)
    var(cia402.QUICK_STOP_OPTION_CODE, "Quick stop option code", I16, RW, 2, low_limit=-(2**15), high_limit=8)
    var(cia402.SHUTDOWN_OPTION_CODE, "Shutdown option code", I16, RW, 0, low_limit=-(2**15), high_limit=1)
    var(cia402.DISABLE_OPERATION_OPTION_CODE, "Disable operation option code", I16, RW, 1, low_limit=-(2**15), high_limit=1)
    var(cia402.HALT_OPTION_CODE, "Halt option code", I16, RW, 1, low_limit=-(2**15), high_limit=4)
    var(cia402.FAULT_REACTION_OPTION_CODE, "Fault reaction option code", I16, RW, 2, low_limit=-(2**15), high_limit=4)
    modes = var(cia402.MODES_OF_OPERATION, "Modes of operation", I8, RWW, 0, pdo=True)
    var(cia402.MODES_OF_OPERATION_DISPLAY, "Modes of operation display", I8, RO, 0, pdo=True)
    var(cia402.SUPPORTED_DRIVE_MODES, "Supported drive modes", U32, RO, d.supported_modes,
        description="bit 0 pp, 2 pv, 5 hm, 7 csp, 8 csv, 9 cst")

    supported = {int(m) for m in modes_in_mask(d.supported_modes)}

    def check_mode(_v: Variable, value: Any) -> None:
        # 0 is "no mode assigned" (6.5.1); anything else must be in 0x6502.
        if int(value) != ModesOfOperation.NO_MODE and int(value) not in supported:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE,
                                f"0x6060 mode {int(value)} not in 0x6502 supported drive modes")

    modes.write_hooks.append(check_mode)

    # --- position (6.x factor group, 11, 14) ---------------------------------------
    var(cia402.POSITION_DEMAND_VALUE, "Position demand value", I32, RO, pdo=True, unit="counts")
    var(cia402.POSITION_ACTUAL_INTERNAL_VALUE, "Position actual internal value", I32, RO, pdo=True, unit="increments")
    var(cia402.POSITION_ACTUAL_VALUE, "Position actual value", I32, RO, pdo=True, unit="counts")
    var(cia402.FOLLOWING_ERROR_WINDOW, "Following error window", U32, RW, d.following_error_window, pdo=True,
        unit="counts", description="0xFFFFFFFF switches the check off")
    var(cia402.FOLLOWING_ERROR_TIME_OUT, "Following error time out", U16, RW, d.following_error_timeout_ms, pdo=True,
        unit="ms")
    var(cia402.POSITION_WINDOW, "Position window", U32, RW, d.position_window, pdo=True, unit="counts")
    var(cia402.POSITION_WINDOW_TIME, "Position window time", U16, RW, d.position_window_time_ms, pdo=True, unit="ms")
    var(cia402.TARGET_POSITION, "Target position", I32, RWW, pdo=True, unit="counts")
    var(cia402.HOME_OFFSET, "Home offset", I32, RW, unit="counts",
        description="position actual value at the home position after homing")
    array(cia402.SOFTWARE_POSITION_LIMIT, "Software position limit", I32,
          [("Min position limit", d.software_limit_min), ("Max position limit", d.software_limit_max)],
          unit="counts")
    var(cia402.FOLLOWING_ERROR_ACTUAL_VALUE, "Following error actual value", I32, RO, pdo=True, unit="counts")
    # 0x60E4 (CiA 402-2, additional position encoders): sub 1 is the load-side encoder, in the
    # position unit of 0x6064 (so the two compare directly: their difference is the lost
    # motion of the transmission); 0 on an axis without one.
    array(cia402.ADDITIONAL_POSITION_ACTUAL_VALUE, "Additional position actual value", I32, [("Additional position actual value 1", 0)],
          access=RO, pdo=True, unit="counts")

    # --- velocity (13, 15) ------------------------------------------------------------
    var(cia402.VELOCITY_DEMAND_VALUE, "Velocity demand value", I32, RO, pdo=True, unit="counts/s")
    var(cia402.VELOCITY_ACTUAL_VALUE, "Velocity actual value", I32, RO, pdo=True, unit="counts/s")
    var(cia402.VELOCITY_WINDOW, "Velocity window", U16, RW, d.velocity_window, pdo=True, unit="counts/s")
    var(cia402.VELOCITY_WINDOW_TIME, "Velocity window time", U16, RW, d.velocity_window_time_ms, pdo=True, unit="ms")
    var(cia402.VELOCITY_THRESHOLD, "Velocity threshold", U16, RW, d.velocity_threshold, pdo=True, unit="counts/s")
    var(cia402.VELOCITY_THRESHOLD_TIME, "Velocity threshold time", U16, RW, d.velocity_threshold_time_ms, pdo=True,
        unit="ms")
    var(cia402.TARGET_VELOCITY, "Target velocity", I32, RWW, pdo=True, unit="counts/s")
    var(cia402.VELOCITY_OFFSET, "Velocity offset", I32, RWW, pdo=True, unit="counts/s")

    # --- torque and current (16) -----------------------------------------------------------
    var(cia402.TARGET_TORQUE, "Target torque", I16, RWW, pdo=True, unit="per mille of rated torque")
    var(cia402.MAX_TORQUE, "Max torque", U16, RWW, d.max_torque_per_mille, pdo=True,
        unit="per mille of rated torque")
    var(cia402.MAX_CURRENT, "Max current", U16, RW, d.max_current_per_mille, pdo=True,
        unit="per mille of rated current")
    var(cia402.MOTOR_RATED_CURRENT, "Motor rated current", U32, RW, d.rated_current_ma, unit="mA")
    var(cia402.MOTOR_RATED_TORQUE, "Motor rated torque", U32, RW, d.rated_torque_mnm, unit="mNm")
    var(cia402.TORQUE_ACTUAL_VALUE, "Torque actual value", I16, RO, pdo=True, unit="per mille of rated torque")
    var(cia402.CURRENT_ACTUAL_VALUE, "Current actual value", I16, RO, pdo=True, unit="per mille of rated current")
    var(cia402.TORQUE_OFFSET, "Torque offset", I16, RWW, pdo=True, unit="per mille of rated torque")

    # --- profile (11, 13) ---------------------------------------------------------------------
    var(cia402.MAX_PROFILE_VELOCITY, "Max profile velocity", U32, RW, d.max_profile_velocity, pdo=True, unit="counts/s")
    var(cia402.MAX_MOTOR_SPEED, "Max motor speed", U32, RW, d.max_motor_speed_rpm, pdo=True, unit="rpm")
    var(cia402.PROFILE_VELOCITY, "Profile velocity", U32, RWW, d.profile_velocity, pdo=True, unit="counts/s")
    var(cia402.PROFILE_ACCELERATION, "Profile acceleration", U32, RWW, d.profile_acceleration, pdo=True,
        unit="counts/s^2")
    var(cia402.PROFILE_DECELERATION, "Profile deceleration", U32, RWW, d.profile_deceleration, pdo=True,
        unit="counts/s^2")
    var(cia402.QUICK_STOP_DECELERATION, "Quick stop deceleration", U32, RW, d.quick_stop_deceleration, pdo=True,
        unit="counts/s^2")
    var(cia402.MOTION_PROFILE_TYPE, "Motion profile type", I16, RW, 0, pdo=True,
        description="0 = linear ramp (trapezoidal profile)")

    # --- homing (12) --------------------------------------------------------------------------
    var(cia402.HOMING_METHOD, "Homing method", I8, RW, d.homing_method, pdo=True)
    array(cia402.HOMING_SPEEDS, "Homing speeds", U32,
          [("Speed during search for switch", d.homing_speed_switch),
           ("Speed during search for zero", d.homing_speed_zero)], unit="counts/s")
    var(cia402.HOMING_ACCELERATION, "Homing acceleration", U32, RW, d.homing_acceleration, pdo=True,
        unit="counts/s^2")
    var(cia402.DIGITAL_INPUTS, "Digital inputs", U32, RO, pdo=True,
        description="bit 0 negative limit switch, bit 1 positive limit switch, bit 2 home switch")

    # --- factor group (6.x) -------------------------------------------------------------------
    array(cia402.POSITION_ENCODER_RESOLUTION, "Position encoder resolution", U32,
          [("Encoder increments", d.encoder_increments), ("Motor revolutions", d.motor_revolutions)])
    array(cia402.GEAR_RATIO, "Gear ratio", U32,
          [("Motor revolutions", d.gear_motor_revolutions),
           ("Shaft revolutions", d.gear_shaft_revolutions)])
    array(cia402.FEED_CONSTANT, "Feed constant", U32,
          [("Feed", d.feed_um), ("Shaft revolutions", d.feed_shaft_revolutions)], unit="µm")

    # --- interpolation (14-16) ---------------------------------------------------------------
    od.add_record(cia402.INTERPOLATION_TIME_PERIOD, "Interpolation time period", ObjectType.RECORD)
    od.add_sub(cia402.INTERPOLATION_TIME_PERIOD, 0, "Highest sub-index supported", U8, access=RO, default=2)
    od.add_sub(cia402.INTERPOLATION_TIME_PERIOD, 1, "Interpolation time period value", U8, access=RW,
               default=d.interpolation_period_value)
    od.add_sub(cia402.INTERPOLATION_TIME_PERIOD, 2, "Interpolation time index", I8, access=RW,
               default=d.interpolation_period_index, low_limit=-128, high_limit=63,
               description="period = value x 10^index s")
    return od


def interpolation_period_s(od: ObjectDictionary) -> float:
    """0x60C2: value x 10^index seconds."""
    return int(od.get(cia402.INTERPOLATION_TIME_PERIOD, 1)) * 10.0 ** int(od.get(cia402.INTERPOLATION_TIME_PERIOD, 2))


DIGITAL_INPUT_NEGATIVE_LIMIT = 1 << 0
DIGITAL_INPUT_POSITIVE_LIMIT = 1 << 1
DIGITAL_INPUT_HOME_SWITCH = 1 << 2


def digital_inputs(*, negative_limit: bool, positive_limit: bool, home_switch: bool) -> int:
    """The 0x60FD value for the three switch inputs CiA 402 defines."""
    return ((DIGITAL_INPUT_NEGATIVE_LIMIT if negative_limit else 0)
            | (DIGITAL_INPUT_POSITIVE_LIMIT if positive_limit else 0)
            | (DIGITAL_INPUT_HOME_SWITCH if home_switch else 0))


# --- the profile objects configure the plain objects --------------------------------------------


def attach_state_machine_options(od: ObjectDictionary, machine: DeviceStateMachine) -> None:
    """Keep the machine's option codes equal to 0x605A..0x605E (now and on every write)."""
    attrs = {0x605A: "quick_stop_option_code", 0x605B: "shutdown_option_code",
             0x605C: "disable_operation_option_code", 0x605D: "halt_option_code",
             0x605E: "fault_reaction_option_code"}
    for index, attr in attrs.items():
        var = od.find(index)
        setattr(machine, attr, int(var.get()))
        var.change_hooks.append(_option_code_hook(machine, attr))


def profile_position_from_od(od: ObjectDictionary, scaling: ScalingFactors,
                             position_m: float = 0.0) -> ProfilePosition:
    """A pp generator in SI from 0x6081, 0x6083, 0x6084, 0x607F, 0x6067, 0x6068."""
    sc = scaling
    return ProfilePosition(
        profile_velocity=sc.counts_to_velocity(od.get(cia402.PROFILE_VELOCITY)),
        profile_acceleration=sc.counts_to_acceleration(od.get(cia402.PROFILE_ACCELERATION)),
        profile_deceleration=sc.counts_to_acceleration(od.get(cia402.PROFILE_DECELERATION)),
        max_profile_velocity=sc.counts_to_velocity(od.get(cia402.MAX_PROFILE_VELOCITY)),
        position_window=sc.counts_to_position(od.get(cia402.POSITION_WINDOW)),
        position_window_time_s=od.get(cia402.POSITION_WINDOW_TIME) * 1e-3,
        position=position_m,
    )


def profile_velocity_from_od(od: ObjectDictionary, scaling: ScalingFactors,
                             position_m: float = 0.0) -> ProfileVelocity:
    """A pv generator in SI from 0x6083, 0x6084, 0x607F, 0x606D..0x6070."""
    sc = scaling
    return ProfileVelocity(
        profile_acceleration=sc.counts_to_acceleration(od.get(cia402.PROFILE_ACCELERATION)),
        profile_deceleration=sc.counts_to_acceleration(od.get(cia402.PROFILE_DECELERATION)),
        max_profile_velocity=sc.counts_to_velocity(od.get(cia402.MAX_PROFILE_VELOCITY)),
        velocity_window=sc.counts_to_velocity(od.get(cia402.VELOCITY_WINDOW)),
        velocity_window_time_s=od.get(cia402.VELOCITY_WINDOW_TIME) * 1e-3,
        velocity_threshold=sc.counts_to_velocity(od.get(cia402.VELOCITY_THRESHOLD)),
        velocity_threshold_time_s=od.get(cia402.VELOCITY_THRESHOLD_TIME) * 1e-3,
        position=position_m,
    )


def homing_from_od(od: ObjectDictionary, *, timeout_s: float | None = None) -> Homing:
    """A homing run in counts from 0x6098, 0x6099, 0x609A, 0x607C (read when homing starts)."""
    return Homing(int(od.get(cia402.HOMING_METHOD)), (float(od.get(cia402.HOMING_SPEEDS, 1)), float(od.get(cia402.HOMING_SPEEDS, 2))),
                  float(od.get(cia402.HOMING_ACCELERATION)), int(od.get(cia402.HOME_OFFSET)), timeout_s=timeout_s)


def _option_code_hook(machine: object, attr: str) -> Callable[[Variable], None]:
    """A change hook that keeps ``machine.attr`` equal to its option-code object."""
    def hook(var: Variable) -> None:
        setattr(machine, attr, int(var.get()))
    return hook
