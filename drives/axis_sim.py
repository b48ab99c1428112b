"""One servo axis as the drive firmware sees it: cascaded loops on a physical plant.

:class:`ServoAxisSim` (alias :data:`DriveSimulation`) owns the flat arrays of the compiled kernel
(:mod:`drives.plant.kernel`) and advances them one bus cycle per :meth:`ServoAxisSim.advance`
call: ``advance(cycle_s, command) -> Actuals``. The CiA 402 node builds an :class:`AxisCommand`
each cycle from its set-points (:meth:`AxisCommand.from_setpoints` takes a
:class:`drives.cia402.modes.LoopSetpoints`) and reads the :class:`Actuals` back into the OD.

The plant is the effect library's (:mod:`drives.plant.effects`): the moving mass is the
carriage plus what the motor adds (a rotary motor's rotor inertia reflected through the
screw, a linear motor's forcer), in metres of load travel. Counts and CiA scaling stay at the
OD boundary; everything here is SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Literal

import numpy as np

from drives import loops
from drives.plant import kernel as K
from drives.plant.effects import (
    CoulombFriction,
    Effect,
    Linkage,
    ViscousFriction,
    model_to_flat,
)
from drives.plant.motor import (
    LinearMotor,
    Motor,
    RotaryMotor,
    design_current_pi,
    design_position_p,
    design_velocity_pi,
    i2t_limit_a2s,
)
from drives.plant.sensors import (
    SWITCH_HOME,
    SWITCH_NEGATIVE_LIMIT,
    SWITCH_POSITIVE_LIMIT,
    SensorConfig,
)


class LoopMode(IntEnum):
    """What the cascade runs this cycle (set by the CiA 402 state machine and mode)."""

    DISABLED = K.MODE_DISABLED  # power stage off (no current), the axis coasts
    POSITION = K.MODE_POSITION  # csp (and pp/homing through their generators)
    VELOCITY = K.MODE_VELOCITY  # csv (and pv)
    TORQUE = K.MODE_TORQUE  # cst
    RAMP_TO_STOP = K.MODE_RAMP_TO_STOP  # quick stop / fault reaction: ramp to 0, then hold


@dataclass(frozen=True)
class LoopConfig:
    """Rates and gains of the cascade. Gains left None are designed from the bandwidths.

    Attributes:
        current_rate_hz, velocity_rate_hz, position_rate_hz: loop sample rates, Hz. The
            velocity rate must divide the current rate and the position rate the velocity rate.
        plant_steps_per_current: plant (mechanics + electrics) steps per current period.
        current_bandwidth_hz: current-loop closed-loop bandwidth, Hz (kp = L wc, ki = R wc).
        velocity_bandwidth_hz: velocity-loop crossover, Hz (kp = M wv).
        velocity_integral_ratio: crossover / PI-zero frequency ratio (ki = kp wv / ratio).
        velocity_filter_hz: first-order low pass on the velocity feedback, Hz (0 = off).
        position_bandwidth_hz: position-loop gain as a frequency, Hz (kp = 2 pi f, 1/s).
        velocity_feedforward_gain: weight of the velocity feed-forward (0x60B1 / csp), 1.
        force_feedforward_gain: weight of the force feed-forward (0x60B2), 1.
        current_compute_delay: apply each current-loop voltage one current period late, as a
            drive that samples, computes, then updates the PWM does.
        back_emf_feedforward: add K_e * v_estimate to the current-loop voltage.
        max_velocity_m_s: limit of the velocity demand, m/s (0 = none).
        position_feedback: "motor" (semi-closed loop) or "load" (needs a load encoder).
        current_kp_v_a, current_ki_v_as, velocity_kp_n_s_m, velocity_ki_n_m, position_kp_1_s:
            explicit gains (V/A, V/(A s), N s/m, N/m, 1/s) instead of the designed ones.
    """

    current_rate_hz: float = 16_000.0
    velocity_rate_hz: float = 4_000.0
    position_rate_hz: float = 1_000.0
    plant_steps_per_current: int = 1
    current_bandwidth_hz: float = 800.0
    velocity_bandwidth_hz: float = 100.0
    velocity_integral_ratio: float = 4.0
    velocity_filter_hz: float = 1_000.0
    position_bandwidth_hz: float = 20.0
    velocity_feedforward_gain: float = 1.0
    force_feedforward_gain: float = 1.0
    current_compute_delay: bool = True
    back_emf_feedforward: bool = True
    max_velocity_m_s: float = 0.0
    position_feedback: Literal["motor", "load"] = "motor"
    current_kp_v_a: float | None = None
    current_ki_v_as: float | None = None
    velocity_kp_n_s_m: float | None = None
    velocity_ki_n_m: float | None = None
    position_kp_1_s: float | None = None

    def steps(self) -> tuple[float, int, int, int]:
        """(plant step s, current, velocity, position periods in plant steps)."""
        for name in ("current_rate_hz", "velocity_rate_hz", "position_rate_hz"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"LoopConfig.{name} must be positive, got {getattr(self, name)}")
        if int(self.plant_steps_per_current) < 1:
            raise ValueError("LoopConfig.plant_steps_per_current must be >= 1, got "
                             f"{self.plant_steps_per_current}")
        n_cur = int(self.plant_steps_per_current)
        h = 1.0 / (self.current_rate_hz * n_cur)
        n_vel = _whole(self.current_rate_hz / self.velocity_rate_hz, "velocity_rate_hz",
                       "current_rate_hz") * n_cur
        n_pos = _whole(self.velocity_rate_hz / self.position_rate_hz, "position_rate_hz",
                       "velocity_rate_hz") * n_vel
        return h, n_cur, n_vel, n_pos


@dataclass(frozen=True)
class LoopGains:
    """The gains in use (designed or explicit)."""

    current_kp_v_a: float
    current_ki_v_as: float
    velocity_kp_n_s_m: float
    velocity_ki_n_m: float
    position_kp_1_s: float


def _default_effects() -> tuple[Effect, ...]:
    return (CoulombFriction(fc_n=20.0), ViscousFriction(fv_n_s_m=100.0))


@dataclass(frozen=True)
class ServoAxisConfig:
    """One linear axis: motor, carriage, load effects, sensors and loops.

    Attributes:
        motor: :class:`RotaryMotor` on a ball screw (default: 0.6 N m/A servo, 10 mm lead)
            or :class:`LinearMotor`.
        load_mass_kg: carriage + payload moved by the axis, kg (the motor adds its reflected
            inertia or forcer mass; default total ~25 kg).
        effects: load effects from :mod:`drives.plant.effects` (default: 20 N Coulomb,
            100 N s/m viscous friction). For two-mass models use
            :func:`drives.plant.motor.two_mass_resonance` / ``backlash_between`` so the mass
            split follows the motor and the carriage.
        sensors: encoders, index, switches, noise.
        loops: rates and gains.
    """

    motor: Motor = field(default_factory=RotaryMotor)
    load_mass_kg: float = 15.0
    effects: tuple[Effect, ...] = field(default_factory=_default_effects)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self) -> None:
        if not self.load_mass_kg > 0.0:
            raise ValueError(f"ServoAxisConfig.load_mass_kg must be positive, got {self.load_mass_kg}")
        if self.loops.position_feedback not in ("motor", "load"):
            raise ValueError("LoopConfig.position_feedback must be 'motor' or 'load', got "
                             f"{self.loops.position_feedback!r}")
        if self.loops.position_feedback == "load" and self.sensors.load_encoder_counts_per_m <= 0:
            raise ValueError("LoopConfig.position_feedback = 'load' needs "
                             "SensorConfig.load_encoder_counts_per_m > 0")

    @property
    def moving_mass_kg(self) -> float:
        """Total mass seen at the load: carriage + reflected motor, kg."""
        return self.load_mass_kg + self.motor.reflected_mass_kg

    @property
    def force_constant_n_a(self) -> float:
        m = self.motor
        return m.force_constant_n_a

    @property
    def back_emf_v_s_m(self) -> float:
        return self.motor.back_emf_v_s_m

    def gains(self) -> LoopGains:
        lc = self.loops
        m = self.motor
        ckp, cki = design_current_pi(m.inductance_h, m.resistance_ohm, lc.current_bandwidth_hz)
        vkp, vki = design_velocity_pi(self.moving_mass_kg, lc.velocity_bandwidth_hz,
                                      lc.velocity_integral_ratio)
        pkp = design_position_p(lc.position_bandwidth_hz)
        return LoopGains(
            current_kp_v_a=ckp if lc.current_kp_v_a is None else lc.current_kp_v_a,
            current_ki_v_as=cki if lc.current_ki_v_as is None else lc.current_ki_v_as,
            velocity_kp_n_s_m=vkp if lc.velocity_kp_n_s_m is None else lc.velocity_kp_n_s_m,
            velocity_ki_n_m=vki if lc.velocity_ki_n_m is None else lc.velocity_ki_n_m,
            position_kp_1_s=pkp if lc.position_kp_1_s is None else lc.position_kp_1_s,
        )

    def plant_flat(self) -> np.ndarray:
        """The effect library's flat vector with this axis's moving mass."""
        return model_to_flat(self.moving_mass_kg, list(self.effects))

    def drive_flat(self) -> np.ndarray:
        """The kernel's drive vector (``drives.plant.kernel.D_*``)."""
        lc, m, sc = self.loops, self.motor, self.sensors
        h, n_cur, n_vel, n_pos = lc.steps()
        g = self.gains()
        pd = np.zeros(K.N_DRIVE)
        pd[K.D_H] = h
        pd[K.D_N_CUR] = n_cur
        pd[K.D_N_VEL] = n_vel
        pd[K.D_N_POS] = n_pos
        pd[K.D_KF] = m.force_constant_n_a
        pd[K.D_KE] = m.back_emf_v_s_m
        pd[K.D_R] = m.resistance_ohm
        pd[K.D_L] = m.inductance_h
        pd[K.D_UMAX] = m.voltage_limit_v
        pd[K.D_IMAX] = m.max_current_a
        pd[K.D_ICONT] = m.continuous_current_a
        pd[K.D_CUR_KP] = g.current_kp_v_a
        pd[K.D_CUR_KI] = g.current_ki_v_as
        pd[K.D_CUR_DELAY] = 1.0 if lc.current_compute_delay else 0.0
        pd[K.D_EMF_FF] = 1.0 if lc.back_emf_feedforward else 0.0
        pd[K.D_VEL_KP] = g.velocity_kp_n_s_m
        pd[K.D_VEL_KI] = g.velocity_ki_n_m
        pd[K.D_VEL_LPF_ALPHA] = (loops.lowpass1_alpha(lc.velocity_filter_hz, n_vel * h)
                                 if lc.velocity_filter_hz > 0.0 else 1.0)
        pd[K.D_POS_KP] = g.position_kp_1_s
        pd[K.D_VFF_GAIN] = lc.velocity_feedforward_gain
        pd[K.D_FFF_GAIN] = lc.force_feedforward_gain
        pd[K.D_VMAX] = lc.max_velocity_m_s
        pd[K.D_CPM_MOTOR] = sc.motor_counts_per_m(m.m_per_motor_rev)
        pd[K.D_CPM_LOAD] = sc.load_encoder_counts_per_m
        pd[K.D_POS_NOISE] = sc.position_noise_m
        pd[K.D_CUR_NOISE] = sc.current_noise_a
        pd[K.D_INDEX_OFFSET] = sc.index_offset_m
        pd[K.D_INDEX_PERIOD] = sc.resolved_index_period_m(m.m_per_motor_rev)
        pd[K.D_NEG_LIMIT] = sc.negative_limit_m
        pd[K.D_POS_LIMIT] = sc.positive_limit_m
        pd[K.D_HOME_LO] = sc.home_switch_low_m
        pd[K.D_HOME_HI] = sc.home_switch_high_m
        pd[K.D_POS_FB_LOAD] = 1.0 if lc.position_feedback == "load" else 0.0
        a = math.exp(-m.resistance_ohm * h / m.inductance_h)
        pd[K.D_ELEC_A] = a
        pd[K.D_ELEC_MEAN] = (1.0 - a) * m.inductance_h / (m.resistance_ohm * h)
        return pd


