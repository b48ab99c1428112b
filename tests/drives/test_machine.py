"""The gantry machine (drives.plant.machine, drives.machine_sim) against its Lagrangian.

Three drives (X1, X2 at the beam ends, Y the slider along the beam) on one coupled mechanics.
The drives run in cyclic torque mode (CiA 402-2 clause 16: the force demand goes straight to
the current loop) where the mechanics must see known forces, and in cyclic synchronous
position (clause 14, 0x607A with the velocity offset 0x60B1 as feed-forward, 0x60F4 following
error) for the closed-loop checks. Closed forms from the module docstring of
drives.plant.machine: the mass matrix M(q), the stiff-yaw inertia of the carriages, the yaw
mode of (M, K).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from drives.axis_sim import Actuals, AxisCommand, ServoAxisConfig
from drives.machine_sim import GantryParams, GantrySim
from drives.plant import machine as MK
from drives.plant.effects import CoulombFriction, Resonance, ViscousFriction
from drives.plant.motor import RotaryMotor
from drives.plant.sensors import SensorConfig

CYCLE_S = 1e-3
L_BEAM = 0.6
Y_CENTRE = 0.25  # Y axis position at the beam centre
Y_MOTOR = RotaryMotor(torque_constant_nm_a=0.45, back_emf_v_s_rad=0.45, resistance_ohm=3.0,
                      inductance_h=6e-3, rotor_inertia_kg_m2=0.12e-4, max_current_a=6.0,
                      continuous_current_a=2.0)


def x_axis(fc_n: float = 12.0, fv_n_s_m: float = 30.0, **kw: object) -> ServoAxisConfig:
    effects = tuple(e for e in (CoulombFriction(fc_n=fc_n), ViscousFriction(fv_n_s_m=fv_n_s_m))
                    if next(iter(e.params().values())) != 0.0)
    return ServoAxisConfig(load_mass_kg=22.5, effects=effects, **kw)  # type: ignore[arg-type]


def y_axis(fc_n: float = 4.0, fv_n_s_m: float = 10.0, **kw: object) -> ServoAxisConfig:
    effects = tuple(e for e in (CoulombFriction(fc_n=fc_n), ViscousFriction(fv_n_s_m=fv_n_s_m))
                    if next(iter(e.params().values())) != 0.0)
    return ServoAxisConfig(motor=Y_MOTOR, load_mass_kg=5.0, effects=effects, **kw)  # type: ignore[arg-type]


def gantry(damping: float = 7.0) -> GantryParams:
    return GantryParams(beam_length_m=L_BEAM, yaw_damping_n_m_s_rad=damping,
                        slider_centre_m=Y_CENTRE)


def run(sim: GantrySim, commands: list[AxisCommand], duration_s: float) -> np.ndarray:
    rows = []
    for _ in range(round(duration_s / CYCLE_S)):
        _, tr = sim.advance_traced(CYCLE_S, commands)
        rows.append(tr)
    return np.vstack(rows)


def test_equal_forces_centred_slider_no_skew_and_f_total_over_m_total() -> None:
    """Symmetric gantry, slider at the beam centre, equal cst forces: x1 = x2, no yaw, and the
    whole machine accelerates at (F1 + F2) / (M1 + M2 + m_b + m_s)."""
    sim = GantrySim(x_axis(0.0, 0.0), x_axis(0.0, 0.0), y_axis(), gantry(),
                    positions_m=(0.1, 0.1, Y_CENTRE))
    force = 100.0
    tr = run(sim, [AxisCommand.torque(force), AxisCommand.torque(force),
                   AxisCommand.disabled()], 0.15)
    pm = sim.params_flat
    m_total = pm[MK.G_M1] + pm[MK.G_M2] + pm[MK.G_MB] + pm[MK.G_MS]
    t, v1 = tr[:, MK.MT_T], tr[:, MK.MT_V1]
    sel = t > 0.02  # after the current-loop transient
    accel = np.polyfit(t[sel], v1[sel], 1)[0]
    assert abs(accel - 2 * force / m_total) < 0.005 * 2 * force / m_total
    assert np.max(np.abs(tr[:, MK.MT_X1] - tr[:, MK.MT_X2])) < 1e-12
    assert np.max(np.abs(tr[:, MK.MT_TH])) < 1e-12
    truth = sim.truth()
    assert truth.slider_position_m == Y_CENTRE  # held by its friction, nothing pushes it


def test_lagrangian_load_share_of_an_off_centre_slider() -> None:
    """Stiff yaw: the slider's mass is carried (l/2 - d)/l by X1 and (l/2 + d)/l by X2."""
    pm = GantrySim(x_axis(), x_axis(), y_axis(), gantry()).params_flat
    d = 0.3 * L_BEAM
    m_r = MK.rigid_inertia(pm, Y_CENTRE + d)
    carried = m_r @ np.ones(2)  # force per unit common acceleration, N/(m/s^2)
    ms, mb = pm[MK.G_MS], pm[MK.G_MB]
    assert math.isclose(carried[0], pm[MK.G_M1] + mb / 2 + ms * (L_BEAM / 2 - d) / L_BEAM)
    assert math.isclose(carried[1], pm[MK.G_M2] + mb / 2 + ms * (L_BEAM / 2 + d) / L_BEAM)
    # and M itself is the Jacobian form: diag + m_b a a^T + m_s J_s^T J_s
    th = 1e-3
    j_s = np.array([[0.5, 0.5, -d, -th], [0.0, 0.0, 0.0, 1.0]])
    a = np.array([0.5, 0.5, 0.0, 0.0])
    expect = (np.diag([pm[MK.G_M1], pm[MK.G_M2], pm[MK.G_JB], pm[MK.G_MRY]])
              + mb * np.outer(a, a) + ms * j_s.T @ j_s)
    np.testing.assert_allclose(MK.mass_matrix(pm, Y_CENTRE + d, th), expect, rtol=1e-14)


