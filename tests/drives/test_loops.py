"""Discrete loop blocks against closed forms (drives/loops.py)."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from scipy import signal

from drives.loops import (
    Biquad,
    LowPass1,
    PController,
    PiController,
    biquad_step,
    lowpass1_alpha,
    lowpass1_step,
    notch_coefficients,
    pi_step,
)

DT = 1.0 / 16_000.0


def first_order_plant(tau_s: float, gain: float, dt_s: float) -> tuple[float, float]:
    """ZOH-exact y[k+1] = a y[k] + b u[k] of gain / (tau s + 1)."""
    a = math.exp(-dt_s / tau_s)
    return a, gain * (1.0 - a)


def test_pi_step_response_of_a_first_order_plant_matches_the_closed_form() -> None:
    """With the PI zero on the plant pole the loop is g/(z - 1 + g): y[k] = 1 - (1 - g)^k.

    g = kp K (1 - a) / a, and for dt << tau this is the continuous 1 - exp(-t kp K / tau).
    """
    tau, gain, kp = 0.01, 2.0, 2.5
    a, b = first_order_plant(tau, gain, DT)
    ki = kp * (1.0 - a) / (a * DT)  # ~ kp / tau
    pi = PiController(kp, ki, DT, -100.0, 100.0)
    g = kp * gain * (1.0 - a) / a
    y = 0.0
    for k in range(1, 400):
        u = pi.step(1.0 - y)
        y = a * y + b * u
        assert y == pytest.approx(1.0 - (1.0 - g) ** k, abs=1e-12)
        t = k * DT
        assert y == pytest.approx(1.0 - math.exp(-t * kp * gain / tau), abs=0.01)


def test_pi_anti_windup_leaves_saturation_on_the_first_sample_after_the_error_changes_sign() -> None:
    """Conditional integration: the integral never exceeds the output range, so recovery is immediate.

    The same loop without anti-windup stays saturated for hundreds of samples.
    """
    tau, gain, kp, ki = 0.01, 1.0, 1.0, 200.0
    a, b = first_order_plant(tau, gain, DT)
    pi = PiController(kp, ki, DT, -1.0, 1.0)
    naive_i = 0.0
    y = y_naive = 0.0
    for _ in range(16_000):  # 1 s against a set-point the actuator cannot reach
        u = pi.step(5.0 - y)
        assert pi.integral <= 1.0
        y = a * y + b * u
        e_n = 5.0 - y_naive
        naive_i += ki * e_n * DT
        y_naive = a * y_naive + b * min(max(kp * e_n + naive_i, -1.0), 1.0)
    assert pi.saturated and u == 1.0
    # Set-point drops below the output: the first sample with e < 0 is off the limit.
    assert pi.step(0.0 - y) < 1.0
    naive_samples = 0
    while min(max(kp * (0.0 - y_naive) + naive_i, -1.0), 1.0) >= 1.0:
        e_n = 0.0 - y_naive
        naive_i += ki * e_n * DT
        y_naive = a * y_naive + b * 1.0
        naive_samples += 1
    assert naive_samples > 100


def test_pi_does_not_integrate_while_pushing_into_the_limit() -> None:
    pi = PiController(0.1, 10.0, 1e-3, -1.0, 1.0)
    for _ in range(10):
        pi.step(100.0)
    frozen = pi.integral
    pi.step(100.0)
    assert pi.integral == frozen
    assert pi.output == 1.0


def test_pi_rejects_an_empty_output_range() -> None:
    with pytest.raises(ValueError, match="out_min"):
        PiController(1.0, 1.0, 1e-3, 1.0, 1.0)


def test_p_controller_with_velocity_feed_forward() -> None:
    p = PController(50.0, kff=1.0, out_min=-2.0, out_max=2.0)
    assert p.step(0.001, 0.3) == pytest.approx(0.35)
    assert p.step(1.0, 0.0) == 2.0


def test_lowpass_step_response_is_exactly_one_minus_exp() -> None:
    """Exact discretisation: y[k] = 1 - exp(-k dt / tau) at every sample."""
    lp = LowPass1(cutoff_hz=200.0, dt_s=DT)
    for k in range(1, 500):
        y = lp.step(1.0)
        assert y == pytest.approx(1.0 - math.exp(-k * DT / lp.tau_s), rel=1e-12, abs=1e-15)


def test_notch_removes_its_frequency_and_passes_dc() -> None:
    nb = Biquad.notch(800.0, q=2.0, dt_s=DT)
    b, a = nb.coefficients
    _, h = signal.freqz(b, a, worN=[800.0, 1e-6, 100.0, 5000.0], fs=1.0 / DT)
    assert abs(h[0]) < 1e-9
    assert abs(h[1]) == pytest.approx(1.0, abs=1e-9)
    assert abs(h[2]) > 0.95 and abs(h[3]) > 0.9


def test_biquad_matches_scipy_lfilter() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal(2000)
    nb = Biquad.notch(1200.0, q=0.7, dt_s=DT)
    b, a = nb.coefficients
    ours = np.array([nb.step(float(v)) for v in x])
    np.testing.assert_allclose(ours, signal.lfilter(b, a, x), rtol=1e-12, atol=1e-12)


def test_biquad_reset_is_a_steady_state() -> None:
    nb = Biquad.notch(500.0, q=1.0, dt_s=DT)
    nb.reset(3.0)
    assert nb.step(3.0) == pytest.approx(3.0)
    assert nb.step(3.0) == pytest.approx(3.0)


def test_notch_frequency_must_be_below_nyquist() -> None:
    with pytest.raises(ValueError, match="notch frequency"):
        notch_coefficients(9000.0, 1.0, DT)


_pi_step = numba.njit(pi_step)
_lowpass1_step = numba.njit(lowpass1_step)
_biquad_step = numba.njit(biquad_step)


@numba.njit(cache=False)
def _kernel(errors: np.ndarray, kp: float, ki: float, dt: float, alpha: float,
            b0: float, b1: float, b2: float, a1: float, a2: float) -> np.ndarray:
    out = np.empty_like(errors)
    integral, y, z1, z2 = 0.0, 0.0, 0.0, 0.0
    for k in range(errors.size):
        u, integral = _pi_step(integral, errors[k], kp, ki, dt, -1.0, 1.0)
        y = _lowpass1_step(y, u, alpha)
        out[k], z1, z2 = _biquad_step(y, z1, z2, b0, b1, b2, a1, a2)
    return out


def test_pure_functions_compile_with_numba_and_agree_with_the_objects() -> None:
    """Each pure function compiles on its own with numba.njit (as drives/plant/kernel.py does)."""
    rng = np.random.default_rng(7)
    errors = rng.uniform(-2.0, 2.0, 500)
    alpha = lowpass1_alpha(300.0, DT)
    coeffs = notch_coefficients(800.0, 2.0, DT)
    compiled = _kernel(errors, 0.5, 40.0, DT, alpha, *coeffs)
    pi, lp, nb = PiController(0.5, 40.0, DT, -1.0, 1.0), LowPass1(300.0, DT), Biquad(*coeffs)
    ref = [nb.step(lp.step(pi.step(float(e)))) for e in errors]
    np.testing.assert_allclose(compiled, ref, rtol=1e-12, atol=1e-14)
