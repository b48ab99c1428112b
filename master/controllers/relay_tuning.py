"""Relay auto-tuning of ``Kp / (s (Tp s + 1))`` with Coulomb and viscous friction (the book,
Chapter 3; seed-machines.md 1.2 item 7).

A plain relay ``u = h sgn(e)`` gives no limit cycle on ``Kp / (s (Tp s + 1))``: the Nyquist
curve never crosses the negative real axis. The two-channel relay adds a channel on the
error's integral::

    u = h1 sgn(e) + h2 sgn(integral of e)                                     (3.6)

Describing-function analysis (e = a sin(w t)): the error channel is 4 h1/(pi a), the integral
channel lags e by 90 deg, -j 4 h2/(pi a). The plant (3.7), ``b x'' = -a_v x' + u - f1 sgn(x')
- f2 x'`` (a_v = 1/Kp, b = Tp/Kp), with x = r - e, puts the friction on the error's side as
``+j (4 f1/(pi a) + w f2)``, so the loop's nonlinearity is::

    N_ER = 4 h1/(pi a) + j [4 (f1 - h2)/(pi a) + w f2]

and the harmonic balance ``N_ER G0(jw) = -1``, G0 = Kp/(jw (jw Tp + 1)), splits into::

    real:  4 h1/(pi a) = w^2 Tp / Kp = w^2 b                 -> Tp = 4 h1 Kp/(pi a w^2)   (3.13)
    imag:  4 (h2 - f1)/(pi a) = w (1/Kp + f2)

A limit cycle needs h2 > f1 and h1 != 0. With Kp known, two experiments of different heights
(index 1, 2) give, from the imaginary parts (h2 - f1) / (a w) being one constant::

    f1 = (w2 a2 h2_1 - w1 a1 h2_2) / (w2 a2 - w1 a1)                                   (3.13)
    f2 = 4/(pi a2 w2) (h2_2 - f1 - h1_2/(w2 Tp))

``h1_2/(w2 Tp)`` is ``pi a2 w2/(4 Kp)`` by the real part, so f2 is the viscous excess over
the linear plant's 1/Kp. :func:`identify_relay` uses the book's formulas as printed: Tp from
experiment 1, f1 from both, f2 from experiment 2. Both real parts measure b; the module also
returns ``b`` from each experiment, which is the mass per unit of command when the command is
a force (an axis in cyclic torque has no electrical damping: 1/Kp is then the viscous level,
known to be zero from the drive's mode).

A dead time L between the sampled error and the force (a bus cycle) turns the relay's first
harmonic by exp(-j w L); :func:`identify_relay` takes it out when told L (``delay_s``).

The limit cycle's amplitude and frequency come from a least-squares sinusoid fit
(:func:`fit_sinusoid`): a fixed stage (the frequency from the spectrum's peak, then amplitude,
phase and offset linear in it), then a varying stage (amplitude, frequency, phase and offset
together, ``scipy.optimize.least_squares``), on whole periods after the start-up transient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize


@dataclass(frozen=True)
class RelayHeights:
    """One experiment's relay: ``h1`` on the error, ``h2`` on its integral (command units)."""

    h1: float
    h2: float

    def __post_init__(self) -> None:
        if not self.h1 > 0.0 or not self.h2 > 0.0:
            raise ValueError(f"relay heights h1 ({self.h1}) and h2 ({self.h2}) must be positive "
                             "(the book: a limit cycle needs h1 != 0 and h2 > f1)")


class TwoChannelRelay:
    """``u = h1 sgn(e) + h2 sgn(integral e)`` sampled every ``period_s`` (:meth:`step`).

    The integral is the rectangular sum of the errors (the discrete controller the book ran at
    1 ms); sgn(0) is taken as +1 so that a start at rest with zero error still switches.
    """

    def __init__(self, heights: RelayHeights, period_s: float) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s ({period_s}) must be positive")
        self.heights = heights
        self.period_s = period_s
        self.integral = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def step(self, error: float) -> float:
        self.integral += error * self.period_s
        h = self.heights
        return h.h1 * (1.0 if error >= 0.0 else -1.0) + h.h2 * (1.0 if self.integral >= 0.0 else -1.0)


