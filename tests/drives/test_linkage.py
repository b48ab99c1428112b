"""The effect library's joint transmission (drives/plant/effects.py: ``linkage``,
``motor_viscous_friction``) against geometry and statics written here independently.

The fin actuator (seed-machines.md, 2.1): a 3 mm-lead ball screw whose nut turns the fin
through an inverted slider-crank, ratio about 78 around zero.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from drives.axis_sim import AxisCommand, ServoAxisConfig, ServoAxisSim
from drives.plant import kernel as K
from drives.plant.effects import (
    Linkage,
    MotorViscousFriction,
    PositionSpring,
    Resonance,
    ViscousFriction,
    linkage_travel,
    model_to_flat,
)
from drives.plant.motor import RotaryMotor
from drives.plant.sensors import SensorConfig

LEAD_M = 0.003
ARM_M = 78 * LEAD_M / (2 * math.pi)  # the fin's nominal ratio, 78 motor turns per fin turn
PIVOT_M = 0.15


def _pin_to_trunnion(theta: float, arm: float = ARM_M, pivot: float = PIVOT_M) -> float:
    """Vector geometry: joint axis at the origin, trunnion at (pivot, 0); the pin on the arm at
    angle phi0 + theta, phi0 such that arm and screw are square at theta = 0."""
    phi0 = math.acos(arm / pivot)
    pin = np.array([arm * math.cos(phi0 + theta), arm * math.sin(phi0 + theta)])
    return float(np.linalg.norm(pin - np.array([pivot, 0.0])))


def test_screw_travel_is_the_pin_to_trunnion_distance() -> None:
    l0 = _pin_to_trunnion(0.0)
    phi0 = math.acos(ARM_M / PIVOT_M)
    pin0 = np.array([ARM_M * math.cos(phi0), ARM_M * math.sin(phi0)])
    assert float(np.dot(pin0, pin0 - np.array([PIVOT_M, 0.0]))) == pytest.approx(0.0, abs=1e-15)
    for deg in (-30, -12, -1, 0, 3, 12, 30):
        th = math.radians(deg)
        x, rho = linkage_travel(ARM_M * th, ARM_M, PIVOT_M)
        assert x == pytest.approx(_pin_to_trunnion(th) - l0, abs=1e-12)
        d = 1e-6
        slope = (_pin_to_trunnion(th + d) - _pin_to_trunnion(th - d)) / (2 * d)
        assert rho == pytest.approx(slope / ARM_M, rel=1e-6)


def test_ratio_is_78_around_zero_and_falls_towards_the_ends() -> None:
    """2 pi arm / lead motor radians per fin radian at zero; the slope falls both ways."""
    link = Linkage(ARM_M, PIVOT_M)
    ratio = [2 * math.pi * ARM_M / LEAD_M * link.ratio(ARM_M * math.radians(d)) for d in (-30, -12, 0, 12, 30)]
    assert ratio[2] == pytest.approx(78.0, rel=1e-9)
    assert ratio[0] < ratio[1] < ratio[2] and ratio[2] > ratio[3] > ratio[4]
    assert 75.0 < ratio[3] < 77.5 and 60.0 < ratio[4] < 72.0
    # the inverse
    for q in (-0.015, 0.0, 0.004, 0.018):
        assert link.load_for_travel_m(link.screw_travel_m(q)) == pytest.approx(q, abs=1e-14)


def test_linkage_without_compliance_is_refused() -> None:
    with pytest.raises(ValueError, match="linkage needs the two-mass model"):
        model_to_flat(10.0, [Linkage(ARM_M, PIVOT_M)])
    with pytest.raises(ValueError, match="pivot_distance_m"):
        model_to_flat(10.0, [Linkage(0.2, 0.1), Resonance()])


def _static_joint(force_n: float, k_spring: float, k_coupling: float) -> tuple[float, float]:
    """Statics, independently: the load where the spring holds the coupling force through the
    linkage's virtual work (rho F = k_s q), and the motor where the coupling is stretched by F."""
    def balance(q: float) -> float:
        _, rho = linkage_travel(q, ARM_M, PIVOT_M)
        return rho * force_n - k_spring * q

    q_load = brentq(balance, 0.0, 0.05)
    x, _ = linkage_travel(q_load, ARM_M, PIVOT_M)
    return q_load, x + force_n / k_coupling


