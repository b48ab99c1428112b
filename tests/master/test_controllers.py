"""The master's controllers: designs checked against the fin thesis (seed-machines.md, 2.2) and
against implementations written here independently (polynomial algebra, scipy, lsim).

Thesis equations: (4.58-4.66) state feedback with integral, (4.75-4.85) the PID and its Tustin
form, (3.11-3.14) the identified plant.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from master.controllers.identification import identify_inertia, prbs_current, simulate
from master.controllers.model import InertiaModel
from master.controllers.pid import (
    PidController,
    PidGains,
    place_pid,
    smallest_derivative_filter,
    spectral_radius,
    tustin_pid,
)
from master.controllers.reference import BacklashCompensation, RateLimiter
from master.controllers.state_feedback import IpdController, design_radius, place_ipd

T = 1e-3
THESIS_POLES = (complex(-150, 150), complex(-150, -150), complex(-180, 0))
PHYSICAL = InertiaModel(inertia=5.79e-4, damping=0.0277, current_gain=7.8)  # thesis (3.12)
TRANSFER = InertiaModel.from_transfer_function(281.6, 0.02092)  # thesis (3.11)
THESIS_PID = PidGains(kp=7.3547, ki=601.7472, kd=0.0321)


def _characteristic(model: InertiaModel, k1: float, k2: float, ki: float) -> np.ndarray:
    """s^3 + (a + b k2) s^2 + b k1 s + b ki, written out from the loop equations."""
    a, b = model.a_1_s, model.b
    return np.array([1.0, a + b * k2, b * k1, b * ki])


def test_sampled_plant_is_scipys_zero_order_hold() -> None:
    """The closed-form ZOH transfer function against scipy's cont2discrete + ss2tf."""
    for model in (PHYSICAL, TRANSFER, InertiaModel(0.01, 0.5, 2.0)):
        phi, gamma = model.zoh(T)
        num, den = signal.ss2tf(phi, gamma, np.array([[1.0, 0.0]]), np.zeros((1, 1)))
        ours = model.zoh_transfer(T)
        np.testing.assert_allclose(ours[0], np.trim_zeros(num[0], "f"), rtol=1e-8)
        np.testing.assert_allclose(ours[1], den, rtol=1e-10, atol=1e-12)
        assert len(model.zoh_transfer(T, 2)[1]) == len(den) + 2


def test_ipd_gains_placed_on_the_physical_model_are_the_thesis_gains() -> None:
    """(4.58-4.66): -150 +/- 150j, -180 give K = [7.3488 0.0321], N_bar = 7.3488, H = 81.8187."""
    g = place_ipd(PHYSICAL, THESIS_POLES)
    assert g.k1 == pytest.approx(7.3488, abs=5e-5)
    assert g.k2 == pytest.approx(0.0321, abs=5e-5)
    assert g.n_bar == pytest.approx(7.3488, abs=5e-5)
    # 8.1e6 / 99000 exactly; the thesis's 81.8187 divides k_i by the rounded 7.3488
    assert g.h == pytest.approx(8.1e6 / 99_000, rel=1e-9)
    assert g.ki / 7.3488 == pytest.approx(81.8187, abs=1e-4)
    # the closed loop is 8.1e6 / (s^3 + 480 s^2 + 99000 s + 8.1e6)
    np.testing.assert_allclose(_characteristic(PHYSICAL, g.k1, g.k2, g.ki), [1, 480, 99_000, 8.1e6],
                               rtol=1e-9)


@pytest.mark.parametrize("poles", [
    (complex(-40, 30), complex(-40, -30), complex(-90, 0)),
    (complex(-300, 0), complex(-200, 0), complex(-250, 0)),
    (complex(-150, 150), complex(-150, -150), complex(-180, 0)),
])
def test_placed_poles_are_the_roots_of_the_closed_loop(poles: tuple[complex, ...]) -> None:
    """The same code designs other pole sets: the roots of the written-out polynomial."""
    for model in (PHYSICAL, TRANSFER, InertiaModel(0.01, 0.5, 2.0)):
        g = place_ipd(model, poles)
        roots = np.roots(_characteristic(model, g.k1, g.k2, g.ki))
        np.testing.assert_allclose(np.sort_complex(roots), np.sort_complex(np.array(poles)),
                                   rtol=1e-7)


