"""The ``[axes.<name>.controller]`` table: the master closing an axis's loop in cyclic torque.

With a controller the axis runs CiA 402 cyclic synchronous torque (``mode = "cst"``): every
cycle the master reads the positions the drive returned by PDO, runs the law, and sends the
current as target torque (0x6071). The law's gains are in the controller's own unit, the
one the model was identified in (the fin: degrees at the fin)::

    [axes.FIN.controller]
    law = "state_feedback"          # "state_feedback" (I-PD) | "pid"
    unit = "deg"                    # "deg" | "rad" (a joint, needs joint_ratio) | "m"
    joint_ratio = 78.0              # motor revolutions per joint revolution (nominal)
    feedback = "motor"              # the loop closes on 0x6064 ("motor") or 0x60E4 ("load")
    poles_1_s = [[-150.0, 150.0], [-150.0, -150.0], [-180.0, 0.0]]   # [re, im], 1/s
    rate_limit_per_s = 300.0        # reference rate limit, unit/s (0: none)
    current_limit_a = 12.0
    backlash_compensation = false   # add (0x6064 - 0x60E4) to the reference

    [axes.FIN.controller.model]     # the identified plant (master/controllers/model.py)
    inertia_nm_s2_per_unit = 5.79e-4
    damping_nm_s_per_unit = 0.0277
    current_gain_nm_a = 7.8         # or: gain_per_s_a = 281.6, time_constant_s = 0.02092

    [axes.FIN.controller.pid]       # optional; gains left out are placed from poles_1_s
    kp_a_per_unit = 7.3547
    ki_a_per_unit_s = 601.7472
    kd_a_s_per_unit = 0.0321
    # derivative_filter_s = 5e-5    # left out: the smallest that keeps the design's speed

    [axes.FIN.controller.identification]   # the PRBS of master/controllers/identification.py
    register_bits = 7
    clock_cycles = 8
    amplitude_a = 0.5

Both positions reach the master by PDO in the drive's position units (0x6064 position actual
value, 0x60E4:1 additional position actual value, CiA 402), so one scale turns both into the
controller's unit: ``360 / (increments per motor revolution x joint_ratio)`` deg per count,
``2 pi / (...)`` rad, or ``1 / counts_per_m`` m. ``feedback = "load"`` and
``backlash_compensation`` need 0x60E4 mapped in a TPDO.

The parser takes the master's table object (``master.config._Table``: key paths in every
error) without importing master.config, which imports this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from master.controllers.model import InertiaModel
from master.controllers.pid import PidGains, place_pid, smallest_derivative_filter
from master.controllers.state_feedback import IpdGains, check_poles, design_radius, place_ipd

if TYPE_CHECKING:
    from master.config import PdoConfig

LAWS = ("state_feedback", "pid")
UNITS = ("deg", "rad", "m")
FEEDBACKS = ("motor", "load")
#: What the synchronous exchange adds to the loop: the positions of SYNC k come back in cycle k,
#: the current the master sends then acts from SYNC k+1 (master/axis.py's following-error
#: timing): one sample of transport delay on top of the hold. Designs use the sampled plant
#: with it.
BUS_DELAY_CYCLES = 1
_ADDITIONAL_POSITION = "additional_position_actual_value"


@dataclass(frozen=True)
class PidSettings:
    gains: PidGains | None = None  # None: placed from the poles
    derivative_filter_s: float | None = None  # None: smallest_derivative_filter at the design radius


@dataclass(frozen=True)
class IdentificationSettings:
    register_bits: int = 7
    clock_cycles: int = 8
    amplitude_a: float = 0.5


@dataclass(frozen=True)
class ControllerConfig:
    law: str
    model: InertiaModel
    poles_1_s: tuple[complex, ...]
    unit: str = "deg"
    joint_ratio: float | None = None
    feedback: str = "motor"
    rate_limit_per_s: float = 0.0
    current_limit_a: float = 10.0
    backlash_compensation: bool = False
    pid: PidSettings = field(default_factory=PidSettings)
    identification: IdentificationSettings = field(default_factory=IdentificationSettings)
    #: The motor's torque constant (N m/A; a linear motor's force constant, N/A), from
    #: ``[axes.X.motor]``: the current becomes 0x6071 torque through it.
    motor_constant: float = 1.0
    #: ``[axes.X.motor] continuous_current_a``, the drive's rated current 0x6075 (0x6078 is per
    #: mille of it).
    rated_current_a: float = 1.0
    linear_motor: bool = False

    def units_per_count(self, counts_per_motor_rev: float, counts_per_m: float) -> float:
        """The controller's unit per position count (0x6064 and 0x60E4 alike)."""
        if self.unit == "m":
            return 1.0 / counts_per_m
        assert self.joint_ratio is not None
        turn = 360.0 if self.unit == "deg" else 2.0 * math.pi
        return turn / (counts_per_motor_rev * self.joint_ratio)