def test_off_centre_slider_skews_the_beam_as_the_lagrangian_predicts() -> None:
    """Slider 30 % of the beam towards X2, equal cst forces: X2 carries more, so it lags
    (x1 - x2 > 0, the beam yaws positive), at the accelerations M_r^-1 (F, F) of the stiff-yaw
    inertia; the mean follows the same inertia."""
    d = 0.3 * L_BEAM
    sim = GantrySim(x_axis(0.0, 0.0), x_axis(0.0, 0.0), y_axis(), gantry(),
                    positions_m=(0.1, 0.1, Y_CENTRE + d))
    force = 40.0  # ~1.2 m/s^2: 0.35 m/s after 0.3 s, well below the voltage-limited speed
    tr = run(sim, [AxisCommand.torque(force), AxisCommand.torque(force),
                   AxisCommand.disabled()], 0.3)
    a1, a2 = np.linalg.solve(MK.rigid_inertia(sim.params_flat, Y_CENTRE + d), [force, force])
    assert a1 > a2
    t = tr[:, MK.MT_T]
    sel = t > 0.1  # the yaw mode excited at the start has rung down (zeta ~ 0.07 at 28 Hz)
    skew = tr[:, MK.MT_X1] - tr[:, MK.MT_X2]
    fit_skew = np.polyfit(t[sel], skew[sel], 2)[0] * 2
    fit_mean = np.polyfit(t[sel], 0.5 * (tr[sel, MK.MT_V1] + tr[sel, MK.MT_V2]), 1)[0]
    assert abs(fit_skew - (a1 - a2)) < 0.03 * (a1 - a2)
    assert abs(fit_mean - 0.5 * (a1 + a2)) < 0.005 * 0.5 * (a1 + a2)
    assert sim.truth().yaw_rad > 0.0 and sim.truth().skew_m > 0.0