def test_pid_placed_on_the_transfer_function_is_the_thesis_pid() -> None:
    """(4.75-4.85): the thesis's Kp, Ki, Kd are the same poles on 281.6/(0.02092 s^2 + s)."""
    g = place_pid(TRANSFER, THESIS_POLES)
    assert g.kp == pytest.approx(7.3547, abs=5e-5)
    assert g.ki == pytest.approx(601.7472, abs=5e-4)
    assert g.kd == pytest.approx(0.0321, abs=5e-5)


def test_bad_poles_are_refused() -> None:
    with pytest.raises(ValueError, match="conjugate"):
        place_ipd(PHYSICAL, (complex(-1, 1), complex(-1, 2), -3))
    with pytest.raises(ValueError, match="negative real part"):
        place_ipd(PHYSICAL, (1.0, -2.0, -3.0))
    with pytest.raises(ValueError, match="3 poles"):
        place_ipd(PHYSICAL, (-1.0, -2.0))


def test_tustin_pid_is_the_thesis_discrete_pid_and_scipys_bilinear() -> None:
    """(4.85): C(z) = (71.87 z^2 - 127.8 z + 57.16) / (z^2 - 1) at 1 ms, no filter."""
    num, den = tustin_pid(THESIS_PID, 0.0, T)
    np.testing.assert_allclose(num, [71.87, -127.8, 57.16], atol=0.02)
    np.testing.assert_allclose(den, [1.0, 0.0, -1.0], atol=1e-12)
    for tf in (0.0, 3e-5, 4e-4):
        g = THESIS_PID
        if tf:
            b, a = [g.kd + g.kp * tf, g.kp + g.ki * tf, g.ki], [tf, 1.0, 0.0]
        else:
            b, a = [g.kd, g.kp, g.ki], [1.0, 0.0]
        nz, dz = signal.bilinear(b, a, fs=1 / T)
        ours = tustin_pid(g, tf, T)
        np.testing.assert_allclose(ours[0], nz / dz[0], rtol=1e-10)
        np.testing.assert_allclose(ours[1], dz / dz[0], rtol=1e-10, atol=1e-12)


def test_unfiltered_pid_is_marginally_unstable_and_the_smallest_filter_fixes_it() -> None:
    """seed-machines.md 2.2 check: on the ZOH plant the printed PID has a pole at |z| = 1.0044."""
    assert spectral_radius(THESIS_PID, 0.0, TRANSFER, T) == pytest.approx(1.0044, abs=2e-4)
    bare = smallest_derivative_filter(THESIS_PID, TRANSFER, T)
    assert 0.0 < bare < 5e-6
    assert spectral_radius(THESIS_PID, bare, TRANSFER, T) < 1.0
    assert spectral_radius(THESIS_PID, 0.5 * bare, TRANSFER, T) >= 1.0
    # within the design radius (the slowest designed pole, sampled): a larger filter
    target = design_radius(THESIS_POLES, T)
    assert target == pytest.approx(math.exp(-150 * T))
    tf = smallest_derivative_filter(THESIS_PID, TRANSFER, T, radius=target)
    assert tf > bare
    assert spectral_radius(THESIS_PID, tf, TRANSFER, T) < target
    assert spectral_radius(THESIS_PID, tf - 2e-7, TRANSFER, T) >= target
    # on the bus one cycle of delay moves the z = -1 pole inside: stable unfiltered
    assert spectral_radius(THESIS_PID, 0.0, TRANSFER, T, delay_cycles=1) < 1.0
    assert smallest_derivative_filter(THESIS_PID, TRANSFER, T, delay_cycles=1) == 0.0


def test_pid_controller_is_its_transfer_function() -> None:
    """The parallel difference equations equal C(z) (scipy lfilter of tustin_pid), unclamped."""
    rng = np.random.default_rng(3)
    e = rng.normal(size=400)
    for tf in (0.0, 4.6e-5, 2e-4):
        num, den = tustin_pid(THESIS_PID, tf, T)
        expected = signal.lfilter(num, den, e)
        pid = PidController(THESIS_PID, tf, T, limit_a=1e9)
        got = np.array([pid.step(float(x), 0.0) for x in e])
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)


def _closed_loop_step(controller: IpdController | PidController, model: InertiaModel, n: int,
                      step: float, delay: int = 0) -> tuple[np.ndarray, np.ndarray]:
    phi, gamma = model.zoh(T)
    x = np.zeros(2)
    pending = [0.0] * delay
    ys, us = [], []
    for _ in range(n):
        y = float(x[0])
        u = controller.step(step, y)
        pending.append(u)
        x = phi @ x + gamma[:, 0] * pending.pop(0)
        ys.append(y)
        us.append(u)
    return np.array(ys), np.array(us)


