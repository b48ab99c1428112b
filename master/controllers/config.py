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

Laws. ``"state_feedback"`` (the I-PD) and ``"pid"`` are the fin's; the book's linear-motor
stage (seed-machines.md 1.2, issue 17) adds two, each on the same model and poles:

- ``"composite"``: the book's composite controller (2.2.5, :mod:`master.controllers.composite`),
  the PID placed from the identified model plus the model's feed-forward
  ``(J x_d'' + B x_d') / K_i`` and, with ``coulomb_feedforward_a``, the friction feed-forward
  ``fc sgn(x_d')`` (the relay's f1 as a current). The reference's velocity and acceleration
  come with a trajectory (:meth:`master.controllers.loop.AxisLoop.track`, the feed-forward
  taken ``BUS_DELAY_CYCLES`` ahead) or from the rate limiter.
- ``"sliding"``: the adaptive robust (sliding-mode) law (2.125-2.137,
  :mod:`master.controllers.sliding`) with its friction and ripple estimates and boundary layer
  (its ``[sliding]`` table is checked with any law, as ``[pid]`` is, and read by this one),
  lambda1, lambda2 and Kv from ``poles_1_s`` (:func:`master.controllers.sliding.sliding_poles`)
  unless given, a^ and b^ starting at the model's ``B / K_i`` and ``J / K_i``::

    [axes.X.controller.sliding]
    ripple_period_unit = 0.03       # the ripple's pitch, controller's unit (m)
    boundary_layer_unit_s = 1e-3    # Phi, unit/s
    robust_gain_a = 0.0             # k of k sat(s/Phi), A
    # lambda1_1_s2, lambda2_1_s, kv_a_s_per_unit: left out, placed from poles_1_s
    rates = { fc = 300.0, ar1 = 100.0, ar2 = 100.0 }   # adaptation gains (not named: fixed)
    initial = { fc = 0.0 }          # estimates at the start, A (a^, b^ default: the model's)
    desired_compensation = true     # friction and ripple regressors on the reference

The disturbance observer (2.114-2.115, :mod:`master.controllers.disturbance_observer`) is an
option of the ``"composite"``, ``"pid"`` and ``"state_feedback"`` laws, on the controller's
``[model]`` as its nominal model unless the observer gives its own::

    [axes.X.controller.observer]
    frequency_hz = 150.0            # the second-order Q-filter's bandwidth
    damping_ratio = 0.7071
    integral = false                # false: the PID's integral off (the observer's in its place)
    # [axes.X.controller.observer.model] as [axes.X.controller.model]

The book's other two methods are commands, not laws: relay auto-tuning is ``servonet tune
relay`` (cli/tune.py; the two-channel relay of :mod:`master.controllers.relay_tuning` in this
loop's place over the bus, the identified model and friction feed-forward in its JSON), and
learning control is ``servonet learn`` (cli/learn.py, :mod:`master.learning`: a force table
learned across repetitions of the motion, added to this loop's target torque on a cst axis;
the book's D-type update of the reproduction is :mod:`master.controllers.ilc`).

The parser takes the master's table object (``master.config._Table``: key paths in every
error) without importing master.config, which imports this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from master.controllers.disturbance_observer import QFilter
from master.controllers.model import InertiaModel
from master.controllers.pid import PidGains, place_pid, smallest_derivative_filter
from master.controllers.sliding import ESTIMATES, SlidingGains, sliding_poles
from master.controllers.state_feedback import IpdGains, check_poles, design_radius, place_ipd

if TYPE_CHECKING:
    from master.config import PdoConfig

LAWS = ("state_feedback", "pid", "composite", "sliding")
#: The laws the disturbance observer can be added to (the sliding law estimates its own).
OBSERVER_LAWS = ("state_feedback", "pid", "composite")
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
class ObserverSettings:
    """The disturbance observer: its Q-filter, its nominal model (None: the controller's) and
    whether the PID keeps its integral beside it."""

    q_filter: QFilter
    model: InertiaModel | None = None
    integral: bool = False


@dataclass(frozen=True)
class SlidingSettings:
    """The sliding law's table (module docstring); None: placed from the poles / the model's."""

    ripple_period: float
    boundary_layer: float
    robust_gain: float = 0.0
    lambda1: float | None = None
    lambda2: float | None = None
    kv: float | None = None
    rates: dict[str, float] = field(default_factory=dict)
    initial: dict[str, float] = field(default_factory=dict)
    desired_compensation: bool = True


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
    observer: ObserverSettings | None = None
    sliding: SlidingSettings | None = None
    #: The composite law's friction feed-forward fc sgn(x_d'), A (0: none).
    coulomb_feedforward_a: float = 0.0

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
    #: The sliding law's gains (law "sliding" only).
    sliding: SlidingGains | None = None


def design(config: ControllerConfig, period_s: float, delay_cycles: int = BUS_DELAY_CYCLES) -> Design:
    """Every law's gains from the model and poles (PID gains as given, if given), and the PID's
    derivative filter (as given, or the smallest within the design radius on the sampled
    plant with ``delay_cycles``). With an observer that takes the integral's place the PID's
    integral gain is 0 (the filter that of the full PID, as the reproduction's)."""
    sf = place_ipd(config.model, config.poles_1_s)
    pid = config.pid.gains or place_pid(config.model, config.poles_1_s)
    radius = design_radius(config.poles_1_s, period_s)
    tf = config.pid.derivative_filter_s
    if tf is None:
        tf = smallest_derivative_filter(pid, config.model, period_s, delay_cycles=delay_cycles,
                                        radius=radius)
    if config.observer is not None and not config.observer.integral:
        # after the filter: the PD's Tustin form keeps the integrator's pole at z = 1, cancelled
        # by a zero there (no integral, no mode), which the radius search would count
        pid = PidGains(pid.kp, 0.0, pid.kd)
    sliding = sliding_gains(config) if config.sliding is not None else None
    return Design(sf, pid, tf, radius, period_s, delay_cycles, sliding)


def sliding_initial(config: ControllerConfig) -> dict[str, float]:
    """The sliding law's starting estimates: a^ = B / K_i and b^ = J / K_i from the model unless
    given, the others as given (0 left out)."""
    m = config.model
    assert config.sliding is not None
    return {"a": m.damping / m.current_gain, "b": m.inertia / m.current_gain,
            **config.sliding.initial}


def sliding_gains(config: ControllerConfig) -> SlidingGains:
    """The sliding law's gains: lambda1, lambda2, Kv as given or placed from the poles with the
    starting b^ (:func:`master.controllers.sliding.sliding_poles`)."""
    s = config.sliding
    assert s is not None
    l1, l2, kv = sliding_poles(sliding_initial(config)["b"], config.poles_1_s)
    return SlidingGains(lambda1=l1 if s.lambda1 is None else s.lambda1,
                        lambda2=l2 if s.lambda2 is None else s.lambda2,
                        kv=kv if s.kv is None else s.kv, k_robust=s.robust_gain,
                        boundary_layer=s.boundary_layer, rates=dict(s.rates))


def parse_controller(axis: Any, mode: str, pdo: PdoConfig,
                     cycle_s: float | None = None) -> ControllerConfig | None:
    """The axis table's ``controller`` (None without one); ``mode = "cst"`` needs one, and a
    controller needs ``mode = "cst"``. With ``cycle_s`` the design is made once here, so that
    poles the sampled loop cannot reach (no derivative filter keeps it within its design
    radius over the bus's delay) are refused naming ``poles_1_s``."""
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
    observer = None
    if t.has("observer"):
        if law not in OBSERVER_LAWS:
            raise t.error("observer", f'the disturbance observer goes with law = '
                          f'{" | ".join(map(repr, OBSERVER_LAWS))} (law {law!r} estimates its '
                          "own disturbances)")
        observer = _parse_observer(t.table("observer"))
    else:
        t.used.add("observer")
    sliding = None
    if law == "sliding" or t.has("sliding"):  # checked with any law (as [pid]), used by one
        sliding = _parse_sliding(t.table("sliding", required=True))
    t.used.add("sliding")
    if law == "sliding":
        try:
            sliding_poles(model.inertia / model.current_gain, poles)
        except ValueError as exc:
            raise t.error("poles_1_s", str(exc)) from None
    coulomb = 0.0
    if t.has("coulomb_feedforward_a"):
        if law != "composite":
            raise t.error("coulomb_feedforward_a", 'the friction feed-forward is the composite '
                          f'law\'s: set law = "composite" (is {law!r})')
        coulomb = t.number("coulomb_feedforward_a", None, 0.0)
    t.used.add("coulomb_feedforward_a")
    t.finish()
    constant, rated, linear = _motor_constants(axis)
    config = ControllerConfig(law, model, poles, unit, ratio, feedback, rate, limit, compensation,
                              pid, ident, constant, rated, linear, observer, sliding, coulomb)
    if cycle_s is not None:
        try:
            design(config, cycle_s)
        except ValueError as exc:
            raise t.error("poles_1_s", f"{exc}; slower poles, or a derivative_filter_s in "
                          "[pid]") from None
    return config


def _parse_observer(t: Any) -> ObserverSettings:
    frequency = t.number("frequency_hz", None, positive=True)
    damping = t.number("damping_ratio", 0.7071, positive=True)
    integral = t.boolean("integral", False)
    model = _parse_model(t.table("model")) if t.has("model") else None
    t.used.add("model")
    t.finish()
    return ObserverSettings(QFilter(frequency, damping), model, integral)


def _parse_sliding(t: Any) -> SlidingSettings:
    period = t.number("ripple_period_unit", None, positive=True)
    layer = t.number("boundary_layer_unit_s", None, positive=True)
    robust = t.number("robust_gain_a", 0.0, 0.0)
    gains = {}
    for key in ("lambda1_1_s2", "lambda2_1_s", "kv_a_s_per_unit"):
        gains[key] = t.number(key, None, positive=True) if t.has(key) else None
        t.used.add(key)
    rates = _estimates(t, "rates", nonnegative=True)
    initial = _estimates(t, "initial", nonnegative=False)
    compensation = t.boolean("desired_compensation", True)
    t.finish()
    return SlidingSettings(period, layer, robust, gains["lambda1_1_s2"], gains["lambda2_1_s"],
                           gains["kv_a_s_per_unit"], rates, initial, compensation)


def _estimates(parent: Any, name: str, *, nonnegative: bool) -> dict[str, float]:
    """A table of numbers named by the sliding law's estimates (a, b, fc, fv, ar1, ar2)."""
    t = parent.table(name)
    out = {}
    for key in list(t.data):
        if key not in ESTIMATES:
            t.used.update(ESTIMATES)
            t.finish()  # names the key, with the nearest estimate
        out[key] = t.number(key, None, 0.0 if nonnegative else None)
    t.used.update(ESTIMATES)
    t.finish()
    return out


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
