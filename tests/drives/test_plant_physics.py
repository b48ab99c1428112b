"""The drive's plant against closed forms: current loop, rigid and two-mass mechanics, effects.

Each test runs the compiled drive kernel (drives.plant.kernel) through ServoAxisSim, usually in
cyclic torque mode (CiA 402-2 clause 16, the force demand goes straight to the current loop) so
the mechanics see a known force, and compares with the textbook answer.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lombscargle

from drives.axis_sim import AxisCommand, LoopConfig, ServoAxisConfig, ServoAxisSim
from drives.plant import kernel as K
from drives.plant.effects import (
    Cogging,
    CoulombFriction,
    ViscousFriction,
    model_to_flat,
)
from drives.plant.motor import (
    LinearMotor,
    RotaryMotor,
    backlash_between,
    design_current_pi,
    two_mass_resonance,
)
from drives.plant.sensors import SensorConfig

CYCLE_S = 1e-3


def run_traced(sim: ServoAxisSim, command: AxisCommand, duration_s: float) -> np.ndarray:
    rows = []
    for _ in range(round(duration_s / CYCLE_S)):
        _, tr = sim.advance_traced(CYCLE_S, command)
        rows.append(tr)
    return np.vstack(rows)


def test_current_loop_step_reaches_63_percent_after_one_over_wc() -> None:
    """PI by pole-zero cancellation (kp = L wc, ki = R wc): first order, tau = 1/wc."""
    motor = RotaryMotor()
    loops = LoopConfig(current_bandwidth_hz=800.0)
    # a locked rotor (friction far above the force) isolates the armature circuit
    sim = ServoAxisSim(ServoAxisConfig(motor=motor, effects=(CoulombFriction(fc_n=1e6),), loops=loops))
    kp, ki = design_current_pi(motor.inductance_h, motor.resistance_ohm, 800.0)
    assert math.isclose(sim.gains.current_kp_v_a, kp) and math.isclose(sim.gains.current_ki_v_as, ki)
    i_step = 2.0
    tr = run_traced(sim, AxisCommand.torque(i_step * motor.force_constant_n_a), 0.01)
    t, i = tr[:, K.T_T], tr[:, K.T_I]
    t63 = t[np.argmax(i >= 0.632 * i_step)]
    wc = 2 * math.pi * 800.0
    assert abs(t63 * wc - 1.0) < 0.15
    assert abs(i[-1] - i_step) < 1e-3 * i_step  # the integrator removes the static error
    assert i.max() < 1.1 * i_step


def test_rigid_axis_under_constant_force_accelerates_at_f_over_m() -> None:
    """M x'' = F with M = carriage + J n^2 (rotor inertia reflected through the screw)."""
    motor = RotaryMotor()
    cfg = ServoAxisConfig(motor=motor, load_mass_kg=15.0, effects=())
    m_total = 15.0 + motor.rotor_inertia_kg_m2 * (2 * math.pi / motor.lead_m) ** 2
    assert math.isclose(cfg.moving_mass_kg, m_total)
    sim = ServoAxisSim(cfg)
    force = 50.0
    tr = run_traced(sim, AxisCommand.torque(force), 0.15)
    t, v = tr[:, K.T_T], tr[:, K.T_VM]
    sel = t > 0.02  # after the current-loop transient
    accel = np.polyfit(t[sel], v[sel], 1)[0]
    assert abs(accel - force / m_total) < 0.005 * force / m_total
    # the plant's own force is K_t * n * i (ripple: back-EMF feed-forward from the quantised
    # velocity estimate)
    assert abs(np.mean(tr[sel, K.T_F]) - force) < 2e-3 * force


def test_open_loop_plant_kernel_integrates_constant_force_exactly() -> None:
    """effects.plant_substep with no friction: v = F t / M, q = F t^2 / (2 M) (symplectic)."""
    p = model_to_flat(20.0, [])
    state = np.zeros(5)
    n, h = 16_000, 1 / 16_000
    tr = np.zeros((n, 4))
    K.run_plant(state, np.full(n, 40.0), 0.0, h, p, tr)
    assert math.isclose(tr[-1, 1], 40.0 / 20.0 * n * h, rel_tol=1e-12)
    assert math.isclose(tr[-1, 0], 0.5 * 2.0 * (n * h) ** 2, rel_tol=1e-3)


def test_two_mass_axis_rings_at_free_free_frequency() -> None:
    """Two masses joined by a spring k ring at sqrt(k (J1 + J2) / (J1 J2)) (free-free mode).

    A 5 ms force pulse excites the mode, then the power stage is switched off: with the
    bridge open no current flows, so neither the back-EMF (which through the finite current-
    loop bandwidth damps and clamps the motor side) nor the loop alter the free ringing.
    """
    motor = RotaryMotor()
    m1, m2, k = motor.reflected_mass_kg, 15.0, 2e6
    res = two_mass_resonance(m1, m2, k, damping_ratio=0.002)
    sim = ServoAxisSim(ServoAxisConfig(motor=motor, load_mass_kg=m2, effects=(res,)))
    run_traced(sim, AxisCommand.torque(200.0), 0.005)
    tr = run_traced(sim, AxisCommand.disabled(), 0.2)
    t = tr[:, K.T_T]
    x = tr[:, K.T_QM] - tr[:, K.T_QL]
    x = x - x.mean()
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    # linear interpolation of each upward zero crossing
    tc = t[up] - x[up] * (t[up + 1] - t[up]) / (x[up + 1] - x[up])
    f_measured = (len(tc) - 1) / (tc[-1] - tc[0])
    f_expected = math.sqrt(k * (m1 + m2) / (m1 * m2)) / (2 * math.pi)
    assert len(tc) > 10
    assert abs(f_measured / f_expected - 1) < 0.03


def test_coulomb_friction_breakaway() -> None:
    """Below Fc the axis stays at rest; above it accelerates at (F - Fc) / M."""
    fc = 30.0
    cfg = ServoAxisConfig(load_mass_kg=15.0, effects=(CoulombFriction(fc_n=fc),))
    below = ServoAxisSim(cfg)
    run_traced(below, AxisCommand.torque(0.9 * fc), 0.1)
    assert below.truth().motor_position_m == 0.0 and below.truth().motor_velocity_m_s == 0.0

    above = ServoAxisSim(cfg)
    tr = run_traced(above, AxisCommand.torque(1.1 * fc), 0.1)
    sel = tr[:, K.T_T] > 0.02
    accel = np.polyfit(tr[sel, K.T_T], tr[sel, K.T_VM], 1)[0]
    assert above.truth().motor_position_m > 0.0
    assert abs(accel - 0.1 * fc / cfg.moving_mass_kg) < 0.01 * 0.1 * fc / cfg.moving_mass_kg


def test_backlash_dead_band_between_motor_and_load_encoders_equals_gap() -> None:
    """Reversing the motor: the motor-minus-load encoder offset changes by the gap.

    In contact the spring also deflects by the friction force: the band seen at constant
    speed is gap + 2 (Fc + Fv v) / k, which must match within one encoder count.
    """
    motor = RotaryMotor()
    m1, m2 = motor.reflected_mass_kg, 15.0
    gap, k, fc, fv, v = 40e-6, 5e6, 5.0, 20.0, 0.005123  # not whole counts per cycle
    counts_per_m = 5e6
    cfg = ServoAxisConfig(
        motor=motor, load_mass_kg=m2,
        effects=(backlash_between(m1, m2, gap, k), CoulombFriction(fc_n=fc),
                 ViscousFriction(fv_n_s_m=fv)),
        sensors=SensorConfig(load_encoder_counts_per_m=counts_per_m),
    )
    sim = ServoAxisSim(cfg)

    def offset_at_speed(velocity: float) -> float:
        diffs = []
        for j in range(300):
            a = sim.advance(CYCLE_S, AxisCommand.velocity(velocity))
            if j >= 200:
                assert a.load_position_m is not None
                diffs.append(a.position_m - a.load_position_m)
        return float(np.mean(diffs))

    forward = offset_at_speed(v)
    backward = offset_at_speed(-v)
    expected = gap + 2 * (fc + fv * v) / k
    assert abs((forward - backward) - expected) <= 1.0 / counts_per_m


def _cogging_spectrum(velocity: float, period_m: float) -> tuple[float, float]:
    """(spatial period m, temporal frequency Hz) of the force ripple at constant speed."""
    cfg = ServoAxisConfig(effects=(Cogging(amplitude_n=10.0, period_m=period_m),
                              ViscousFriction(fv_n_s_m=50.0)))
    sim = ServoAxisSim(cfg)
    t, q, f = [], [], []
    for j in range(1200):
        a = sim.advance(CYCLE_S, AxisCommand.velocity(velocity))
        if j >= 200:
            t.append(a.time_s)
            q.append(a.position_m)
            f.append(a.force_n)
    ta, qa, fa = np.array(t), np.array(q), np.array(f) - np.mean(f)
    periods = np.linspace(0.3 * period_m, 3 * period_m, 3000)
    spatial = lombscargle(qa, fa, 2 * np.pi / periods)
    freqs = np.linspace(1.0, 100.0, 3000)
    temporal = lombscargle(ta, fa, 2 * np.pi * freqs)
    assert np.ptp(fa) > 10.0  # the velocity loop fights the cogging: the ripple is there
    return float(periods[np.argmax(spatial)]), float(freqs[np.argmax(temporal)])


def test_cogging_is_periodic_in_position_not_in_time() -> None:
    """At 20 and 40 mm/s the force ripple has one spatial period and two temporal frequencies."""
    period = 0.002
    p1, f1 = _cogging_spectrum(0.020, period)
    p2, f2 = _cogging_spectrum(0.040, period)
    assert abs(p1 / period - 1) < 0.02 and abs(p2 / period - 1) < 0.02
    assert abs(f1 - 0.020 / period) < 0.3 and abs(f2 - 0.040 / period) < 0.3
    assert abs(f2 / f1 - 2.0) < 0.05


def test_linear_motor_force_is_kf_times_current() -> None:
    """Book form: K_e x' + L I' + R I = u and M x'' = K_f I; torque reported as force."""
    motor = LinearMotor()
    cfg = ServoAxisConfig(motor=motor, load_mass_kg=10.0, effects=())
    sim = ServoAxisSim(cfg)
    tr = run_traced(sim, AxisCommand.torque(100.0), 0.05)
    a = sim.advance(CYCLE_S, AxisCommand.torque(100.0))
    assert math.isclose(a.force_n, motor.force_constant_n_a * a.current_a)
    assert a.torque_nm == a.force_n
    sel = tr[:, K.T_T] > 0.01
    accel = np.polyfit(tr[sel, K.T_T], tr[sel, K.T_VM], 1)[0]
    assert abs(accel - 100.0 / (10.0 + motor.forcer_mass_kg)) < 0.005 * 100.0 / 12.0


def test_back_emf_without_voltage_reserve_limits_speed() -> None:
    """With the voltage limit reached, K_e v + R I = U_max bounds the speed."""
    motor = RotaryMotor()
    cfg = ServoAxisConfig(motor=motor, effects=(ViscousFriction(fv_n_s_m=100.0),))
    sim = ServoAxisSim(cfg)
    for _ in range(400):
        a = sim.advance(CYCLE_S, AxisCommand.velocity(2.0))
    v = sim.truth().motor_velocity_m_s
    assert a.voltage_saturated
    u = motor.back_emf_v_s_m * v + motor.resistance_ohm * sim.truth().current_a
    assert abs(u - motor.voltage_limit_v) < 0.01 * motor.voltage_limit_v
