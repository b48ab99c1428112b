"""Input shaping: ZV/ZVD impulse design, causal streaming, residual vibration of a 9.2 Hz mode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from master.shaping import (
    CausalShaper,
    benchmark_move,
    make_shaper,
    residual_vibration,
    residual_vibration_table,
    zv_shaper,
    zvd_shaper,
)

F_HZ, ZETA, CYCLE_S = 9.2, 0.02, 0.001


def _residual(mode_hz: float, shaper_kind: str | None) -> float:
    ref = benchmark_move(CYCLE_S)
    n = ref.size + 600
    if shaper_kind is not None:
        ref = make_shaper(shaper_kind, F_HZ, ZETA).shape(ref, CYCLE_S)
    ref = np.concatenate([ref, np.full(n - ref.size, ref[-1])])
    return residual_vibration(ref, CYCLE_S, mode_hz, ZETA)


def test_zv_impulses_from_frequency_and_damping() -> None:
    k = math.exp(-ZETA * math.pi / math.sqrt(1 - ZETA**2))
    td = 1.0 / (F_HZ * math.sqrt(1 - ZETA**2))
    sh = zv_shaper(F_HZ, ZETA)
    assert sh.amplitudes == pytest.approx((1 / (1 + k), k / (1 + k)))
    assert sh.times_s == pytest.approx((0.0, td / 2))
    assert sum(sh.amplitudes) == pytest.approx(1.0)
    assert sh.duration_s == pytest.approx(td / 2)


def test_zvd_impulses_from_frequency_and_damping() -> None:
    k = math.exp(-ZETA * math.pi / math.sqrt(1 - ZETA**2))
    td = 1.0 / (F_HZ * math.sqrt(1 - ZETA**2))
    sh = zvd_shaper(F_HZ, ZETA)
    assert sh.amplitudes == pytest.approx((1 / (1 + k) ** 2, 2 * k / (1 + k) ** 2, k * k / (1 + k) ** 2))
    assert sh.times_s == pytest.approx((0.0, td / 2, td))
    assert sum(sh.amplitudes) == pytest.approx(1.0)


def test_causal_shaper_step_response_is_the_impulse_staircase() -> None:
    """A unit step through ZV: A1 from the start, 1 after T/2 (interpolated across one cycle)."""
    sh = zv_shaper(F_HZ, ZETA)
    cs = CausalShaper(sh, CYCLE_S, initial=0.0)
    y = np.array([float(cs.step(1.0)) for _ in range(80)])
    n_half = int(sh.duration_s / CYCLE_S)
    assert y[0] == pytest.approx(sh.amplitudes[0])
    assert y[n_half - 1] == pytest.approx(sh.amplitudes[0])
    assert sh.amplitudes[0] < y[n_half] < 1.0  # the fractional delay lands between two cycles
    assert y[n_half + 1] == pytest.approx(1.0)


def test_causal_shaper_shapes_several_channels_alike() -> None:
    sh = zvd_shaper(F_HZ, ZETA)
    ref = benchmark_move(CYCLE_S)
    both = sh.shape(np.stack([ref, 2 * ref], axis=1), CYCLE_S)
    np.testing.assert_allclose(both[:, 1], 2 * both[:, 0])


@pytest.mark.parametrize("kind", ["zv", "zvd"])
def test_shaped_setpoint_reaches_the_same_final_value(kind: str) -> None:
    sh = make_shaper(kind, F_HZ, ZETA)
    ref = benchmark_move(CYCLE_S)
    shaped = sh.shape(ref, CYCLE_S)
    assert shaped.size == ref.size + sh.added_cycles(CYCLE_S)
    assert shaped[-1] == pytest.approx(ref[-1], abs=1e-12)
    assert shaped[0] == pytest.approx(ref[0])
    # the set-point is only delayed and smoothed, never overshoots
    assert np.all(shaped <= ref[-1] + 1e-12)
    assert np.all(np.diff(shaped) >= -1e-12)


def test_step_setpoint_shapes_position_velocity_and_acceleration_alike() -> None:
    from master.trajectory import MultiAxisMove

    move = MultiAxisMove(0.05, 0.15, 0.5, 5.0, 500.0, CYCLE_S)
    sh = zv_shaper(F_HZ, ZETA)
    cs = CausalShaper(sh, CYCLE_S, initial=np.array([0.05, 0.0, 0.0, 0.0]))
    out = [cs.step_setpoint(sps[0]) for sps in move]
    out += [cs.step_setpoint(move.setpoints(move.duration_s)[0])
            for _ in range(sh.added_cycles(CYCLE_S))]
    pos = np.array([o.position_m for o in out])
    vel = np.array([o.velocity_m_s for o in out])
    assert out[-1].position_m == pytest.approx(0.15) and out[-1].velocity_m_s == pytest.approx(0.0)
    # the shaped velocity is still the slope of the shaped position
    np.testing.assert_allclose(np.diff(pos) / CYCLE_S, 0.5 * (vel[1:] + vel[:-1]), atol=2e-3)


def test_added_move_time_is_the_last_impulse() -> None:
    td = 1.0 / (F_HZ * math.sqrt(1 - ZETA**2))
    assert zv_shaper(F_HZ, ZETA).added_cycles(CYCLE_S) == math.ceil(td / 2 / CYCLE_S)
    assert zvd_shaper(F_HZ, ZETA).added_cycles(CYCLE_S) == math.ceil(td / CYCLE_S)


def test_zv_removes_at_least_90_percent_of_residual_vibration_at_nominal_frequency() -> None:
    unshaped = _residual(F_HZ, None)
    assert unshaped > 1e-5  # the move does excite the mode
    assert _residual(F_HZ, "zv") <= 0.10 * unshaped


def test_zvd_more_robust_than_zv_at_10_percent_frequency_error() -> None:
    mode = 1.10 * F_HZ
    unshaped = _residual(mode, None)
    zv = _residual(mode, "zv")
    zvd = _residual(mode, "zvd")
    assert zvd < zv < unshaped
    # the textbook sensitivity: ZV leaves |cos(pi/2 * 1.1)| ~ 16 %, ZVD its square ~ 2.4 %
    assert zv / unshaped == pytest.approx(abs(math.cos(math.pi / 2 * 1.1)), abs=0.03)
    assert zvd / unshaped < 0.05


def test_residual_vibration_of_a_step_matches_the_free_response() -> None:
    """A unit step into the base-excited mode: envelope = |H| decayed, checked against theory."""
    n = 500
    ref = np.ones(n)
    ref[0] = 0.0
    amp = residual_vibration(ref, CYCLE_S, F_HZ, ZETA)
    # with a one-cycle linear ramp instead of an ideal step the amplitude is ~ 1 - small
    w = 2 * math.pi * F_HZ
    expected = math.exp(-ZETA * w * (n - 1) * CYCLE_S) / math.sqrt(1 - ZETA**2)
    assert amp == pytest.approx(expected, rel=0.02)


def test_residual_vibration_table_rows() -> None:
    rows = residual_vibration_table()
    names = [(r["shaper"], r["frequency_error"]) for r in rows]
    assert names == [("unshaped", 0.0), ("ZV", 0.0), ("ZVD", 0.0),
                     ("unshaped", 0.1), ("ZV", 0.1), ("ZVD", 0.1)]
    by = {(r["shaper"], r["frequency_error"]): r for r in rows}
    assert by[("ZV", 0.0)]["percent_of_unshaped"] < 10.0
    assert by[("ZVD", 0.1)]["percent_of_unshaped"] < by[("ZV", 0.1)]["percent_of_unshaped"]
    assert by[("ZVD", 0.0)]["added_time_s"] == pytest.approx(2 * by[("ZV", 0.0)]["added_time_s"])


def test_invalid_shaper_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="frequency"):
        zv_shaper(0.0, 0.02)
    with pytest.raises(ValueError, match="damping"):
        zvd_shaper(9.2, 1.0)
    with pytest.raises(ValueError, match="zvdd"):
        make_shaper("zvdd", 9.2)


def test_scalar_shaper_is_bit_for_bit_the_array_shaper() -> None:
    """The per-cycle scalar path (a list of floats) gives exactly what the array path gives, on
    a drawn sequence through a damped ZVD at a delay that is not whole cycles."""
    sh = zvd_shaper(F_HZ, ZETA)
    rng = np.random.default_rng(7)
    xs = np.cumsum(rng.normal(0.0, 1e-4, 400))
    scalar = CausalShaper(sh, CYCLE_S, initial=0.01)
    through_step = CausalShaper(sh, CYCLE_S, initial=0.01)
    array = CausalShaper(sh, CYCLE_S, initial=np.array([0.01, 0.0]))
    for x in xs:
        y = scalar.step_scalar(float(x))
        assert y == array.step(np.array([x, 0.0]))[0]
        assert float(through_step.step(x)) == y
    scalar.reset(0.5)
    assert scalar.step_scalar(0.5) == 0.5
    with pytest.raises(TypeError):
        array.step_scalar(0.0)
