"""The cascade of one drive in the modes the CiA 402 device hands it (ServoAxisSim).

Clauses: CiA 402-2 14 (csp: 0x607A demand, 0x60B1 velocity offset as feed-forward, 0x60F4
following error), 15 (csv), 16 (cst), 10.3 quick stop with 0x6085, statusword bit 11
internal limit active, 0x60FD digital inputs, 0x60B8-0x60BA touch probe on the index pulse.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from drives.axis_sim import (
    AxisCommand,
    LoopConfig,
    LoopMode,
    ServoAxisConfig,
    ServoAxisSim,
)
from drives.cia402.modes import loop_setpoints
from drives.plant.effects import CoulombFriction, ViscousFriction
from drives.plant.motor import LinearMotor, RotaryMotor, backlash_between, i2t_limit_a2s
from drives.plant.sensors import SensorConfig
from fieldbus.cia402.modes import ModesOfOperation

CYCLE_S = 1e-3


def ruckig_move(target_m: float, v_max: float = 0.2, a_max: float = 2.0,
                j_max: float = 50.0) -> list[tuple[float, float, float]]:
    """(position, velocity, acceleration) per 1 ms cycle of a jerk-limited move from 0."""
    otg = Ruckig(1, CYCLE_S)
    inp, out = InputParameter(1), OutputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [target_m], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max], [a_max], [j_max]
    samples = []
    while True:
        res = otg.update(inp, out)
        samples.append((out.new_position[0], out.new_velocity[0], out.new_acceleration[0]))
        out.pass_to_input(inp)
        if res != Result.Working:
            return samples


def run_csp(sim: ServoAxisSim, move: list[tuple[float, float, float]], *, use_vff: bool = True,
            settle_cycles: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Feed the move (demand, velocity offset 0x60B1) cycle by cycle; (velocity, FE) arrays."""
    vel, fe = [], []
    cmd = AxisCommand.position(0.0)
    for q, v, _ in move + [move[-1]] * settle_cycles:
        cmd.position_m = q
        cmd.velocity_m_s = v if use_vff else 0.0
        a = sim.advance(CYCLE_S, cmd)
        vel.append(v)
        fe.append(a.following_error_m)
    return np.array(vel), np.array(fe)


def test_csp_follows_jerk_limited_move_with_small_following_error() -> None:
    """Clause 14: with 0x60B1 velocity feed-forward the following error 0x60F4 stays tiny."""
    sim = ServoAxisSim()
    move = ruckig_move(0.1)
    vel, fe = run_csp(sim, move)
    assert np.max(np.abs(fe)) < 20e-6
    assert abs(sim.truth().load_position_m - 0.1) < 2e-6  # settles on target (counts 0.2 um)


def test_velocity_feed_forward_reduces_following_error() -> None:
    """Clause 14: without feed-forward a P position loop lags by v / kp at constant speed."""
    move = ruckig_move(0.1)
    sim_p = ServoAxisSim()
    vel, fe_p = run_csp(sim_p, move, use_vff=False)
    cruise = np.abs(vel - 0.2) < 1e-9
    assert cruise.sum() > 100
    lag = 0.2 / sim_p.gains.position_kp_1_s
    assert abs(np.median(fe_p[cruise]) - lag) < 0.05 * lag

    sim_ff = ServoAxisSim()
    _, fe_ff = run_csp(sim_ff, move, use_vff=True)
    assert np.max(np.abs(fe_ff)) < 0.05 * np.max(np.abs(fe_p))


def test_ramp_to_stop_stops_within_v2_over_2a_and_holds() -> None:
    """Quick stop (clause 10.3, 0x6085): the velocity ramps down; stop distance v^2 / (2 a)."""
    sim = ServoAxisSim()
    v0, decel = 0.2, 2.0
    for _ in range(300):
        sim.advance(CYCLE_S, AxisCommand.velocity(v0))
    q_start = sim.truth().load_position_m
    stopped_at = None
    for j in range(400):
        a = sim.advance(CYCLE_S, AxisCommand.ramp_to_stop(decel))
        if a.stopped and stopped_at is None:
            stopped_at = j
            q_stop = sim.truth().load_position_m
    assert stopped_at is not None
    assert abs(stopped_at * CYCLE_S - v0 / decel) < 0.005
    distance = q_stop - q_start
    assert v0**2 / (2 * decel) - 1e-3 < distance < v0**2 / (2 * decel) + 1e-3
    # held after the stop, no creep
    assert abs(sim.truth().load_position_m - q_stop) < 5e-6
    assert abs(sim.truth().load_velocity_m_s) < 1e-3


