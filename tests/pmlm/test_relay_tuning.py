"""Relay auto-tuning (master/controllers/relay_tuning.py; the book's Chapter 3, seed-machines.md
1.2 item 7 and 1.6): the two-channel relay's limit cycles on Kp/(s (Tp s + 1)) with Coulomb and
viscous friction, the least-squares sinusoid fit, the book's formulas (3.13).

The formulas are checked first against the harmonic balance solved here independently (the
describing functions of 1.2 item 7), then on simulated limit cycles: the book's case, and the
same experiments on other true plants, where the identification must follow the physics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from emulator.reproduce.pmlm import (
    BOOK_RELAY_HEIGHTS,
    RelayRecord,
    Stage,
    relay_model,
    relay_tune,
)
from master.controllers.relay_tuning import (
    RelayHeights,
    RelayIdentification,
    SinusoidFit,
    TwoChannelRelay,
    fit_sinusoid,
    identify_relay,
    whole_periods,
)


def _predicted_cycle(kp: float, tp: float, f1: float, f2: float, h: RelayHeights) -> SinusoidFit:
    """The limit cycle the describing functions predict, N_ER G0(jw) = -1 with
    N_ER = 4 h1/(pi a) + j [4 (f1 - h2)/(pi a) + w f2] and G0 = Kp / (jw (jw Tp + 1)): the
    forward problem (a and w from the plant), checked on the complex equation itself."""
    a_w2 = 4 * h.h1 * kp / (math.pi * tp)  # real part
    a_w = 4 * (h.h2 - f1) / (math.pi * (1 / kp + f2))  # imaginary part
    w = a_w2 / a_w
    a = a_w / w
    n = 4 * h.h1 / (math.pi * a) + 1j * (4 * (f1 - h.h2) / (math.pi * a) + w * f2)
    assert abs(n * kp / (1j * w * (1j * w * tp + 1)) + 1) < 1e-9
    return SinusoidFit(a, w, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("kp, tp, f1, f2", [(10.0, 0.2685, 0.5, 0.01), (4.0, 0.1, 0.2, 0.05),
                                            (20.0, 0.6, 0.3, 0.0)])
def test_book_formulas_invert_the_harmonic_balance(kp: float, tp: float, f1: float, f2: float) -> None:
    """(3.13) on the describing-function cycles gives the plant back exactly: the formulas,
    their pi factors and the order of the indices are the harmonic balance's."""
    h = BOOK_RELAY_HEIGHTS
    cycles = (_predicted_cycle(kp, tp, f1, f2, h[0]), _predicted_cycle(kp, tp, f1, f2, h[1]))
    found = identify_relay(h, cycles, kp)
    assert found.tp_s == pytest.approx(tp, rel=1e-9)
    assert found.f1 == pytest.approx(f1, rel=1e-9, abs=1e-12)
    assert found.f2 == pytest.approx(f2, rel=1e-9, abs=1e-12)
    assert found.b_1 == pytest.approx(tp / kp) and found.b_2 == pytest.approx(tp / kp)


def test_force_driven_axis_has_all_viscous_friction_in_f2() -> None:
    """Kp = inf (cyclic torque: no electrical damping): b is the mass, f2 the whole viscous."""
    b, f1, f2 = 9.7, 4.0, 10.0  # kg, N, N s/m; as Kp/(s (Tp s + 1)) with a -> 0: Kp = 1/a
    a = 1e-9
    h = (RelayHeights(20.0, 12.0), RelayHeights(10.0, 8.0))
    cycles = tuple(_predicted_cycle(1 / a, b / a, f1, f2, hh) for hh in h)
    found = identify_relay(h, cycles, math.inf)  # type: ignore[arg-type]
    assert found.b_1 == pytest.approx(b, rel=1e-6)
    assert found.f1 == pytest.approx(f1, rel=1e-6)
    assert found.f2 == pytest.approx(f2, rel=1e-5)


def test_identification_refuses_experiments_that_cannot_separate_f1() -> None:
    c = SinusoidFit(1.0, 8.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="a w"):
        identify_relay(BOOK_RELAY_HEIGHTS, (c, c), 10.0)
    with pytest.raises(ValueError, match="h2"):
        RelayHeights(1.0, 0.0)


def test_sinusoid_fit_recovers_a_noisy_cycle() -> None:
    """The fixed stage (spectrum peak) then the varying stage (all four parameters): within a
    fraction of a percent on a cycle with noise of a fifth of its amplitude (Fig 3.15's
    measured-versus-fitted case)."""
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 3.0, 1e-3)
    y = 0.3 + 2.2201 * np.sin(2 * math.pi * 2.0204 * t + math.radians(75.6667))
    fit = fit_sinusoid(t, y + rng.normal(0.0, 0.4, t.size))
    assert fit.amplitude == pytest.approx(2.2201, rel=0.01)
    assert fit.frequency_hz == pytest.approx(2.0204, rel=0.002)
    assert math.degrees(fit.phase_rad) == pytest.approx(75.6667, abs=1.5)
    assert fit.offset == pytest.approx(0.3, abs=0.03)
    assert fit.rms_residual == pytest.approx(0.4, rel=0.05)