def test_unequal_friction_is_each_carriages_own() -> None:
    """X2 with more Coulomb friction than X1: equal forces skew the beam by the differential
    acceleration M_r^-1 (F - Fc1, F - Fc2) (slider centred)."""
    fc1, fc2 = 12.0, 30.0
    sim = GantrySim(x_axis(fc1, 0.0), x_axis(fc2, 0.0), y_axis(), gantry(),
                    positions_m=(0.1, 0.1, Y_CENTRE))
    force = 60.0
    tr = run(sim, [AxisCommand.torque(force), AxisCommand.torque(force),
                   AxisCommand.disabled()], 0.3)
    a1, a2 = np.linalg.solve(MK.rigid_inertia(sim.params_flat, Y_CENTRE),
                             [force - fc1, force - fc2])
    t = tr[:, MK.MT_T]
    sel = t > 0.1
    skew = tr[:, MK.MT_X1] - tr[:, MK.MT_X2]
    fit_skew = np.polyfit(t[sel], skew[sel], 2)[0] * 2
    assert abs(fit_skew - (a1 - a2)) < 0.03 * (a1 - a2)


def _ringing_hz(t: np.ndarray, s: np.ndarray) -> float:
    s = s - np.mean(s)
    idx = np.nonzero(np.signbit(s[1:]) != np.signbit(s[:-1]))[0]
    # linear interpolation of the zero crossings, half a period apart
    tz = t[idx] - s[idx] * (t[idx + 1] - t[idx]) / (s[idx + 1] - s[idx])
    return (len(tz) - 1) / (2.0 * (tz[-1] - tz[0]))


@pytest.mark.parametrize("offset", [0.0, 0.25 * L_BEAM])
def test_yaw_mode_rings_at_sqrt_k_over_j(offset: float) -> None:
    """Drives off, frictionless carriages, the beam released with a yaw twist: it rings at the
    yaw mode of (M, K); centred, omega^2 = k (1/J_c + 1/J_b), J_c = (M1 + M2)(l/2)^2."""
    y = Y_CENTRE + offset
    sim = GantrySim(x_axis(0.0, 0.0), x_axis(0.0, 0.0), y_axis(), gantry(damping=0.0),
                    positions_m=(0.1, 0.1, y))
    sim.reset((0.1, 0.1, y), yaw_rad=2e-4)
    pm = sim.params_flat

    def centre_of_mass_m() -> float:
        truth = sim.truth()
        m_c = pm[MK.G_M1] * truth.x1_m + pm[MK.G_M2] * truth.x2_m
        return (m_c + pm[MK.G_MB] * truth.beam_x_m + pm[MK.G_MS] * truth.slider_x_m) / (
            pm[MK.G_M1] + pm[MK.G_M2] + pm[MK.G_MB] + pm[MK.G_MS])

    com0 = centre_of_mass_m()
    off = AxisCommand.disabled()
    tr = run(sim, [off, off, off], 0.5)
    t = tr[:, MK.MT_T]
    twist = tr[:, MK.MT_TH] - (tr[:, MK.MT_X1] - tr[:, MK.MT_X2]) / L_BEAM
    f_meas = _ringing_hz(t, twist)
    f_model = MK.yaw_mode_hz(pm, y)
    assert abs(f_meas - f_model) < 0.01 * f_model
    if offset == 0.0:
        j_c = (pm[MK.G_M1] + pm[MK.G_M2]) * (L_BEAM / 2) ** 2
        w = math.sqrt(pm[MK.G_K] * (1 / j_c + 1 / pm[MK.G_JB]))
        assert math.isclose(f_model, w / (2 * math.pi), rel_tol=1e-9)
    else:
        assert f_model < MK.yaw_mode_hz(pm, Y_CENTRE)  # the slider adds m_s d^2 of yaw inertia
    # no external force in x: the machine's centre of mass stays where it was
    assert abs(centre_of_mass_m() - com0) < 1e-12


def test_y_axis_sees_its_own_mass_and_friction() -> None:
    """Y pushes the slider along the beam: a = (F - Fc) / (m_s + J n^2 of the Y motor), and
    below its breakaway force it does not move; the X carriages feel nothing (no yaw)."""
    sim = GantrySim(x_axis(0.0, 0.0), x_axis(0.0, 0.0), y_axis(4.0, 0.0), gantry(),
                    positions_m=(0.1, 0.1, 0.05))
    off = AxisCommand.disabled()
    tr = run(sim, [off, off, AxisCommand.torque(3.5)], 0.05)
    assert np.all(tr[:, MK.MT_VY] == 0.0)  # stiction holds 3.5 N < 4 N
    force = 40.0
    tr = run(sim, [off, off, AxisCommand.torque(force)], 0.1)
    t, vy = tr[:, MK.MT_T], tr[:, MK.MT_VY]
    sel = t > t[0] + 0.02
    accel = np.polyfit(t[sel], vy[sel], 1)[0]
    m_y = sim.gantry.slider_mass_kg + Y_MOTOR.reflected_mass_kg
    assert abs(accel - (force - 4.0) / m_y) < 0.005 * (force - 4.0) / m_y
    truth = sim.truth()
    assert truth.x1_m == truth.x2_m == 0.1 and truth.yaw_rad == 0.0