def test_ipd_controller_settles_on_the_reference_with_the_designed_poles() -> None:
    """The discrete I-PD on the sampled model: no steady-state error; its error decays like the
    slowest designed pole (|z| = exp(-150 T) per sample); an unshaped unit step overshoots
    a little more than the continuous loop's 0.6 % (the backward-difference velocity lags)."""
    g = place_ipd(PHYSICAL, THESIS_POLES)
    y, u = _closed_loop_step(IpdController(g, T, 1e9), PHYSICAL, 400, 1.0)
    assert y[-1] == pytest.approx(1.0, abs=1e-9)
    e = np.abs(y - 1.0)
    rate = (e[160] / e[80]) ** (1 / 80)
    assert rate == pytest.approx(math.exp(-150 * T), abs=0.02)
    assert 1.0 < np.max(y) < 1.025
    assert u[0] == 0.0  # the reference enters through the integral only


def test_clamped_loops_do_not_wind_up() -> None:
    """While the output is clamped and the error pushes further in, the integral stands still
    (conditional integration): 20 or 200 saturated cycles against an axis that cannot move leave
    the same integral; a clamped loop on the sampled plant still ends on its reference."""
    g = place_ipd(PHYSICAL, THESIS_POLES)
    for c in (IpdController(g, T, 2.0), PidController(THESIS_PID, 5e-5, T, 2.0)):
        c.reset(0.0)
        out = [c.step(10.0, 0.0) for _ in range(20)]
        held = c._integral
        out += [c.step(10.0, 0.0) for _ in range(180)]
        assert out[-1] == pytest.approx(2.0)
        assert c._integral == held
    y, u = _closed_loop_step(IpdController(g, T, 2.0), PHYSICAL, 1500, 30.0, delay=1)
    assert np.max(np.abs(u)) == pytest.approx(2.0)
    assert y[-1] == pytest.approx(30.0, abs=0.01)


def test_rate_limiter_ramps_at_its_rate() -> None:
    r = RateLimiter(300.0, T)
    out = [r.step(12.0) for _ in range(60)]
    assert out[0] == pytest.approx(0.3) and out[39] == pytest.approx(12.0)
    assert out[38] < 12.0
    assert RateLimiter(0.0, T).step(12.0) == 12.0


def test_backlash_compensation_adds_the_lost_motion() -> None:
    c = BacklashCompensation()
    assert c.step(12.0, 12.0, 11.25) == pytest.approx(12.75)
    assert c.offset == pytest.approx(0.75)


def _lsim_response(model: InertiaModel, u: np.ndarray, delay: int) -> np.ndarray:
    """An independent simulator: scipy.signal.lsim of the continuous plant with the input held
    between samples (``interp=False``), u[k] from t = (k + delay) T to (k + delay + 1) T."""
    t = np.arange(len(u)) * T
    held = np.r_[np.zeros(delay), u][: len(u)]
    sys = signal.lti([model.gain_per_s_a], [model.time_constant_s, 1.0, 0.0])
    _, y, _ = signal.lsim(sys, held, t, interp=False)
    return np.asarray(y)


def test_identification_finds_the_plant_of_an_independent_simulator() -> None:
    """PRBS in, lsim's response out, quantised like the fin's motor-derived angle (0.0045 deg):
    the fit finds gain, time constant and the bus delay."""
    u = prbs_current(7, 8, 0.2)
    assert len(u) == 127 * 8 and abs(np.mean(u)) <= 0.2 / 127 + 1e-12
    q = 360 / 1024 / 78
    for gain, tau in ((281.6, 0.02092), (150.0, 0.05)):
        model = InertiaModel.from_transfer_function(gain, tau)
        y = np.round(_lsim_response(model, u, 1) / q) * q
        found = identify_inertia(u, y, T)
        assert found.delay_cycles == 1
        assert found.gain_per_s_a == pytest.approx(gain, rel=0.01)
        assert found.time_constant_s == pytest.approx(tau, rel=0.02)
        assert found.vaf_pct > 99.9
        # our own simulator agrees with lsim
        np.testing.assert_allclose(simulate(model, u, T, 1), _lsim_response(model, u, 1),
                                   atol=2e-3 * np.max(np.abs(y)))