@dataclass(slots=True)
class AxisCommand:
    """Set-points for one cycle, SI, as the CiA 402 device hands them to the cascade.

    Attributes:
        mode: :class:`LoopMode`.
        position_m: position demand (POSITION), m.
        velocity_m_s: velocity feed-forward (POSITION) or demand (VELOCITY), m/s.
        force_n: force feed-forward (POSITION, VELOCITY) or demand (TORQUE), N at the load.
        velocity_offset_m_s: 0x60B1 velocity offset, added to ``velocity_m_s``, m/s.
        force_offset_n: 0x60B2 torque offset as force, added to ``force_n``, N.
        deceleration_m_s2: ramp-to-stop deceleration (0x6085 quick stop, or 0x6084), m/s^2.

    Within a cycle the position demand is interpolated linearly from the previous cycle's
    ``position_m`` to this one, reaching it at the last position-loop sample of the cycle; with
    the default position loop at the 1 ms bus rate the new demand applies at once and is held.
    """

    mode: LoopMode = LoopMode.DISABLED
    position_m: float = 0.0
    velocity_m_s: float = 0.0
    force_n: float = 0.0
    velocity_offset_m_s: float = 0.0
    force_offset_n: float = 0.0
    deceleration_m_s2: float = 0.0

    @classmethod
    def disabled(cls) -> AxisCommand:
        return cls(LoopMode.DISABLED)

    @classmethod
    def position(cls, position_m: float, velocity_m_s: float = 0.0,
                 force_n: float = 0.0) -> AxisCommand:
        return cls(LoopMode.POSITION, position_m, velocity_m_s, force_n)

    @classmethod
    def velocity(cls, velocity_m_s: float, force_n: float = 0.0) -> AxisCommand:
        return cls(LoopMode.VELOCITY, 0.0, velocity_m_s, force_n)

    @classmethod
    def torque(cls, force_n: float) -> AxisCommand:
        return cls(LoopMode.TORQUE, 0.0, 0.0, force_n)

    @classmethod
    def ramp_to_stop(cls, deceleration_m_s2: float) -> AxisCommand:
        return cls(LoopMode.RAMP_TO_STOP, deceleration_m_s2=deceleration_m_s2)

    @classmethod
    def from_setpoints(cls, setpoints: object) -> AxisCommand:
        """From a :class:`drives.cia402.modes.LoopSetpoints` (offsets already summed there):
        a position means POSITION, else a velocity means VELOCITY, else TORQUE."""
        q = getattr(setpoints, "position_m")  # noqa: B009 - duck-typed, no cia402 import
        v = getattr(setpoints, "velocity_m_s")  # noqa: B009
        f = float(getattr(setpoints, "force_n"))  # noqa: B009
        if q is not None:
            return cls(LoopMode.POSITION, float(q), float(v or 0.0), f)
        if v is not None:
            return cls(LoopMode.VELOCITY, 0.0, float(v), f)
        return cls(LoopMode.TORQUE, 0.0, 0.0, f)