def test_relay_channel_on_the_integral_lags_the_error() -> None:
    relay = TwoChannelRelay(RelayHeights(2.0, 1.5), 1e-3)
    assert relay.step(1.0) == 3.5  # both positive
    assert relay.step(-0.4) == -0.5  # the error turns, its integral (1.0 - 0.4) not yet
    assert relay.step(-0.4) == -0.5  # 1.0 - 0.8
    assert relay.step(-0.4) == -3.5  # 1.0 - 1.2: the integral turns 90 deg behind the error
    with pytest.raises(ValueError, match="no limit cycle"):
        whole_periods(np.arange(100) * 1e-3, np.zeros(100), 0.0)


def test_plain_relay_gives_no_limit_cycle() -> None:
    """1.6: a plain relay (the integral channel negligible) on Kp/(s (Tp s + 1)) with friction
    settles: no sustained oscillation (the Nyquist curve never crosses the negative real axis)."""
    stage = Stage(relay_model())
    relay = TwoChannelRelay(RelayHeights(2.0, 1e-9), 1e-3)
    y, e = stage.measured(), []
    stage.x = 0.5  # start off the reference
    y = stage.measured()
    for _ in range(20_000):
        e.append(-y)
        y = stage.step(relay.step(-y))
    tail = np.abs(np.array(e[-5000:]))
    assert tail.max() < 0.02  # chattering at the sampling's scale, not a cycle of amplitude 1


BookCase = tuple[RelayIdentification, tuple[RelayRecord, RelayRecord]]


@pytest.fixture(scope="module")
def book_case() -> BookCase:
    return relay_tune(relay_model(), BOOK_RELAY_HEIGHTS, 10.0)


def test_book_simulation_case(book_case: BookCase) -> None:
    """1.6 and issue 17: 10/(s (0.2685 s + 1)), f1 0.5, f2 0.01, (h1, h2) = (2, 1.5) and
    (1, 0.7): Tp and f1 within 3 % of the true values, f2 within 0.01 (published 0.265,
    0.5104, 0.0065)."""
    found, records = book_case
    assert found.tp_s == pytest.approx(0.2685, rel=0.03)
    assert found.f1 == pytest.approx(0.5, rel=0.03)
    assert abs(found.f2 - 0.01) <= 0.01
    # the describing functions' cycles: 8.2 rad/s, a = 1.41 and 20.5 rad/s, a = 0.113
    assert records[0].fit.omega_rad_s == pytest.approx(8.19, rel=0.08)
    assert records[1].fit.omega_rad_s == pytest.approx(20.5, rel=0.05)
    assert records[1].fit.amplitude < records[0].fit.amplitude / 5


@pytest.mark.parametrize("kp, tp, f1, f2", [(10.0, 0.15, 0.5, 0.01), (10.0, 0.2685, 0.3, 0.01),
                                            (10.0, 0.2685, 0.5, 0.03), (5.0, 0.2685, 0.5, 0.01)])
def test_identification_follows_the_true_plant(kp: float, tp: float, f1: float, f2: float) -> None:
    """The same two experiments on other true plants: Tp and f1 track their true values within
    3 %, f2 within 0.01, and each moves the way its true value moved."""
    found, _ = relay_tune(relay_model(kp, tp, f1, f2), BOOK_RELAY_HEIGHTS, kp)
    assert found.tp_s == pytest.approx(tp, rel=0.03)
    assert found.f1 == pytest.approx(f1, rel=0.03)
    assert abs(found.f2 - f2) <= 0.01


def test_a_known_dead_time_is_taken_out() -> None:
    """A relay acting L late (a bus cycle): the cycles the describing functions predict with
    exp(-j w L) on the relay give the plant back when identify_relay is told L, and a
    different Coulomb level when it is not (the small h2 - f1 of a lightly damped axis)."""
    from scipy.optimize import fsolve

    kp, tp, f1, f2, delay = math.inf, math.inf, 0.014, 0.035, 1e-3
    b = 0.0343  # A s^2/m: a force-driven axis, b x'' = u - f1 sgn(x') - f2 x'
    heights = (RelayHeights(0.06, 0.025), RelayHeights(0.06, 0.017))

    def cycle(h: RelayHeights) -> SinusoidFit:
        def balance(p: np.ndarray) -> list[float]:
            a, w = p
            relay = 4 / (math.pi * a) * (h.h1 - 1j * h.h2) * np.exp(-1j * w * delay)
            friction = 1j * (4 * f1 / (math.pi * a) + w * f2)
            r = (relay + friction) / (-b * w * w) + 1  # G0 = 1/(b (jw)^2) with the viscous in N
            return [r.real, r.imag]

        a, w = fsolve(balance, [0.05, 8.0], xtol=1e-13)
        return SinusoidFit(float(a), float(w), 0.0, 0.0, 0.0)

    cycles = (cycle(heights[0]), cycle(heights[1]))
    found = identify_relay(heights, cycles, kp, delay)
    assert found.f1 == pytest.approx(f1, rel=1e-6)
    assert found.f2 == pytest.approx(f2, rel=1e-5)
    assert found.b_1 == pytest.approx(b, rel=1e-6)
    assert tp == math.inf
    blind = identify_relay(heights, cycles, kp)
    assert abs(blind.f1 - f1) > 0.05 * f1
