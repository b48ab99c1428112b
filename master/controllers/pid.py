"""PID on the error, discretised by Tustin, with the smallest derivative filter that keeps the
sampled loop as fast as its design.

    C(s) = kp + ki / s + kd s / (T_f s + 1)

On the inertia model (:mod:`master.controllers.model`) a PID has the same closed-loop
polynomial as the I-PD (``s^3 + (a + b kd) s^2 + b kp s + b ki``), so :func:`place_pid`
gives its gains from the same poles (:func:`master.controllers.state_feedback.place_ipd`);
the two loops differ in their zeros. The thesis's Kp = 7.3547, Ki = 601.7472, Kd = 0.0321
are -150 +/- 150j and -180 placed on the transfer-function form 281.6 / (0.02092 s^2 + s).

Tustin (s -> (2/T)(z - 1)/(z + 1)) of the unfiltered PID at T = 1 ms is the thesis's
``(71.87 z^2 - 127.8 z + 57.16) / (z^2 - 1)``: a pole at z = -1, the pure derivative, and
on the zero-order-hold plant a closed-loop pole at |z| = 1.0044, a slowly growing 500 Hz
oscillation. A first-order derivative filter moves the Tustin derivative's pole to
``-(T - 2 T_f) / (T + 2 T_f)``; :func:`smallest_derivative_filter` finds the smallest
``T_f`` for which every closed-loop pole of the sampled loop lies within a given radius.
The default radius is the design's own (:func:`master.controllers.state_feedback.
design_radius`: the slowest designed pole, sampled), so the filter's mode decays at least
as fast as the loop it serves; radius 1 is bare stability.

The discrete controller (:class:`PidController`) is the parallel form, each term by Tustin
(the sum is Tustin of the sum: the map is linear), the integral held while the output is
clamped and the error pushes further in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from master.controllers.model import InertiaModel
from master.controllers.state_feedback import place_ipd


@dataclass(frozen=True)
class PidGains:
    """kp (A/unit), ki (A/(unit s)), kd (A s/unit)."""

    kp: float
    ki: float
    kd: float


def place_pid(model: InertiaModel, poles: Sequence[complex]) -> PidGains:
    """The PID whose closed loop on ``model`` has the three ``poles``."""
    g = place_ipd(model, poles)
    return PidGains(kp=g.k1, ki=g.ki, kd=g.k2)


def tustin_pid(gains: PidGains, filter_s: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """C(z) = num/den (highest power of z first, den monic) by Tustin at ``period_s``.

    Written out term by term (scipy's ``signal.bilinear`` of C(s) gives the same, which a test
    checks; the filter search evaluates this hundreds of times)::

        kp + ki (T/2)(z + 1)/(z - 1) + 2 kd (z - 1)/(c z - d),   c = 2 T_f + T, d = 2 T_f - T

    over the common denominator (z - 1)(c z - d).
    """
    kp, ki, kd, t = gains.kp, gains.ki, gains.kd, period_s
    c, d = 2.0 * filter_s + t, 2.0 * filter_s - t
    zm1, zp1, filt = np.array([1.0, -1.0]), np.array([1.0, 1.0]), np.array([c, -d])
    num = (kp * np.polymul(zm1, filt) + 0.5 * ki * t * np.polymul(zp1, filt)
           + 2.0 * kd * np.polymul(zm1, zm1))
    den = np.polymul(zm1, filt)
    return num / den[0], den / den[0]


def closed_loop_poles(gains: PidGains, filter_s: float, model: InertiaModel, period_s: float,
                      delay_cycles: int = 0, *,
                      plant: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Poles of the Tustin PID around the zero-order-hold plant with ``delay_cycles`` delay
    (``plant``: that plant's (num, den) in z, if computed already)."""
    nc, dc = tustin_pid(gains, filter_s, period_s)
    npl, dpl = plant if plant is not None else model.zoh_transfer(period_s, delay_cycles)
    return np.roots(np.polyadd(np.polymul(dc, dpl), np.polymul(nc, npl)))


def spectral_radius(gains: PidGains, filter_s: float, model: InertiaModel, period_s: float,
                    delay_cycles: int = 0, *,
                    plant: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    return float(np.max(np.abs(closed_loop_poles(gains, filter_s, model, period_s, delay_cycles,
                                                 plant=plant))))


def smallest_derivative_filter(gains: PidGains, model: InertiaModel, period_s: float, *,
                               delay_cycles: int = 0, radius: float = 1.0,
                               max_filter_s: float | None = None) -> float:
    """The smallest T_f >= 0 whose sampled loop has every pole strictly within ``radius``.

    The spectral radius first falls as T_f grows (the derivative's pole leaves -1), then rises
    (the filter's lag); the search scans a geometric grid up to ``max_filter_s`` (default ten
    periods) for the first T_f inside, then bisects the step before it to 1e-9 s.
    """
    plant = model.zoh_transfer(period_s, delay_cycles)

    def inside(tf: float) -> bool:
        return spectral_radius(gains, tf, model, period_s, delay_cycles, plant=plant) < radius

    if inside(0.0):
        return 0.0
    top = 10.0 * period_s if max_filter_s is None else max_filter_s
    grid = np.geomspace(1e-4 * period_s, top, 120)
    k = next((i for i, tf in enumerate(grid) if inside(float(tf))), None)
    if k is None:
        raise ValueError(f"no derivative filter up to {top} s brings every pole within radius "
                         f"{radius} (the PID gains do not suit this sampled plant)")
    lo, hi = (float(grid[k - 1]) if k > 0 else 0.0), float(grid[k])
    while hi - lo > 1e-9:
        mid = 0.5 * (lo + hi)
        if inside(mid):
            hi = mid
        else:
            lo = mid
    return hi


class PidController:
    """The discrete PID on the error (see the module docstring), one :meth:`step` per sample."""

    def __init__(self, gains: PidGains, filter_s: float, period_s: float, limit_a: float) -> None:
        if not period_s > 0.0 or not limit_a > 0.0 or filter_s < 0.0:
            raise ValueError(f"period_s ({period_s}) and limit_a ({limit_a}) must be positive, "
                             f"filter_s ({filter_s}) not negative")
        self.gains = gains
        self.filter_s = filter_s
        self.period_s = period_s
        self.limit_a = limit_a
        t = period_s
        self._d_pole = (2.0 * filter_s - t) / (2.0 * filter_s + t)
        self._d_gain = 2.0 / (2.0 * filter_s + t)
        self.reset(0.0)

    def reset(self, position: float) -> None:
        """At rest with no error and no current."""
        self._integral = 0.0
        self._derivative = 0.0
        self._previous_error = 0.0

    def step(self, reference: float, position: float, feedforward_a: float = 0.0) -> float:
        """The current for this sample; ``feedforward_a`` joins the law's current before the
        limit, and the anti-windup judges the sum."""
        g, t = self.gains, self.period_s
        e = reference - position
        de = e - self._previous_error
        self._derivative = self._d_pole * self._derivative + self._d_gain * de
        integral = self._integral + 0.5 * t * (e + self._previous_error)
        self._previous_error = e
        u = g.kp * e + g.ki * integral + g.kd * self._derivative + feedforward_a
        clamped = min(max(u, -self.limit_a), self.limit_a)
        if clamped == u or (u > 0.0) != (e > 0.0):
            self._integral = integral
        return clamped