def test_closed_loop_force_split_follows_the_load_share() -> None:
    """X1 and X2 in csp on the same ramp, slider 30 % towards X2: while accelerating, X2's
    drive pushes harder by m_s a (l/2 + d)/l - m_s a (l/2 - d)/l = 2 m_s a d / l."""
    d = 0.3 * L_BEAM
    sim = GantrySim(x_axis(), x_axis(), y_axis(), gantry(), positions_m=(0.1, 0.1, Y_CENTRE + d))
    accel = 4.0
    f_diff = []
    q, v = 0.1, 0.0
    for k in range(150):
        if k >= 20:
            v += accel * CYCLE_S
            q += v * CYCLE_S
        cmd = AxisCommand.position(q, v)
        acts = sim.advance(CYCLE_S, [cmd, cmd, AxisCommand.position(Y_CENTRE + d)])
        if k >= 70:  # the loops have settled on the ramp
            f_diff.append(acts[1].force_n - acts[0].force_n)
    expect = 2 * sim.gantry.slider_mass_kg * accel * d / L_BEAM
    assert abs(np.mean(f_diff) - expect) < 0.1 * expect


def _ruckig_rows(targets: list[float], starts: list[float]) -> np.ndarray:
    otg = Ruckig(len(targets), CYCLE_S)
    inp, out = InputParameter(len(targets)), OutputParameter(len(targets))
    inp.current_position = starts
    inp.current_velocity = [0.0] * len(targets)
    inp.current_acceleration = [0.0] * len(targets)
    inp.target_position = targets
    # below the voltage-limited speeds (X ~0.49 m/s, Y ~0.65 m/s)
    inp.max_velocity = [0.3, 0.4][: len(targets)]
    inp.max_acceleration = [5.0, 8.0][: len(targets)]
    inp.max_jerk = [200.0, 400.0][: len(targets)]
    rows = []
    while otg.update(inp, out) == Result.Working:
        rows.append(list(out.new_position) + list(out.new_velocity))
        out.pass_to_input(inp)
    rows.append(list(out.new_position) + list(out.new_velocity))
    return np.array(rows)


def test_three_csp_axes_follow_a_ruckig_move_within_a_small_following_error() -> None:
    """CiA 402 csp on all three drives (0x607A every cycle, 0x60B1 velocity feed-forward),
    X1 = X2 on one ruckig profile and Y on another: every 0x60F4 stays below 0.1 mm and the
    beam skew well inside the gantry's max_skew_m (0.5 mm), the slider's reaction and the
    unequal X friction notwithstanding."""
    sim = GantrySim(x_axis(12.0, 30.0), x_axis(13.5, 28.0), y_axis(), gantry(),
                    positions_m=(0.1, 0.1, 0.05))
    rows = _ruckig_rows([0.5, 0.45], [0.1, 0.05])
    rows = np.vstack([rows, np.repeat(rows[-1:], 200, axis=0)])
    fe = np.zeros((len(rows), 3))
    skew = np.zeros(len(rows))
    for k, (qx, qy, vx, vy) in enumerate(rows):
        cx = AxisCommand.position(qx, vx)
        acts = sim.advance(CYCLE_S, [cx, cx, AxisCommand.position(qy, vy)])
        fe[k] = [a.following_error_m for a in acts]
        skew[k] = sim.truth().skew_m
    assert np.max(np.abs(fe)) < 0.1e-3
    assert np.max(np.abs(skew)) < 0.02e-3
    final = sim.truth()
    assert abs(final.x1_m - 0.5) < 5e-6 and abs(final.x2_m - 0.5) < 5e-6
    assert abs(final.slider_position_m - 0.45) < 5e-6