@dataclass(frozen=True)
class Design:
    """What the master computed from the controller table for one sampling period."""

    state_feedback: IpdGains
    pid: PidGains
    derivative_filter_s: float
    design_radius: float
    period_s: float
    delay_cycles: int


def design(config: ControllerConfig, period_s: float, delay_cycles: int = BUS_DELAY_CYCLES) -> Design:
    """Both laws' gains from the model and poles (PID gains as given, if given), and the PID's
    derivative filter (as given, or the smallest within the design radius on the sampled
    plant with ``delay_cycles``)."""
    sf = place_ipd(config.model, config.poles_1_s)
    pid = config.pid.gains or place_pid(config.model, config.poles_1_s)
    radius = design_radius(config.poles_1_s, period_s)
    tf = config.pid.derivative_filter_s
    if tf is None:
        tf = smallest_derivative_filter(pid, config.model, period_s, delay_cycles=delay_cycles,
                                        radius=radius)
    return Design(sf, pid, tf, radius, period_s, delay_cycles)


def parse_controller(axis: Any, mode: str, pdo: PdoConfig) -> ControllerConfig | None:
    """The axis table's ``controller`` (None without one); ``mode = "cst"`` needs one, and a
    controller needs ``mode = "cst"``."""
    if not axis.has("controller"):
        axis.used.add("controller")
        if mode == "cst":
            raise axis.error("controller", 'missing: mode "cst" means the master closes the loop '
                             "(a [controller] table says how)")
        return None
    t = axis.table("controller")
    if mode != "cst":
        raise t.error("", f'the master closes the loop in cyclic torque: set mode = "cst" '
                      f"(is {mode!r})")
    law = t.string("law", None, LAWS)
    unit = t.string("unit", "deg", UNITS)
    ratio: float | None = None
    if unit == "m":
        if t.has("joint_ratio"):
            raise t.error("joint_ratio", 'a linear axis (unit = "m") has no joint ratio')
        t.used.add("joint_ratio")
    else:
        ratio = t.number("joint_ratio", None, positive=True)
    feedback = t.string("feedback", "motor", FEEDBACKS)
    poles = _parse_poles(t)
    rate = t.number("rate_limit_per_s", 0.0, 0.0)
    limit = t.number("current_limit_a", None, positive=True)
    compensation = t.boolean("backlash_compensation", False)
    mapped = {o for p in pdo.tpdo for o in p.objects}
    for key, needed in (("feedback", feedback == "load"), ("backlash_compensation", compensation)):
        if needed and _ADDITIONAL_POSITION not in mapped:
            raise t.error(key, f"needs the load position: map {_ADDITIONAL_POSITION} (0x60E4:1) "
                          "in a TPDO")
    if "position_actual_value" not in mapped and feedback == "motor":
        raise t.error("feedback", "needs position_actual_value (0x6064) mapped in a TPDO")
    model = _parse_model(t.table("model", required=True))
    pid = _parse_pid(t.table("pid"))
    ident = _parse_identification(t.table("identification"))
    t.finish()
    constant, rated, linear = _motor_constants(axis)
    return ControllerConfig(law, model, poles, unit, ratio, feedback, rate, limit, compensation,
                            pid, ident, constant, rated, linear)