@dataclass(slots=True)
class Actuals:
    """What the drive measured at the end of a cycle (SI; counts for the OD where noted).

    Attributes:
        time_s: drive time at the end of the cycle, s.
        position_counts: motor encoder, counts (0x6063/0x6064 in this drive's units).
        position_m: motor encoder in metres of load travel (quantised).
        load_position_counts, load_position_m: load encoder (None without one).
        velocity_m_s: filtered velocity estimate of the velocity loop (0x606C), m/s.
        current_a: measured current (0x6078 source), A.
        force_n: K_f * measured current, N at the load (0x6077 source).
        torque_nm: motor torque (rotary), or the force (linear motor), CiA 402's "torque".
        voltage_v: voltage on the motor terminals, V.
        following_error_m: demand - feedback at the last position-loop sample (0x60F4), m.
        position_demand_m, velocity_demand_m_s, force_demand_n: loop demands (0x6062, 0x606B,
            0x6074 sources).
        digital_inputs: 0x60FD bits (0 negative limit, 1 positive limit, 2 home switch).
        negative_limit, positive_limit, home_switch: the same, as booleans.
        index_position_m / index_counts / index_time_s: the first index crossing in the cycle
            (exact position, its count, the time) or None.
        home_edge_position_m: load position at the first home-switch edge in the cycle, or None.
        home_edge_rising: True when that edge activated the switch.
        internal_limit_active: the current limit clamped the demand during the cycle
            (statusword bit 11).
        voltage_saturated: the current loop hit the voltage limit during the cycle.
        i2t_a2s: I2t accumulator, A^2 s above the continuous current.
        i2t_ratio: i2t_a2s / the motor's I2t budget (>= 1: sustained over-current).
        stopped: a ramp to stop reached zero velocity and holds.
    """

    time_s: float
    position_counts: int
    position_m: float
    load_position_counts: int | None
    load_position_m: float | None
    velocity_m_s: float
    current_a: float
    force_n: float
    torque_nm: float
    voltage_v: float
    following_error_m: float
    position_demand_m: float
    velocity_demand_m_s: float
    force_demand_n: float
    digital_inputs: int
    negative_limit: bool
    positive_limit: bool
    home_switch: bool
    index_position_m: float | None
    index_counts: int | None
    index_time_s: float | None
    home_edge_position_m: float | None
    home_edge_rising: bool
    internal_limit_active: bool
    voltage_saturated: bool
    i2t_a2s: float
    i2t_ratio: float
    stopped: bool