def test_disabled_axis_coasts_on_friction_alone() -> None:
    """Power stage off: no current; M v' = -Fc - Fv v gives the coasting distance."""
    fc, fv, v0 = 20.0, 100.0, 0.2
    cfg = ServoAxisConfig(effects=(CoulombFriction(fc_n=fc), ViscousFriction(fv_n_s_m=fv)))
    sim = ServoAxisSim(cfg)
    for _ in range(300):
        sim.advance(CYCLE_S, AxisCommand.velocity(v0))
    v_start = sim.truth().load_velocity_m_s
    q_start = sim.truth().load_position_m
    for _ in range(400):
        a = sim.advance(CYCLE_S, AxisCommand.disabled())
        assert a.current_a == 0.0 and a.force_n == 0.0
    m = cfg.moving_mass_kg
    expected = (m / fv) * (v_start - fc / fv * math.log(1 + fv * v_start / fc))
    assert sim.truth().load_velocity_m_s == 0.0
    assert abs((sim.truth().load_position_m - q_start) / expected - 1) < 0.01


def test_current_limit_sets_internal_limit_active() -> None:
    """Statusword bit 11: a torque demand beyond 0x6073 is clamped and flagged."""
    motor = RotaryMotor()
    cfg = ServoAxisConfig(motor=motor, effects=(CoulombFriction(fc_n=1e6),))  # held
    sim = ServoAxisSim(cfg)
    a = sim.advance(CYCLE_S, AxisCommand.torque(0.5 * motor.max_current_a * motor.force_constant_n_a))
    assert not a.internal_limit_active
    for _ in range(20):
        a = sim.advance(CYCLE_S, AxisCommand.torque(2.0 * motor.max_current_a * motor.force_constant_n_a))
    assert a.internal_limit_active
    assert abs(a.current_a - motor.max_current_a) < 1e-3 * motor.max_current_a
    assert math.isclose(a.force_demand_n, motor.max_current_a * motor.force_constant_n_a)


def test_csp_step_saturates_current_and_flags_limit() -> None:
    """A 20 mm position step asks more force than the current limit allows."""
    sim = ServoAxisSim()
    flags = [sim.advance(CYCLE_S, AxisCommand.position(0.02)).internal_limit_active
             for _ in range(300)]
    assert flags[0] and not flags[-1]
    assert abs(sim.truth().load_position_m - 0.02) < 5e-6


def test_i2t_accumulates_above_continuous_current() -> None:
    """I2t grows as (I^2 - I_cont^2) t; the ratio reaches 1 after the motor's i2t_time_s."""
    motor = RotaryMotor()
    sim = ServoAxisSim(ServoAxisConfig(motor=motor, effects=(CoulombFriction(fc_n=1e6),)))
    for _ in range(500):
        a = sim.advance(CYCLE_S, AxisCommand.torque(1e5))
    expected = (motor.max_current_a**2 - motor.continuous_current_a**2) * 0.5
    assert abs(a.i2t_a2s / expected - 1) < 0.01
    assert abs(a.i2t_ratio - expected / i2t_limit_a2s(motor)) < 0.01
    for _ in range(50):
        a = sim.advance(CYCLE_S, AxisCommand.torque(0.0))
    assert a.i2t_a2s < expected  # cools down below the continuous current


def test_csv_tracks_velocity_demand_plus_offset() -> None:
    """Clause 15: the velocity demand is 0x60FF + 0x60B1; 0x606C settles on it."""
    sim = ServoAxisSim()
    cmd = AxisCommand.velocity(0.05)
    cmd.velocity_offset_m_s = 0.01
    for _ in range(300):
        a = sim.advance(CYCLE_S, cmd)
    assert abs(a.velocity_m_s - 0.06) < 2e-3
    assert abs(sim.truth().motor_velocity_m_s - 0.06) < 1e-4