def _motor_constants(axis: Any) -> tuple[float, float, bool]:
    """The motor's torque (or force) constant and continuous current, from the axis's motor
    table (read as data here; the drive's motor model is the emulator's)."""
    motor = axis.data.get("motor", {})
    motor = motor if isinstance(motor, dict) else {}
    linear = motor.get("kind", "rotary") == "linear"
    out = []
    for name in ("force_constant_n_a" if linear else "torque_constant_nm_a", "continuous_current_a"):
        value = motor.get(name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0.0:
            raise axis.error(f"motor.{name}", "missing or not positive: the master's loop turns "
                             "its current into target torque (0x6071) and reads 0x6078 with it")
        out.append(float(value))
    return out[0], out[1], linear


def _parse_poles(t: Any) -> tuple[complex, ...]:
    raw = t.raw("poles_1_s")
    if raw is None:
        raise t.missing("poles_1_s", "the closed-loop poles, [[re, im], ...] in 1/s,")
    ok = isinstance(raw, list) and all(
        isinstance(p, list) and len(p) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in p) for p in raw)
    if not ok:
        raise t.error("poles_1_s", "expected [[re, im], ...] in 1/s, e.g. [[-150.0, 150.0], "
                      "[-150.0, -150.0], [-180.0, 0.0]]")
    poles = tuple(complex(float(re), float(im)) for re, im in raw)
    try:
        check_poles(poles, 3)
    except ValueError as exc:
        raise t.error("poles_1_s", str(exc)) from None
    return poles


def _parse_model(t: Any) -> InertiaModel:
    physical = ("inertia_nm_s2_per_unit", "damping_nm_s_per_unit", "current_gain_nm_a")
    transfer = ("gain_per_s_a", "time_constant_s")
    given = [k for k in (*physical, *transfer) if t.has(k)]
    if given and set(given) <= set(transfer):
        model = InertiaModel.from_transfer_function(t.number("gain_per_s_a", None, positive=True),
                                                    t.number("time_constant_s", None, positive=True))
    elif set(given) & set(transfer):
        raise t.error(sorted(set(given) & set(transfer))[0], "give the model either as "
                      f"{', '.join(physical)} or as {', '.join(transfer)}, not both")
    else:
        model = InertiaModel(*(t.number(k, None, positive=True) for k in physical))
    t.finish()
    return model


def _parse_pid(t: Any) -> PidSettings:
    names = ("kp_a_per_unit", "ki_a_per_unit_s", "kd_a_s_per_unit")
    given = [k for k in names if t.has(k)]
    gains: PidGains | None = None
    if given and len(given) != len(names):
        missing = next(k for k in names if k not in given)
        raise t.error(missing, "missing: give all three PID gains, or none (placed from "
                      "poles_1_s)")
    if given:
        gains = PidGains(*(t.number(k, None, 0.0) for k in names))
    t.used.update(names)
    tf = t.number("derivative_filter_s", None, 0.0) if t.has("derivative_filter_s") else None
    t.used.add("derivative_filter_s")
    t.finish()
    return PidSettings(gains, tf)


def _parse_identification(t: Any) -> IdentificationSettings:
    d = IdentificationSettings()
    s = IdentificationSettings(
        register_bits=t.integer("register_bits", d.register_bits, 2, 24),
        clock_cycles=t.integer("clock_cycles", d.clock_cycles, 1, 10_000),
        amplitude_a=t.number("amplitude_a", d.amplitude_a, positive=True),
    )
    t.finish()
    return s
