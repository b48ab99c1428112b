"""Motor electrics and transmission of one axis, referred to the load (SI, metres of travel).

Two motors, one equivalent model. Everything the compiled kernel needs is the linear-axis form
of the book's linear-motor equations::

    M x'' + D x' + F_load = K_f I_a          (mechanics, in drives.plant.effects)
    K_e x' + L_a I_a' + R_a I_a = u           (armature / q-axis circuit)

- :class:`LinearMotor`: ``K_f`` in N/A and ``K_e`` in V s/m are the datasheet values.
- :class:`RotaryMotor` on a ball screw (and optional gear): torque constant ``K_t`` (N m/A),
  back-EMF constant ``K_e`` (V s/rad), rotor inertia ``J`` (kg m^2). The transmission
  ``n = 2 pi * gear_ratio / lead_m`` (rad of motor per metre of travel) gives the linear
  equivalents ``K_f = K_t n``, ``K_e,lin = K_e n`` and the reflected mass ``J n^2`` that is
  added to the moving mass. The screw is ideal (efficiency 1, no compliance; compliance and
  backlash are the ``resonance``/``backlash`` effects).

For a PMSM the parameters are those of the equivalent q-axis circuit with field-oriented
control (``i_d = 0``): ``R``, ``L`` per phase, ``K_t = 1.5 p psi``. The voltage the current
loop may use is ``bus_voltage_v * max_modulation``: ``1/sqrt(3)`` is the peak phase voltage of
space-vector PWM (the PMSM default), ``1`` suits a DC motor on an H bridge.

Default values: a 400-750 W class AC servo (0.6 N m/A, 1.5 ohm, 4 mH, 0.25e-4 kg m^2) on a
10 mm lead screw, 320 V bus, 9 A peak and 3 A continuous. Reflected through the screw the
rotor adds ~9.9 kg, so with the 15 kg carriage of :class:`drives.axis_sim.ServoAxisConfig` the
moving mass is ~25 kg, the peak force ~3.4 kN and the voltage-limited speed ~0.49 m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drives.plant.effects import Backlash, Resonance


@dataclass(frozen=True)
class RotaryMotor:
    """Rotary servo motor driving the load through a ball screw (and an optional gear).

    Attributes:
        torque_constant_nm_a: K_t, N m per A (q-axis current).
        back_emf_v_s_rad: K_e, V per rad/s (equal to K_t in SI for an ideal machine).
        resistance_ohm: R, armature / phase resistance, ohm.
        inductance_h: L, armature / q-axis inductance, H.
        rotor_inertia_kg_m2: J of rotor + coupling + screw, referred to the motor shaft.
        lead_m: ball-screw lead, metres of travel per screw revolution.
        gear_ratio: motor revolutions per screw revolution (1 = direct coupling).
        bus_voltage_v: DC link voltage, V.
        max_modulation: usable fraction of the bus voltage (see module docstring).
        max_current_a: peak current limit (0x6073 at 100 %), A.
        continuous_current_a: rated / continuous current for the I2t model (0x6075), A.
        i2t_time_s: time the peak current may flow from cold before the I2t limit (s).
    """

    torque_constant_nm_a: float = 0.6
    back_emf_v_s_rad: float = 0.6
    resistance_ohm: float = 1.5
    inductance_h: float = 4e-3
    rotor_inertia_kg_m2: float = 0.25e-4
    lead_m: float = 0.010
    gear_ratio: float = 1.0
    bus_voltage_v: float = 320.0
    max_modulation: float = 1.0 / math.sqrt(3.0)
    max_current_a: float = 9.0
    continuous_current_a: float = 3.0
    i2t_time_s: float = 2.0

    def __post_init__(self) -> None:
        _check_positive(self, ("torque_constant_nm_a", "back_emf_v_s_rad", "resistance_ohm",
                               "inductance_h", "lead_m", "gear_ratio", "bus_voltage_v",
                               "max_modulation", "max_current_a", "continuous_current_a",
                               "i2t_time_s"))
        if self.rotor_inertia_kg_m2 < 0.0:
            raise ValueError(f"RotaryMotor.rotor_inertia_kg_m2 must be >= 0, got {self.rotor_inertia_kg_m2}")

    @property
    def rad_per_m(self) -> float:
        """Transmission n: motor angle per metre of load travel, rad/m."""
        return 2.0 * math.pi * self.gear_ratio / self.lead_m

    @property
    def m_per_motor_rev(self) -> float:
        return self.lead_m / self.gear_ratio

    @property
    def force_constant_n_a(self) -> float:
        return self.torque_constant_nm_a * self.rad_per_m

    @property
    def back_emf_v_s_m(self) -> float:
        return self.back_emf_v_s_rad * self.rad_per_m

    @property
    def reflected_mass_kg(self) -> float:
        """Rotor inertia seen at the load, J n^2, kg."""
        return self.rotor_inertia_kg_m2 * self.rad_per_m**2

    @property
    def voltage_limit_v(self) -> float:
        return self.bus_voltage_v * self.max_modulation

    def torque_from_force(self, force_n: float) -> float:
        """Motor torque (N m) that makes ``force_n`` at the load."""
        return force_n / self.rad_per_m


@dataclass(frozen=True)
class LinearMotor:
    """Linear motor (the book's form). K_e in V s/m equals K_f in N/A for an ideal machine.

    Attributes:
        force_constant_n_a: K_f, N per A.
        back_emf_v_s_m: K_e, V per m/s.
        resistance_ohm, inductance_h: R_a (ohm), L_a (H).
        forcer_mass_kg: moving primary (coil) mass added to the load mass, kg.
        bus_voltage_v, max_modulation, max_current_a, continuous_current_a, i2t_time_s: as for
            :class:`RotaryMotor`.
    """

    force_constant_n_a: float = 50.0
    back_emf_v_s_m: float = 50.0
    resistance_ohm: float = 3.0
    inductance_h: float = 12e-3
    forcer_mass_kg: float = 2.0
    bus_voltage_v: float = 320.0
    max_modulation: float = 1.0 / math.sqrt(3.0)
    max_current_a: float = 10.0
    continuous_current_a: float = 3.5
    i2t_time_s: float = 2.0

    def __post_init__(self) -> None:
        _check_positive(self, ("force_constant_n_a", "back_emf_v_s_m", "resistance_ohm",
                               "inductance_h", "bus_voltage_v", "max_modulation",
                               "max_current_a", "continuous_current_a", "i2t_time_s"))
        if self.forcer_mass_kg < 0.0:
            raise ValueError(f"LinearMotor.forcer_mass_kg must be >= 0, got {self.forcer_mass_kg}")

    @property
    def m_per_motor_rev(self) -> float:
        """0: a linear motor has no revolution (index marks come from the scale)."""
        return 0.0

    @property
    def reflected_mass_kg(self) -> float:
        return self.forcer_mass_kg

    @property
    def voltage_limit_v(self) -> float:
        return self.bus_voltage_v * self.max_modulation

    def torque_from_force(self, force_n: float) -> float:
        """CiA 402 calls a linear motor's force its torque: the identity."""
        return force_n


Motor = RotaryMotor | LinearMotor


def i2t_limit_a2s(motor: Motor) -> float:
    """The I2t budget: (I_peak^2 - I_cont^2) * i2t_time_s, A^2 s."""
    return (motor.max_current_a**2 - motor.continuous_current_a**2) * motor.i2t_time_s


def design_current_pi(inductance_h: float, resistance_ohm: float,
                      bandwidth_hz: float) -> tuple[float, float]:
    """Current PI by pole-zero cancellation: kp = L wc (V/A), ki = R wc (V/(A s)).

    The PI zero ki/kp = R/L cancels the electrical pole, leaving the open loop wc/s, so the
    closed loop is first order with time constant 1/wc (63 % of a step after 1/wc).
    """
    if bandwidth_hz <= 0.0:
        raise ValueError(f"current-loop bandwidth_hz must be positive, got {bandwidth_hz}")
    wc = 2.0 * math.pi * bandwidth_hz
    return inductance_h * wc, resistance_ohm * wc


def design_velocity_pi(mass_kg: float, bandwidth_hz: float,
                       integral_ratio: float = 4.0) -> tuple[float, float]:
    """Velocity PI on a rigid mass: kp = M wv (N s/m), ki = kp wv / integral_ratio (N/m).

    The PI zero sits ``integral_ratio`` below the crossover (symmetric-optimum style), so the
    integrator costs ~atan(1/integral_ratio) of phase margin (14 deg at 4).
    """
    if bandwidth_hz <= 0.0 or integral_ratio <= 0.0:
        raise ValueError(f"velocity-loop bandwidth_hz ({bandwidth_hz}) and integral_ratio "
                         f"({integral_ratio}) must be positive")
    wv = 2.0 * math.pi * bandwidth_hz
    kp = mass_kg * wv
    return kp, kp * wv / integral_ratio


def design_position_p(bandwidth_hz: float) -> float:
    """Position P gain (1/s, the 'Kv factor'): kp = 2 pi f."""
    if bandwidth_hz <= 0.0:
        raise ValueError(f"position-loop bandwidth_hz must be positive, got {bandwidth_hz}")
    return 2.0 * math.pi * bandwidth_hz


def two_mass_resonance(motor_side_kg: float, load_side_kg: float, stiffness_n_m: float,
                       damping_ratio: float = 0.02) -> Resonance:
    """The ``resonance`` effect of a spring ``stiffness_n_m`` between two masses.

    The effect library parameterises the flexible mode by its free-free frequency and the load
    mass fraction; this converts from the physical description:
    ``omega^2 = k (m1 + m2) / (m1 m2)``, fraction ``m2 / (m1 + m2)``. With a rotary motor use
    ``motor_side_kg = motor.reflected_mass_kg`` (plus any mass on the motor side of the spring).
    """
    if motor_side_kg <= 0.0 or load_side_kg <= 0.0 or stiffness_n_m <= 0.0:
        raise ValueError("two_mass_resonance: masses and stiffness must be positive, got "
                         f"{motor_side_kg}, {load_side_kg}, {stiffness_n_m}")
    total = motor_side_kg + load_side_kg
    omega = math.sqrt(stiffness_n_m * total / (motor_side_kg * load_side_kg))
    return Resonance(frequency_hz=omega / (2.0 * math.pi), damping_ratio=damping_ratio,
                     load_mass_fraction=load_side_kg / total)


def backlash_between(motor_side_kg: float, load_side_kg: float, gap_m: float,
                     contact_stiffness_n_m: float) -> Backlash:
    """The ``backlash`` effect for a dead band ``gap_m`` with a contact spring (no resonance)."""
    res = two_mass_resonance(motor_side_kg, load_side_kg, contact_stiffness_n_m)
    return Backlash(gap_m=gap_m, load_mass_fraction=res.load_mass_fraction,
                    contact_frequency_hz=res.frequency_hz)


def _check_positive(obj: object, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0.0:
            raise ValueError(f"{type(obj).__name__}.{name} must be positive, got {value}")