def test_command_from_cia402_setpoints() -> None:
    """modes.loop_setpoints (clauses 14-16) maps onto the cascade's modes."""
    csp = AxisCommand.from_setpoints(loop_setpoints(ModesOfOperation.CYCLIC_SYNC_POSITION,
                                                    target_position_m=0.1,
                                                    velocity_offset_m_s=0.2, force_offset_n=5.0))
    assert (csp.mode, csp.position_m, csp.velocity_m_s, csp.force_n) == (LoopMode.POSITION, 0.1, 0.2, 5.0)
    csv = AxisCommand.from_setpoints(loop_setpoints(ModesOfOperation.CYCLIC_SYNC_VELOCITY,
                                                    target_velocity_m_s=0.3))
    assert (csv.mode, csv.velocity_m_s) == (LoopMode.VELOCITY, 0.3)
    cst = AxisCommand.from_setpoints(loop_setpoints(ModesOfOperation.CYCLIC_SYNC_TORQUE,
                                                    target_force_n=7.0, force_offset_n=1.0))
    assert (cst.mode, cst.force_n) == (LoopMode.TORQUE, 8.0)


def test_index_pulse_latched_once_per_motor_revolution_at_exact_position() -> None:
    """Touch probe on the index (0x60B8/0x60BA): the mark's exact position, once per rev."""
    motor = RotaryMotor()  # 10 mm per revolution
    sensors = SensorConfig(index_offset_m=0.0025)
    sim = ServoAxisSim(ServoAxisConfig(motor=motor, sensors=sensors))
    latched = []
    for _ in range(700):  # 0.05 m/s for ~0.7 s: crosses 2.5, 12.5, 22.5, 32.5 mm
        a = sim.advance(CYCLE_S, AxisCommand.velocity(0.05))
        if a.index_position_m is not None:
            assert a.index_time_s is not None and a.time_s - CYCLE_S <= a.index_time_s <= a.time_s
            latched.append((a.index_position_m, a.index_counts))
    expected = [0.0025 + 0.01 * n for n in range(4) if 0.0025 + 0.01 * n < sim.truth().motor_position_m]
    assert len(latched) == len(expected) >= 3
    for (pos, counts), mark in zip(latched, expected, strict=True):
        assert abs(pos - mark) < 1e-12
        assert counts == round(mark * 50_000 / 0.01)


def test_limit_and_home_switches_in_digital_inputs() -> None:
    """0x60FD: bit 0 negative limit, bit 1 positive limit, bit 2 home switch; home edge."""
    sensors = SensorConfig(negative_limit_m=-0.05, positive_limit_m=0.05,
                           home_switch_low_m=-1.0, home_switch_high_m=0.0)
    cfg = ServoAxisConfig(sensors=sensors)
    sim = ServoAxisSim(cfg, position_m=0.06)
    a = sim.advance(CYCLE_S, AxisCommand.disabled())
    assert a.positive_limit and not a.negative_limit and not a.home_switch and a.digital_inputs == 2
    sim.reset(-0.06)
    a = sim.advance(CYCLE_S, AxisCommand.disabled())
    assert a.negative_limit and a.home_switch and a.digital_inputs == 5
    sim.reset(-0.01)
    edges = []
    for _ in range(400):
        a = sim.advance(CYCLE_S, AxisCommand.velocity(0.05))
        if a.home_edge_position_m is not None:
            edges.append((a.home_edge_position_m, a.home_edge_rising))
    assert len(edges) == 1
    pos, rising = edges[0]
    assert not rising and 0.0 < pos < 0.0 + 0.05 * 2 * sim.plant_step_s


def test_measurement_noise_is_seeded_per_drive() -> None:
    """Same seed, same trace; another seed, another trace; drives do not share a stream."""
    def trace(seed: int, other: ServoAxisSim | None = None) -> list[int]:
        cfg = ServoAxisConfig(sensors=SensorConfig(position_noise_m=0.5e-6, current_noise_a=0.01,
                                              seed=seed))
        sim = ServoAxisSim(cfg)
        counts = []
        for _ in range(50):
            if other is not None:
                other.advance(CYCLE_S, AxisCommand.position(0.0))
            counts.append(sim.advance(CYCLE_S, AxisCommand.position(0.0)).position_counts)
        return counts

    noisy_neighbour = ServoAxisSim(ServoAxisConfig(sensors=SensorConfig(position_noise_m=1e-6, seed=9)))
    assert trace(1) == trace(1, noisy_neighbour)
    assert trace(1) != trace(2)
    assert len(set(trace(1))) > 1  # the noise shows as count flicker