def test_two_mass_joint_settles_where_statics_put_it() -> None:
    """A constant force on the motor against a spring on the joint (run_plant, no loops)."""
    m, fraction, freq, zeta = 20.0, 0.1, 120.0, 0.3
    k_spring = 5.0 * (180 / math.pi) / ARM_M**2  # the fin rig's 5 N m/deg
    mu = m * fraction * (1 - fraction)
    k_coupling = (2 * math.pi * freq) ** 2 * mu
    p = model_to_flat(m, [Linkage(ARM_M, PIVOT_M), Resonance(freq, zeta, fraction),
                          PositionSpring(k_n_m=k_spring), ViscousFriction(50.0),
                          MotorViscousFriction(400.0)])
    f = 1500.0
    h = 1.0 / 16000
    state = np.zeros(5)
    trace = np.zeros((32000, 4))
    K.run_plant(state, np.full(32000, f), 0.0, h, p, trace)
    q_load, q_motor = _static_joint(f, k_spring, k_coupling)
    assert state[2] == pytest.approx(q_load, rel=1e-6)
    assert state[0] == pytest.approx(q_motor, rel=1e-6)
    assert math.degrees(q_load / ARM_M) > 10.0  # far enough out for the ratio to matter
    assert abs(state[1]) < 1e-9 and abs(state[3]) < 1e-9


def test_motor_and_load_viscous_friction_add_at_steady_speed() -> None:
    """Under a constant force both bodies end at F / (fv_load + fv_motor), rigid or two-mass."""
    f, fv, fvm = 100.0, 30.0, 70.0
    for extra in ([], [Resonance(80.0, 0.2, 0.3)]):
        p = model_to_flat(5.0, [ViscousFriction(fv), MotorViscousFriction(fvm), *extra])
        state = np.zeros(5)
        trace = np.zeros((40000, 4))
        K.run_plant(state, np.full(40000, f), 0.0, 1e-4, p, trace)
        assert state[1] == pytest.approx(f / (fv + fvm), rel=1e-6)
        assert state[3] == pytest.approx(f / (fv + fvm), rel=1e-6)


def test_a_joint_drive_starts_relaxed_and_reads_the_joint_on_its_load_encoder() -> None:
    """ServoAxisSim at a non-zero start: the coupling relaxed (motor at the linkage's travel),
    the load encoder counting the joint angle (1024 per turn)."""
    cpm_load = 1024 / (2 * math.pi * ARM_M)
    cfg = ServoAxisConfig(
        motor=RotaryMotor(torque_constant_nm_a=0.1, back_emf_v_s_rad=0.1, resistance_ohm=0.6,
                          inductance_h=0.3e-3, rotor_inertia_kg_m2=4.9e-6, lead_m=LEAD_M,
                          bus_voltage_v=52.36, max_modulation=1.0, max_current_a=12.0,
                          continuous_current_a=5.0),
        load_mass_kg=2.46,
        effects=(Linkage(ARM_M, PIVOT_M), Resonance(225.0, 0.2, 0.1), ViscousFriction(100.0)),
        sensors=SensorConfig(counts_per_motor_rev=1024, load_encoder_counts_per_m=cpm_load))
    start_m = 0.006
    sim = ServoAxisSim(cfg, position_m=start_m)
    truth = sim.truth()
    link = Linkage(ARM_M, PIVOT_M)
    assert link.screw_travel_m(truth.load_position_m) == pytest.approx(start_m, abs=1e-12)
    act = sim.advance(1e-3, AxisCommand.torque(0.0))
    assert abs(sim.truth().motor_position_m - start_m) < 1e-9  # nothing moved
    fin_deg = math.degrees(truth.load_position_m / ARM_M)
    assert act.load_position_counts == round(fin_deg / 360 * 1024)
