"""Set-point generation: ruckig's jerk-limited synchronised moves and the minimum-jerk polynomial."""

from __future__ import annotations

import math

import numpy as np
import pytest

from master.trajectory import (
    MIN_JERK_PEAK_ACCELERATION,
    MinimumJerkMove,
    MultiAxisMove,
    OnlineTrajectory,
    Setpoint,
)

CYCLE_S = 0.001
V_MAX = np.array([0.5, 0.5, 0.8])
A_MAX = np.array([5.0, 5.0, 8.0])
J_MAX = np.array([200.0, 200.0, 400.0])
TOL = 1e-9


def _gantry_move() -> MultiAxisMove:
    return MultiAxisMove([0.0, 0.0, 0.05], [0.30, 0.30, -0.10], V_MAX, A_MAX, J_MAX, CYCLE_S)


def test_ruckig_move_respects_velocity_acceleration_and_jerk_limits_when_sampled() -> None:
    move = _gantry_move()
    t, pos, vel, acc = move.sampled()
    assert np.all(np.abs(vel) <= V_MAX + TOL)
    assert np.all(np.abs(acc) <= A_MAX + TOL)
    # jerk from the sampled acceleration (a difference quotient cannot exceed the bound)
    assert np.all(np.abs(np.diff(acc, axis=0)) / CYCLE_S <= J_MAX + 1e-6)
    jerk = np.array([move.jerk(tk) for tk in t])
    assert np.all(np.abs(jerk) <= J_MAX + TOL)
    # the limits are actually used: the longest axis reaches its velocity limit
    assert np.max(np.abs(vel[:, 0])) == pytest.approx(V_MAX[0], rel=1e-6)


def test_ruckig_move_ends_exactly_at_target_at_rest_on_a_cycle() -> None:
    move = _gantry_move()
    assert move.duration_s / CYCLE_S == pytest.approx(move.n_cycles, abs=1e-9)
    t, pos, vel, acc = move.sampled()
    np.testing.assert_allclose(pos[-1], [0.30, 0.30, -0.10], atol=1e-12)
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(acc[-1], 0.0, atol=1e-9)
    after = move.sample(move.duration_s + 0.5)
    np.testing.assert_array_equal(after[0], [0.30, 0.30, -0.10])
    np.testing.assert_array_equal(after[1], 0.0)


def test_ruckig_time_synchronisation_all_axes_finish_together() -> None:
    """Synchronization.Time: the shorter axes are stretched to the slowest one's duration."""
    move = _gantry_move()
    assert move.independent_durations_s.min() < move.duration_s - 0.05  # the Y move alone is shorter
    t, pos, vel, acc = move.sampled()
    moving = np.abs(vel) > 1e-9
    last_moving = np.array([t[np.flatnonzero(moving[:, k])[-1]] for k in range(3)])
    first_moving = np.array([t[np.flatnonzero(moving[:, k])[0]] for k in range(3)])
    assert np.ptp(last_moving) <= CYCLE_S
    assert np.ptp(first_moving) <= CYCLE_S
    assert last_moving.min() >= move.duration_s - 2 * CYCLE_S


def test_ruckig_sampled_jerk_agrees_with_acceleration_slope() -> None:
    move = MultiAxisMove(0.0, 0.2, 0.5, 5.0, 100.0, CYCLE_S)
    for t in np.linspace(0.0005, move.duration_s - 0.0005, 37):
        a0 = move.sample(t - 1e-6)[2][0]
        a1 = move.sample(t + 1e-6)[2][0]
        slope = (a1 - a0) / 2e-6
        if abs(slope) > 1.0:  # away from phase switches the slope equals the jerk
            assert move.jerk(t)[0] == pytest.approx(slope, rel=1e-3)


def test_ruckig_setpoints_carry_units_and_match_sample() -> None:
    move = _gantry_move()
    sps = move.setpoints(0.1)
    assert all(isinstance(sp, Setpoint) for sp in sps)
    pos, vel, acc = move.sample(0.1)
    assert [sp.position_m for sp in sps] == pytest.approx(pos.tolist())
    assert [sp.velocity_m_s for sp in sps] == pytest.approx(vel.tolist())
    assert [sp.acceleration_m_s2 for sp in sps] == pytest.approx(acc.tolist())


def test_ruckig_invalid_limit_names_the_axis() -> None:
    with pytest.raises(ValueError, match=r"a_max\[1\]"):
        MultiAxisMove([0, 0], [1, 1], 1.0, [1.0, 0.0], 10.0, CYCLE_S)


def test_online_trajectory_reaches_a_changed_target_without_jumps() -> None:
    otg = OnlineTrajectory([0.0, 0.0], 0.5, 5.0, 200.0, CYCLE_S)
    otg.set_target([0.2, 0.1])
    prev_vel = np.zeros(2)
    for k in range(2000):
        if k == 100:
            otg.set_target([-0.05, 0.15])
        pos, vel, acc = otg.step()
        assert np.all(np.abs(vel - prev_vel) <= 5.0 * CYCLE_S + 1e-9)
        prev_vel = vel
        if otg.finished:
            break
    assert otg.finished
    np.testing.assert_allclose(pos, [-0.05, 0.15], atol=1e-9)


