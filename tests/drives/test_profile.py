"""Profile position (CiA 402-2 clause 11) and profile velocity (clause 13); set-point paths (14-16)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drives.cia402.modes import loop_setpoints
from drives.cia402.profile import (
    FollowingErrorMonitor,
    ProfilePosition,
    ProfileVelocity,
    plan_trapezoid,
)
from fieldbus.cia402.modes import ModesOfOperation

NEW_SETPOINT, CHANGE_IMMEDIATELY, RELATIVE, HALT = 1 << 4, 1 << 5, 1 << 6, 1 << 8
ENABLED = 0x0F
DT = 1e-3


def pp(**kw: float) -> ProfilePosition:
    params = dict(profile_velocity=0.2, profile_acceleration=2.0, profile_deceleration=1.0,
                  position_window=1e-6, position_window_time_s=0.0)
    params.update(kw)
    return ProfilePosition(**params)  # type: ignore[arg-type]


def run(gen: ProfilePosition, steps: int, cw: int, target: float) -> list:
    out = []
    for _ in range(steps):
        gen.update(cw, target)
        out.append(gen.step(DT, gen.demand.position))
    return out


# --- the trapezoid -------------------------------------------------------------------------


def test_trapezoid_reaches_the_target_at_the_closed_form_time() -> None:
    """0x6081 v, 0x6083 a, 0x6084 d: T = D/v + v/(2a) + v/(2d) when the cruise phase exists."""
    d_m, v, a, dec = 0.1, 0.2, 2.0, 1.0
    t_closed = d_m / v + v / (2 * a) + v / (2 * dec)
    plan = plan_trapezoid(0.0, 0.0, d_m, max_velocity=v, acceleration=a, deceleration=dec)
    assert plan.duration_s == pytest.approx(t_closed, rel=1e-12)
    assert plan.sample(v / a).velocity == pytest.approx(v)
    assert plan.sample(t_closed - 1e-9).position == pytest.approx(d_m, abs=1e-9)

    gen = pp()
    gen.update(ENABLED | NEW_SETPOINT, d_m)
    k_reached = None
    for k in range(1, 2000):
        gen.update(ENABLED, d_m)
        dem = gen.step(DT, gen.demand.position)
        assert abs(dem.velocity) <= v + 1e-12
        if dem.position == d_m and k_reached is None:
            k_reached = k
    assert k_reached == math.ceil(t_closed / DT - 1e-9)
    assert gen.target_reached


def test_triangular_profile_when_the_move_is_too_short_for_the_profile_velocity() -> None:
    d_m, v, a, dec = 0.005, 0.2, 2.0, 1.0
    peak = math.sqrt(2 * a * dec * d_m / (a + dec))
    assert peak < v
    plan = plan_trapezoid(0.0, 0.0, d_m, max_velocity=v, acceleration=a, deceleration=dec)
    assert plan.duration_s == pytest.approx(peak / a + peak / dec, rel=1e-12)
    assert plan.sample(peak / a).velocity == pytest.approx(peak)


def test_profile_velocity_is_limited_by_max_profile_velocity_0x607f() -> None:
    gen = pp(profile_velocity=1.0, max_profile_velocity=0.1)
    demands = run(gen, 3000, ENABLED | NEW_SETPOINT, 0.2)
    assert max(abs(d.velocity) for d in demands) == pytest.approx(0.1)
    assert demands[-1].position == 0.2


@settings(max_examples=300, deadline=None)
@given(p0=st.floats(-1, 1), v0=st.floats(-0.5, 0.5), target=st.floats(-1, 1),
       vm=st.floats(0.01, 1), acc=st.floats(0.1, 10), dec=st.floats(0.1, 10))
def test_any_replan_ends_at_rest_on_target_within_the_limits(p0: float, v0: float, target: float,
                                                           vm: float, acc: float, dec: float) -> None:
    plan = plan_trapezoid(p0, v0, target, max_velocity=vm, acceleration=acc, deceleration=dec)
    t, p, v = 0.0, p0, v0
    for seg in plan.segments:
        assert seg.p0 == pytest.approx(p, abs=1e-9) and seg.v0 == pytest.approx(v, abs=1e-9)
        assert abs(seg.a) <= max(acc, dec) * (1 + 1e-12)
        end = seg.end
        p, v, t = end.position, end.velocity, t + seg.duration_s
        assert abs(v) <= max(vm, abs(v0)) * (1 + 1e-9)
    assert p == pytest.approx(target, abs=1e-9)
    assert v == pytest.approx(0.0, abs=1e-9)
    assert plan.sample(plan.duration_s).position == target


# --- the set-point handshake ----------------------------------------------------------------


def test_single_setpoint_handshake_per_the_timing_diagram() -> None:
    """11.x figure "set-point transmission": bit 4 up -> bit 12 up; bit 4 down -> bit 12 down."""
    gen = pp()
    gen.update(ENABLED, 0.0)
    gen.step(DT, 0.0)
    assert gen.statusword_bits() == (True, False)  # at rest, nothing pending
    gen.update(ENABLED | NEW_SETPOINT, 0.05)
    assert gen.setpoint_acknowledge is True
    gen.step(DT, 0.0)
    assert gen.target_reached is False
    gen.update(ENABLED, 0.05)
    assert gen.setpoint_acknowledge is False  # buffer free again
    demands = run(gen, 2000, ENABLED, 0.05)
    assert demands[-1].position == 0.05 and gen.target_reached


def test_setpoint_buffer_of_one_keeps_acknowledge_while_full() -> None:
    """Bit 5 = 0: a set-point during motion is buffered (bit 12 stays 1); a third is not taken."""
    gen = pp()
    gen.update(ENABLED | NEW_SETPOINT, 0.05)
    gen.update(ENABLED, 0.05)
    run(gen, 20, ENABLED, 0.05)
    gen.update(ENABLED | NEW_SETPOINT, 0.08)  # buffered
    gen.update(ENABLED, 0.08)
    assert gen.setpoint_acknowledge is True
    gen.update(ENABLED | NEW_SETPOINT, 0.5)  # buffer full: refused
    gen.update(ENABLED, 0.5)
    assert gen.target == 0.05
    positions = []
    acks = []
    for _ in range(4000):
        gen.update(ENABLED, 0.5)
        positions.append(gen.step(DT, gen.demand.position).position)
        acks.append(gen.setpoint_acknowledge)
    # The first move finishes at rest before the buffered one starts.
    assert 0.05 in positions
    first = positions.index(0.05)
    assert acks[first - 1] is True and acks[-1] is False
    assert positions[-1] == 0.08 and gen.target_reached


def test_change_set_immediately_replans_without_stopping() -> None:
    """Bit 5 = 1: the new target is taken at once, from the present velocity."""
    gen = pp()
    gen.update(ENABLED | NEW_SETPOINT, 0.05)
    demands = run(gen, 150, ENABLED, 0.05)
    v_before = demands[-1].velocity
    assert v_before > 0.15
    gen.update(ENABLED | CHANGE_IMMEDIATELY | NEW_SETPOINT, 0.3)
    assert gen.target == 0.3 and gen.setpoint_acknowledge
    after = run(gen, 3000, ENABLED | CHANGE_IMMEDIATELY, 0.3)
    assert abs(after[0].velocity - v_before) <= 2.0 * DT + 1e-12  # no velocity jump
    assert min(d.velocity for d in after[:200]) > 0.0  # never stopped at 0.05
    assert after[-1].position == 0.3


def test_change_set_immediately_behind_the_axis_stops_then_reverses() -> None:
    gen = pp()
    gen.update(ENABLED | NEW_SETPOINT, 0.1)
    run(gen, 200, ENABLED, 0.1)
    gen.update(ENABLED | CHANGE_IMMEDIATELY | NEW_SETPOINT, 0.0)
    after = run(gen, 3000, ENABLED | CHANGE_IMMEDIATELY, 0.0)
    vel = [d.velocity for d in after]
    assert all(abs(b - a) <= 2.0 * DT + 1e-9 for a, b in zip(vel, vel[1:], strict=False))
    assert min(vel) < 0.0 and after[-1].position == 0.0


def test_relative_setpoint_adds_to_the_preceding_target() -> None:
    """Bit 6 = 1: relative to the last target position (0x60F2 default)."""
    gen = pp()
    gen.update(ENABLED | NEW_SETPOINT, 0.02)
    run(gen, 2000, ENABLED, 0.02)
    gen.update(ENABLED | RELATIVE | NEW_SETPOINT, 0.01)
    demands = run(gen, 2000, ENABLED | RELATIVE, 0.01)
    assert gen.target == pytest.approx(0.03)
    assert demands[-1].position == pytest.approx(0.03)


def test_halt_stops_with_profile_deceleration_and_resumes() -> None:
    """Bit 8: the axis decelerates (0x6084); bit 10 = 1 once at rest; release goes on to the target."""
    gen = pp()
    gen.update(ENABLED | NEW_SETPOINT, 0.2)
    run(gen, 300, ENABLED, 0.2)
    v0 = gen.demand.velocity
    halted = run(gen, 400, ENABLED | HALT, 0.2)
    stop_steps = next(i for i, d in enumerate(halted) if d.velocity == 0.0)
    assert stop_steps + 1 == math.ceil(v0 / 1.0 / DT - 1e-9)
    assert gen.target_reached and halted[-1].position < 0.2
    resumed = run(gen, 3000, ENABLED, 0.2)
    assert resumed[-1].position == 0.2 and gen.target_reached


def test_target_reached_needs_the_position_window_for_the_window_time() -> None:
    """0x6067 / 0x6068: bit 10 only after the actual stays in the window for the time."""
    gen = pp(position_window=1e-4, position_window_time_s=0.005)
    gen.update(ENABLED | NEW_SETPOINT, 0.01)
    gen.update(ENABLED, 0.01)
    while not gen.motion_done:
        gen.step(DT, gen.demand.position)
    flags = [gen.step(DT, 0.01 + 5e-4) and gen.target_reached for _ in range(10)]
    assert not any(flags)  # actual outside the window
    flags = []
    for _ in range(10):
        gen.step(DT, 0.01 + 5e-5)
        flags.append(gen.target_reached)
    assert flags.index(True) == 4


def test_following_error_needs_the_window_exceeded_for_the_timeout() -> None:
    """0x6065 / 0x6066: statusword bit 13 in pp and csp."""
    mon = FollowingErrorMonitor(window=1e-3, timeout_s=0.003)
    assert not any(mon.step(DT, -2e-3) for _ in range(3))
    assert mon.step(DT, -2e-3)
    assert not mon.step(DT, 0.0)


# --- profile velocity -----------------------------------------------------------------------


def test_profile_velocity_ramps_to_target_with_0x6083_and_0x6084() -> None:
    gen = ProfileVelocity(profile_acceleration=2.0, profile_deceleration=0.5,
                          velocity_window=1e-3, velocity_threshold=1e-3)
    gen.update(ENABLED, 0.1)
    demands = [gen.step(DT) for _ in range(200)]
    k = next(i for i, d in enumerate(demands) if d.velocity == 0.1)
    assert (k + 1) * DT == pytest.approx(0.1 / 2.0)
    assert demands[-1].position == pytest.approx(0.1 ** 2 / 4 + 0.1 * (0.2 - 0.05), rel=1e-9)
    assert gen.target_reached and not gen.speed_is_zero
    # Reverse: slow down with 0x6084 through zero, speed up with 0x6083.
    gen.update(ENABLED, -0.1)
    rev = [gen.step(DT) for _ in range(400)]
    k0 = next(i for i, d in enumerate(rev) if d.velocity <= 0.0)
    assert (k0 + 1) * DT == pytest.approx(0.1 / 0.5)
    k1 = next(i for i, d in enumerate(rev) if d.velocity == -0.1)
    assert (k1 + 1) * DT == pytest.approx(0.1 / 0.5 + 0.1 / 2.0)


def test_profile_velocity_halt_and_quick_stop_ramp_to_zero() -> None:
    gen = ProfileVelocity(profile_acceleration=2.0, profile_deceleration=1.0,
                          velocity_threshold=1e-6, max_profile_velocity=0.05)
    gen.update(ENABLED, 0.3)
    for _ in range(100):
        gen.step(DT)
    assert gen.step(DT).velocity == 0.05  # limited by 0x607F
    gen.update(ENABLED | HALT, 0.3)
    d = [gen.step(DT).velocity for _ in range(60)]
    assert d[49] == 0.0 and gen.speed_is_zero and gen.target_reached is True
    gen.update(ENABLED, 0.3)
    for _ in range(100):
        gen.step(DT)
    gen.stop(10.0)
    d = [gen.step(DT).velocity for _ in range(6)]
    assert d[4] == 0.0


# --- where the set-points enter ---------------------------------------------------------------


def test_setpoint_paths_per_mode() -> None:
    """CiA 402-2 clauses 14 (csp), 15 (csv), 16 (cst): offsets 0x60B1 / 0x60B2 as feed-forwards."""
    kw = dict(target_position_m=1.0, target_velocity_m_s=0.2, target_force_n=30.0,
              velocity_offset_m_s=0.01, force_offset_n=2.0, profile_position_m=0.5,
              profile_velocity_m_s=0.1)
    csp = loop_setpoints(ModesOfOperation.CYCLIC_SYNC_POSITION, **kw)
    assert (csp.position_m, csp.velocity_m_s, csp.force_n) == (1.0, 0.01, 2.0)
    csv = loop_setpoints(ModesOfOperation.CYCLIC_SYNC_VELOCITY, **kw)
    assert csv.position_m is None and csv.velocity_m_s == pytest.approx(0.21) and csv.force_n == 2.0
    cst = loop_setpoints(ModesOfOperation.CYCLIC_SYNC_TORQUE, **kw)
    assert cst.position_m is None and cst.velocity_m_s is None and cst.force_n == 32.0
    ppm = loop_setpoints(ModesOfOperation.PROFILE_POSITION, **kw)
    assert ppm.position_m == 0.5 and ppm.velocity_m_s == pytest.approx(0.11)
    with pytest.raises(ValueError, match="0x6060"):
        loop_setpoints(0, **kw)


def test_pv_speed_bit_12_reports_standstill_at_once_and_motion_after_the_threshold_time() -> None:
    """Bit 12 = 1 speed equal 0 (|v| <= 0x606F); 0 after |v| > 0x606F for 0x6070."""
    gen = ProfileVelocity(profile_acceleration=1.0, profile_deceleration=1.0,
                          velocity_threshold=0.01, velocity_threshold_time_s=0.003)
    gen.update(ENABLED, 0.0)
    gen.step(DT, 0.0)
    assert gen.speed_is_zero
    bits = []
    for _ in range(5):
        gen.step(DT, 0.02)
        bits.append(gen.speed_is_zero)
    assert bits == [True, True, False, False, False]
    gen.step(DT, 0.005)
    assert gen.speed_is_zero