@dataclass(frozen=True)
class SinusoidFit:
    """``y = offset + amplitude sin(omega t + phase)``; ``rms_residual`` of the fit."""

    amplitude: float
    omega_rad_s: float
    phase_rad: float
    offset: float
    rms_residual: float

    @property
    def frequency_hz(self) -> float:
        return self.omega_rad_s / (2.0 * math.pi)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.offset + self.amplitude * np.sin(self.omega_rad_s * np.asarray(t) + self.phase_rad)


def _linear_stage(t: np.ndarray, y: np.ndarray, omega: float) -> tuple[float, float, float]:
    phi = np.column_stack([np.sin(omega * t), np.cos(omega * t), np.ones_like(t)])
    (s, c, off), *_ = np.linalg.lstsq(phi, y, rcond=None)
    return float(math.hypot(s, c)), float(math.atan2(c, s)), float(off)


def fit_sinusoid(t_s: np.ndarray, y: np.ndarray) -> SinusoidFit:
    """Least-squares sinusoid through samples ``y`` at times ``t_s`` (see the module docstring)."""
    t = np.asarray(t_s, float)
    y = np.asarray(y, float)
    if t.shape != y.shape or len(t) < 8:
        raise ValueError(f"t_s and y must be equal-length records of at least 8 samples, got "
                         f"{t.shape} and {y.shape}")
    dt = float(np.mean(np.diff(t)))
    # fixed stage: the frequency of the spectrum's peak (zero-padded, parabolic interpolation)
    n = 8 * len(y)
    spec = np.abs(np.fft.rfft((y - np.mean(y)) * np.hanning(len(y)), n))
    k = int(np.argmax(spec[1:])) + 1
    if 1 <= k < len(spec) - 1:
        lo, mid, hi = spec[k - 1], spec[k], spec[k + 1]
        den = lo - 2.0 * mid + hi
        k_f = k + (0.5 * (lo - hi) / den if den != 0.0 else 0.0)
    else:
        k_f = float(k)
    omega0 = 2.0 * math.pi * k_f / (n * dt)
    amp0, phase0, off0 = _linear_stage(t, y, omega0)
    t0 = float(t[0])

    # varying stage: all four together (time from the record's start keeps the phase well posed)
    def residual(p: np.ndarray) -> np.ndarray:
        return p[3] + p[0] * np.sin(p[1] * (t - t0) + p[2]) - y

    start = np.array([amp0, omega0, phase0 + omega0 * t0, off0])
    fit = optimize.least_squares(residual, start, x_scale=np.array([max(amp0, 1e-12), omega0, 1.0,
                                                                    max(amp0, 1e-12)]),
                                 xtol=1e-12, ftol=1e-12)
    amp, omega, phase, off = (float(v) for v in fit.x)
    if amp < 0.0:
        amp, phase = -amp, phase + math.pi
    phase = phase - omega * t0  # back to absolute time
    phase = (phase + math.pi) % (2.0 * math.pi) - math.pi
    return SinusoidFit(amp, omega, phase, off, float(np.sqrt(np.mean(fit.fun**2))))