def test_min_jerk_closed_form_peaks() -> None:
    """Peak v = 1.875 D/T at s = 1/2, peak a = 10/sqrt(3) D/T^2 at s = 1/2 - sqrt(3)/6."""
    D, T = 0.25, 0.8
    move = MinimumJerkMove(0.1, 0.1 + D, T)
    _, v_mid, a_mid = move.sample(T / 2)
    assert v_mid[0] == pytest.approx(1.875 * D / T, rel=1e-12)
    assert a_mid[0] == pytest.approx(0.0, abs=1e-12)
    s_star = 0.5 - math.sqrt(3) / 6
    _, _, a_peak = move.sample(s_star * T)
    assert a_peak[0] == pytest.approx(5.7735 * D / T**2, rel=1e-4)
    assert a_peak[0] == pytest.approx(MIN_JERK_PEAK_ACCELERATION * D / T**2, rel=1e-12)
    t = np.linspace(0.0, T, 4001)
    v = np.array([move.sample(tk)[1][0] for tk in t])
    a = np.array([move.sample(tk)[2][0] for tk in t])
    assert v.max() == pytest.approx(move.peak_velocity[0], rel=1e-6)
    assert np.abs(a).max() == pytest.approx(move.peak_acceleration[0], rel=1e-5)
    assert move.jerk(0.0)[0] == pytest.approx(60 * D / T**3)


def test_min_jerk_rest_to_rest_boundary_conditions() -> None:
    move = MinimumJerkMove([0.0, 1.0], [0.3, 0.4], 0.5)
    for t in (0.0, 0.5):
        _, vel, acc = move.sample(t)
        np.testing.assert_array_equal(vel, 0.0)
        np.testing.assert_array_equal(acc, 0.0)
    np.testing.assert_allclose(move.sample(0.5)[0], [0.3, 0.4])
    np.testing.assert_allclose(move.sample(0.0)[0], [0.0, 1.0])
    # velocity is the derivative of position
    h = 1e-6
    p0, p1 = move.sample(0.2 - h)[0], move.sample(0.2 + h)[0]
    np.testing.assert_allclose((p1 - p0) / (2 * h), move.sample(0.2)[1], rtol=1e-6)


@pytest.mark.parametrize(("distance", "binding"), [(0.02, "acceleration"), (0.5, "velocity")])
def test_min_jerk_duration_from_limits_hits_the_binding_limit(distance: float, binding: str) -> None:
    v_max, a_max = 0.5, 5.0
    move = MinimumJerkMove.from_limits(0.0, distance, v_max, a_max)
    assert move.peak_velocity[0] <= v_max * (1 + 1e-12)
    assert move.peak_acceleration[0] <= a_max * (1 + 1e-12)
    if binding == "velocity":
        assert move.peak_velocity[0] == pytest.approx(v_max)
    else:
        assert move.peak_acceleration[0] == pytest.approx(a_max)


def test_min_jerk_duration_rounded_to_cycles_and_jerk_limit() -> None:
    T = MinimumJerkMove.duration_for_limits(0.1, 0.5, 5.0, j_max=50.0, cycle_s=CYCLE_S)
    assert T / CYCLE_S == pytest.approx(round(T / CYCLE_S), abs=1e-9)
    assert 60 * 0.1 / T**3 <= 50.0


@pytest.mark.parametrize("start,target", [([0.0, 0.0, 0.05], [0.30, 0.30, -0.10]),
                                          ([0.1, 0.2, 0.0], [0.1, -0.05, 0.0])])
def test_the_setpoints_are_the_sample_and_the_jerk(start: list[float], target: list[float]) -> None:
    """MultiAxisMove.setpoints (the master's every cycle, from ruckig's lists and a bisection of
    the phase tables) against sample() and jerk() (numpy, searchsorted), exactly: at every
    cycle, on the phase boundaries themselves, before the start and after the end."""
    move = MultiAxisMove(start, target, V_MAX, A_MAX, J_MAX, CYCLE_S)
    times = list(move.times()) + [-0.001, move.duration_s + 0.5]
    times += [float(e) for ends, _ in move._jerk_tables for e in ends]
    for t in times:
        pos, vel, acc = move.sample(t)
        jerk = move.jerk(t)
        want = [Setpoint(float(p), float(v), float(a), float(j))
                for p, v, a, j in zip(pos, vel, acc, jerk, strict=True)]
        got = move.setpoints(t)
        assert got == want, t
        assert all(type(x) is float for sp in got for x in (sp.position_m, sp.velocity_m_s,
                                                               sp.acceleration_m_s2, sp.jerk_m_s3))