def test_configurable_rates_and_invalid_rates() -> None:
    """Position 2 kHz -> velocity 8 kHz -> current 16 kHz, two plant steps per current period."""
    loops = LoopConfig(position_rate_hz=2_000.0, velocity_rate_hz=8_000.0,
                       plant_steps_per_current=2, velocity_bandwidth_hz=150.0,
                       position_bandwidth_hz=30.0)
    sim = ServoAxisSim(ServoAxisConfig(loops=loops))
    assert math.isclose(sim.plant_step_s, 1 / 32_000)
    _, fe = run_csp(sim, ruckig_move(0.05))
    assert np.max(np.abs(fe)) < 20e-6
    with pytest.raises(ValueError, match="velocity_rate_hz"):
        ServoAxisSim(ServoAxisConfig(loops=LoopConfig(velocity_rate_hz=3_000.0)))
    with pytest.raises(ValueError, match="cycle_s"):
        sim.advance(1.1e-5, AxisCommand.disabled())


def test_linear_motor_axis_follows_csp_move() -> None:
    """The book's linear motor (K_f = 50 N/A) on a 1 um scale follows the same move."""
    cfg = ServoAxisConfig(motor=LinearMotor(), load_mass_kg=12.0,
                     sensors=SensorConfig(linear_scale_counts_per_m=1e6))
    sim = ServoAxisSim(cfg)
    _, fe = run_csp(sim, ruckig_move(0.1))
    assert np.max(np.abs(fe)) < 30e-6
    assert abs(sim.truth().motor_position_m - 0.1) < 2e-6


def test_position_loop_on_load_encoder_puts_the_load_on_target() -> None:
    """Dual loop: closed on the motor encoder the motor is on target and the load anywhere in
    the backlash; closed on the load scale the load is on target."""
    motor = RotaryMotor()
    gap = 50e-6
    effects = (backlash_between(motor.reflected_mass_kg, 15.0, gap, 5e6),
               CoulombFriction(fc_n=10.0), ViscousFriction(fv_n_s_m=50.0))
    sensors = SensorConfig(load_encoder_counts_per_m=5e6)
    for feedback in ("motor", "load"):
        cfg = ServoAxisConfig(motor=motor, effects=effects, sensors=sensors,
                         loops=LoopConfig(position_feedback=feedback, position_bandwidth_hz=5.0))
        sim = ServoAxisSim(cfg)
        run_csp(sim, ruckig_move(0.01, v_max=0.05), settle_cycles=600)
        truth = sim.truth()
        if feedback == "motor":
            assert abs(truth.motor_position_m - 0.01) < 1e-6
            assert abs(truth.load_position_m - 0.01) < gap / 2 + 1e-6
        else:
            assert abs(truth.load_position_m - 0.01) < 1e-6


def test_runtime_current_limit_and_bumpless_enable() -> None:
    """0x6073 written at run time lowers the clamp; enabling csp at the actual position does
    not kick the axis (the interpolator starts from the first demand, integrators at zero)."""
    sim = ServoAxisSim(ServoAxisConfig(effects=(CoulombFriction(fc_n=1e6),)))
    sim.set_current_limit_a(2.0)
    for _ in range(10):
        a = sim.advance(CYCLE_S, AxisCommand.torque(1e4))
    assert a.internal_limit_active and abs(a.current_a - 2.0) < 1e-3

    free = ServoAxisSim(position_m=0.0123)
    hold = AxisCommand.position(free.advance(CYCLE_S, AxisCommand.disabled()).position_m)
    peak = 0.0
    for _ in range(100):
        a = free.advance(CYCLE_S, hold)
        peak = max(peak, abs(a.current_a))
    assert peak < 0.1 and abs(free.truth().load_position_m - 0.0123) < 1e-6