def _noisy_run() -> tuple[list[Actuals], object]:
    sensors = SensorConfig(position_noise_m=0.2e-6, current_noise_a=0.005, seed=7)
    sim = GantrySim(x_axis(sensors=sensors), x_axis(13.5, 28.0, sensors=sensors),
                    y_axis(sensors=SensorConfig(position_noise_m=0.2e-6, seed=8)), gantry(),
                    positions_m=(0.1, 0.1, 0.05))
    acts: list[Actuals] = []
    for k in range(300):
        q = 0.1 + 0.1 * min(k / 200, 1.0)
        acts = sim.advance(CYCLE_S, [AxisCommand.position(q), AxisCommand.position(q),
                                     AxisCommand.torque(20.0 if k < 100 else -20.0)])
    return acts, sim.truth()


def test_same_inputs_give_identical_outputs() -> None:
    """Fixed-step and seeded: two runs agree bit for bit (actuals and the physical state)."""
    assert _noisy_run() == _noisy_run()


def test_member_interface_for_the_cia402_nodes() -> None:
    """Each member is a drive: its settings act in the machine, advance only via the machine."""
    sim = GantrySim(x_axis(), x_axis(), y_axis(), gantry(), positions_m=(0.2, 0.2, 0.3))
    assert tuple(sim.member_configs) == tuple(m.config for m in sim.members)
    x1 = sim.members[0]
    assert x1.truth().motor_position_m == 0.2 and sim.members[2].truth().motor_position_m == 0.3
    x1.set_current_limit_a(0.5)
    acts = sim.advance(CYCLE_S, [AxisCommand.torque(1000.0), AxisCommand.disabled(),
                                 AxisCommand.disabled()])
    assert acts[0].internal_limit_active and not acts[1].internal_limit_active
    assert math.isclose(acts[0].time_s, CYCLE_S) and x1.time_s == sim.time_s
    with pytest.raises(RuntimeError, match="X1"):
        x1.advance(CYCLE_S, AxisCommand.disabled())
    sim.members[2].reset(0.4)  # a member reset moves its axis of the machine
    sim.members[1].reset(0.2 - 1e-4)
    truth = sim.truth()
    assert truth.slider_position_m == 0.4 and truth.x2_m == 0.2 - 1e-4
    assert truth.yaw_twist_rad == 0.0
    with pytest.raises(ValueError, match="3 commands"):
        sim.advance(CYCLE_S, [AxisCommand.disabled()])


def test_configuration_errors_name_the_member() -> None:
    with pytest.raises(ValueError, match="member X2: effect 'resonance'"):
        GantrySim(x_axis(), ServoAxisConfig(effects=(Resonance(),)), y_axis(), gantry())
    from drives.axis_sim import LoopConfig

    slow = ServoAxisConfig(motor=Y_MOTOR, loops=LoopConfig(current_rate_hz=8_000.0,
                                                      velocity_rate_hz=4_000.0))
    with pytest.raises(ValueError, match="one plant step"):
        GantrySim(x_axis(), x_axis(), slow, gantry())


def test_gantry_params_from_the_machine_file() -> None:
    """[gantry] of master/machines/default_gantry.toml, names as there; without a
    slider_centre_m key the beam centre is the middle of the slider axis's travel."""
    from master.config import default_config

    mc = default_config()
    p = GantryParams.from_machine_config(mc)
    g = mc.gantry
    assert g is not None
    assert (p.beam_length_m, p.m1_kg, p.m2_kg, p.beam_mass_kg, p.slider_mass_kg) == (
        g.beam_length_m, g.m1_kg, g.m2_kg, g.beam_mass_kg, g.slider_mass_kg)
    assert (p.yaw_stiffness_n_m_rad, p.yaw_damping_n_m_s_rad) == (
        g.yaw_stiffness_n_m_rad, g.yaw_damping_n_m_s_rad)
    limits = mc.axis(g.slider_axis).limits
    assert p.slider_centre_m == 0.5 * (limits.position_min_m + limits.position_max_m)
    assert math.isclose(p.beam_inertia_kg_m2, g.beam_mass_kg * g.beam_length_m**2 / 12)