@dataclass(frozen=True, slots=True)
class PlantTruth:
    """The simulated physical state (not visible to the drive), for tests and the twin."""

    time_s: float
    motor_position_m: float
    motor_velocity_m_s: float
    load_position_m: float
    load_velocity_m_s: float
    current_a: float


class ServoAxisSim:
    """One drive's loops and plant, advanced a bus cycle at a time (compiled kernel)."""

    def __init__(self, config: ServoAxisConfig | None = None, *, position_m: float = 0.0) -> None:
        self.config = config if config is not None else ServoAxisConfig()
        self.gains = self.config.gains()
        self._pp = self.config.plant_flat()
        self._pd = self.config.drive_flat()
        self.plant_step_s = float(self._pd[K.D_H])
        self._x = np.zeros(K.N_STATE)
        self._rng = np.array([self.config.sensors.seed], dtype=np.uint64)
        self._cmd = np.zeros(K.N_CMD)
        self._out = np.zeros(K.N_OUT)
        self._no_trace = np.zeros((0, K.N_TRACE))
        self._cycle_s = -1.0
        self._n = 0
        self._cpm = float(self._pd[K.D_CPM_MOTOR])
        self._cpm_load = float(self._pd[K.D_CPM_LOAD])
        m = self.config.motor
        self._torque_per_n = 1.0 / m.rad_per_m if isinstance(m, RotaryMotor) else 1.0
        self._i2t_budget = i2t_limit_a2s(m)
        self.reset(position_m)
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel now, on scratch copies of the arrays.

        The first call of a numba function compiles it: seconds with a cold cache. A drive on
        wall time must not take that stall inside its first control cycle (an SDO or SYNC would
        go unanswered), so construction pays it instead, and the state is untouched.
        """
        K.advance_cycle(1, self._x.copy(), self._rng.copy(), self._pp.copy(), self._pd.copy(),
                        self._cmd.copy(), self._out.copy(), self._no_trace)

    # -- state ---------------------------------------------------------------------------------
    def reset(self, position_m: float = 0.0, velocity_m_s: float = 0.0) -> None:
        """Put the axis at rest (or moving) at ``position_m``, disabled, at time 0."""
        x = self._x
        x[:] = 0.0
        x[K.X_QM] = x[K.X_QL] = position_m
        x[K.X_VM] = x[K.X_VL] = velocity_m_s
        link = next((e for e in self.config.effects if isinstance(e, Linkage)), None)
        if link is not None:
            # the joint where the screw at position_m meets it, the transmission relaxed
            x[K.X_QL] = link.load_for_travel_m(position_m)
            x[K.X_VL] = velocity_m_s / link.ratio(x[K.X_QL])
        q_meas = math.floor(position_m * self._cpm + 0.5) / self._cpm
        x[K.X_QM_MEAS] = x[K.X_QMEAS_PREV] = q_meas
        x[K.X_Q_DEMAND] = x[K.X_Q_PREV_TARGET] = q_meas
        x[K.X_V_EST] = velocity_m_s
        x[K.X_VALID_VEL] = 1.0
        x[K.X_PREV_MODE] = K.MODE_DISABLED
        self._rng[0] = np.uint64(self.config.sensors.seed)

    def set_effects(self, effects: list[Effect] | tuple[Effect, ...]) -> None:
        """Replace the load effects (e.g. with what the twin fitted); the state is kept."""
        self._pp = model_to_flat(self.config.moving_mass_kg, list(effects))

    def set_current_limit_a(self, max_current_a: float) -> None:
        """Change the current limit at run time (0x6073 max current, 0x6072 max torque)."""
        if not max_current_a > 0.0:
            raise ValueError(f"max_current_a must be positive, got {max_current_a}")
        self._pd[K.D_IMAX] = max_current_a

    def set_max_velocity_m_s(self, max_velocity_m_s: float) -> None:
        """Limit the velocity demand (0x6080 max motor speed / 0x607F); 0 removes the limit."""
        if max_velocity_m_s < 0.0:
            raise ValueError(f"max_velocity_m_s must be >= 0, got {max_velocity_m_s}")
        self._pd[K.D_VMAX] = max_velocity_m_s

    def set_gains(self, gains: LoopGains) -> None:
        """Replace the loop gains (e.g. from the drive's tuning objects); the state is kept."""
        self.gains = gains
        pd = self._pd
        pd[K.D_CUR_KP] = gains.current_kp_v_a
        pd[K.D_CUR_KI] = gains.current_ki_v_as
        pd[K.D_VEL_KP] = gains.velocity_kp_n_s_m
        pd[K.D_VEL_KI] = gains.velocity_ki_n_m
        pd[K.D_POS_KP] = gains.position_kp_1_s

    @property
    def current_limit_a(self) -> float:
        return float(self._pd[K.D_IMAX])

    @property
    def time_s(self) -> float:
        return float(self._x[K.X_TICK]) * self.plant_step_s

    def truth(self) -> PlantTruth:
        x = self._x
        return PlantTruth(self.time_s, float(x[K.X_QM]), float(x[K.X_VM]), float(x[K.X_QL]),
                          float(x[K.X_VL]), float(x[K.X_I]))

    def lock_loops_to_now(self) -> None:
        """Make the next plant step a position-loop tick (a drive synchronised to SYNC).

        A drive locks its control cycle to the SYNC (a PLL in real firmware), so the position
        loop samples right after it. The plant is not touched: only the loop-phase counter is
        set back to the last whole position period, which also shifts the plant's own time base
        (``time_s``, used by time-dependent effects) by less than one position period.
        """
        n_pos = int(self._pd[K.D_N_POS])
        tick = int(self._x[K.X_TICK])
        self._x[K.X_TICK] = float(tick - tick % n_pos)

    def steps_per_cycle(self, cycle_s: float) -> int:
        n = round(cycle_s / self.plant_step_s)
        if n < 1 or abs(n * self.plant_step_s - cycle_s) > 1e-9 * max(cycle_s, 1e-3):
            raise ValueError(f"cycle_s = {cycle_s} s is not a whole number of plant steps "
                             f"({self.plant_step_s} s)")
        return n

    # -- the hot path --------------------------------------------------------------------------
    def advance(self, cycle_s: float, command: AxisCommand) -> Actuals:
        """Run the loops and the plant for one bus cycle of ``cycle_s`` seconds."""
        self._load_command(command)
        return self._actuals(self.advance_loaded(cycle_s))

    def advance_loaded(self, cycle_s: float) -> float:
        """:meth:`advance` on the command already in the command array (``_load_command``'s, or
        the drive's fast path's), without the record: the kernel's outputs are left in ``_out``.
        Returns the cycle length the outputs' record is of (``_actuals``' ``cycle_s``): this
        cycle's here; a sim that runs the kernel a plant step at a time (the up-axis's coupled
        mechanics) returns the step's."""
        if cycle_s != self._cycle_s:
            self._n = self.steps_per_cycle(cycle_s)
            self._cycle_s = cycle_s
        K.advance_cycle(self._n, self._x, self._rng, self._pp, self._pd, self._cmd, self._out,
                        self._no_trace)
        return cycle_s

    def advance_traced(self, cycle_s: float, command: AxisCommand) -> tuple[Actuals, np.ndarray]:
        """:meth:`advance`, also returning every plant step (columns ``kernel.T_*``)."""
        n = self.steps_per_cycle(cycle_s)
        trace = np.zeros((n, K.N_TRACE))
        self._load_command(command)
        K.advance_cycle(n, self._x, self._rng, self._pp, self._pd, self._cmd, self._out, trace)
        return self._actuals(cycle_s), trace

    def _load_command(self, c: AxisCommand) -> None:
        cmd = self._cmd
        cmd[K.C_MODE] = c.mode
        cmd[K.C_POSITION] = c.position_m
        cmd[K.C_VELOCITY] = c.velocity_m_s
        cmd[K.C_FORCE] = c.force_n
        cmd[K.C_VEL_OFFSET] = c.velocity_offset_m_s
        cmd[K.C_FORCE_OFFSET] = c.force_offset_n
        cmd[K.C_DECEL] = c.deceleration_m_s2

    def _actuals(self, cycle_s: float, o: list[float] | None = None) -> Actuals:
        """The record of a cycle of ``cycle_s`` from the kernel's outputs ``o`` (``_out.tolist()``,
        the last cycle's by default). One method, not a wrapper: it runs every cycle."""
        if o is None:
            o = self._out.tolist()
        counts = int(o[K.O_QM_COUNTS])
        if self._cpm_load > 0.0:
            load_counts = int(o[K.O_QL_COUNTS])
            lc: int | None = load_counts
            lq: float | None = load_counts / self._cpm_load
        else:
            lc = lq = None
        sw = int(o[K.O_SWITCHES])
        if o[K.O_INDEX_FRAC] >= 0.0:
            index_m = o[K.O_INDEX_POS]
            ip: float | None = index_m
            ic: int | None = math.floor(index_m * self._cpm + 0.5)
            it: float | None = o[K.O_T] - cycle_s + o[K.O_INDEX_FRAC]
        else:
            ip = ic = it = None
        he = o[K.O_HOME_EDGE_SEEN]
        force = o[K.O_FORCE]
        return Actuals(
            o[K.O_T], counts, counts / self._cpm, lc, lq, o[K.O_V_EST], o[K.O_CURRENT], force,
            force * self._torque_per_n, o[K.O_VOLTAGE], o[K.O_FE], o[K.O_Q_DEMAND],
            o[K.O_V_DEMAND], o[K.O_F_DEMAND], sw, bool(sw & SWITCH_NEGATIVE_LIMIT),
            bool(sw & SWITCH_POSITIVE_LIMIT), bool(sw & SWITCH_HOME), ip, ic, it,
            o[K.O_HOME_EDGE_POS] if he != 0.0 else None, he > 0.0, o[K.O_LIMIT_ACTIVE] > 0.0,
            o[K.O_VOLT_SAT] > 0.0, o[K.O_I2T], o[K.O_I2T] / self._i2t_budget,
            o[K.O_RAMP_DONE] > 0.0,
        )


#: The name the architecture note uses for the same object.
DriveSimulation = ServoAxisSim

__all__ = [
    "Actuals",
    "AxisCommand",
    "ServoAxisConfig",
    "DriveSimulation",
    "LinearMotor",
    "LoopConfig",
    "LoopGains",
    "LoopMode",
    "PlantTruth",
    "RotaryMotor",
    "SensorConfig",
    "ServoAxisSim",
]


def _whole(ratio: float, name: str, over: str) -> int:
    n = round(ratio)
    if n < 1 or abs(n - ratio) > 1e-9 * ratio:
        raise ValueError(f"LoopConfig.{name} must divide {over} by a whole number, ratio {ratio}")
    return int(n)