def whole_periods(t_s: np.ndarray, y: np.ndarray, settle_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The record after ``settle_s``, cut between the first and the last upward crossing of its
    mean: whole periods of the limit cycle (the fit is then unbiased by a partial period)."""
    t = np.asarray(t_s, float)
    y = np.asarray(y, float)
    sel = t >= t[0] + settle_s
    t, y = t[sel], y[sel]
    m = float(np.mean(y))
    up = np.nonzero((y[:-1] < m) & (y[1:] >= m))[0]
    if len(up) < 3:
        raise ValueError("no limit cycle: fewer than two whole periods after the transient "
                         "(is h2 above the Coulomb level? is the record long enough?)")
    return t[up[0]:up[-1] + 1], y[up[0]:up[-1] + 1]


@dataclass(frozen=True)
class RelayIdentification:
    """What two relay experiments give (command units; position units of the record).

    ``b_1``, ``b_2``: ``Tp / Kp`` (command per unit/s^2) from each experiment's real part;
    ``tp_s`` from experiment 1 as the book does (3.13); ``f1`` Coulomb (command), ``f2``
    viscous beyond 1/Kp (command per unit/s); ``kp`` the known static gain it used.
    """

    tp_s: float
    kp: float
    f1: float
    f2: float
    b_1: float
    b_2: float
    cycles: tuple[SinusoidFit, SinusoidFit]
    heights: tuple[RelayHeights, RelayHeights]


def inertia_from_cycle(h: RelayHeights, cycle: SinusoidFit) -> float:
    """``b = Tp/Kp = 4 h1 / (pi a w^2)``: the real part of the harmonic balance."""
    return 4.0 * h.h1 / (math.pi * cycle.amplitude * cycle.omega_rad_s**2)


def delayed_heights(h: RelayHeights, omega_rad_s: float, delay_s: float) -> RelayHeights:
    """The heights a relay delayed by ``delay_s`` acts with at ``omega_rad_s``: its first
    harmonic (4/(pi a))(h1 - j h2) turned by exp(-j w L), i.e. h1' = h1 cos(wL) - h2 sin(wL) on
    the error and h2' = h2 cos(wL) + h1 sin(wL) on its integral (the book's relay with delay,
    3.4-3.5, for the two-channel relay)."""
    c, s = math.cos(omega_rad_s * delay_s), math.sin(omega_rad_s * delay_s)
    return RelayHeights(h.h1 * c - h.h2 * s, h.h2 * c + h.h1 * s)


def identify_relay(heights: tuple[RelayHeights, RelayHeights],
                   cycles: tuple[SinusoidFit, SinusoidFit], kp: float,
                   delay_s: float = 0.0) -> RelayIdentification:
    """Tp, f1, f2 by the book's formulas (3.13) from two limit cycles with ``Kp`` known.

    ``kp = math.inf`` is an axis driven in force (cyclic torque): no electrical damping, Tp
    infinite, all viscous friction in f2. ``delay_s`` is the loop's dead time between the
    sampled error and the force (a bus cycle, the hold): at the cycles' frequencies it moves
    part of h1 into the integral channel (:func:`delayed_heights`), which the formulas then
    use; with the small h2 - f1 of a lightly damped axis that matters to f1 and f2.
    """
    if not kp > 0.0:
        raise ValueError(f"kp ({kp}) must be positive (math.inf: a force-driven axis)")
    if delay_s < 0.0:
        raise ValueError(f"delay_s ({delay_s}) must not be negative")
    given = heights
    heights = (delayed_heights(heights[0], cycles[0].omega_rad_s, delay_s),
               delayed_heights(heights[1], cycles[1].omega_rad_s, delay_s))
    (e1, e2), (c1, c2) = heights, cycles
    w1a1 = c1.omega_rad_s * c1.amplitude
    w2a2 = c2.omega_rad_s * c2.amplitude
    if math.isclose(w1a1, w2a2, rel_tol=1e-6):
        raise ValueError("the two experiments give the same a w: choose relay heights h2 further "
                         "apart (f1 is the intercept of h2 against a w)")
    b1 = inertia_from_cycle(e1, c1)
    b2 = inertia_from_cycle(e2, c2)
    tp = b1 * kp
    f1 = (w2a2 * e1.h2 - w1a1 * e2.h2) / (w2a2 - w1a1)
    lin = 0.0 if math.isinf(kp) else e2.h1 / (c2.omega_rad_s * tp)
    f2 = 4.0 / (math.pi * w2a2) * (e2.h2 - f1 - lin)
    return RelayIdentification(tp, kp, f1, f2, b1, b2, (c1, c2), given)
