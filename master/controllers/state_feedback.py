"""State feedback with an integral outer loop (I-PD), its gains placed from the model's poles.

The law (thesis 4.58-4.66), on x = (q, q') of :class:`master.controllers.model.InertiaModel`::

    i = -k1 q - k2 q' + k_i * integral(r - q) dt,        k_i = N_bar * H

P and D act on the measurement, I on the error: a reference step enters only through the
integrator, so the current stays small (the "I-PD" structure). With the integrator state z
(z' = r - q) the augmented system is::

    [q, q', z]' = [[0, 1, 0], [0, -a, 0], [-1, 0, 0]] [q, q', z] + [0, b, 0]^T i + [0, 0, 1]^T r

and ``i = -[k1, k2, -k_i] [q, q', z]`` places its three poles: scipy's
``signal.place_poles`` does it (any pole set, not only the thesis's). The closed loop is
``b k_i / (s^3 + (a + b k2) s^2 + b k1 s + b k_i)``; for -150 +/- 150j and -180 on the
physical-form model (b = 13 471.5, a = 47.84) that is ``8.1e6 / (s^3 + 480 s^2 + 99000 s
+ 8.1e6)`` and K = [7.3488, 0.0321], k_i = 601.27. The thesis writes k_i as N_bar H with
N_bar = k1 = 7.3488 (the reference gain of its plain state feedback, 4.39-4.56), so
H = k_i / k1 = 8.1e6 / 99000 = 81.8182 (the published 81.8187 divides by the rounded 7.3488).

The discrete controller (:class:`IpdController`) runs once per bus cycle: the integral by
forward Euler, the velocity by the backward difference of the measured position (what a
1 kHz loop on an encoder has), and the integral stops while the output is clamped and the
error would drive it further in (conditional integration, against wind-up).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import signal

from master.controllers.model import InertiaModel


@dataclass(frozen=True)
class IpdGains:
    """k1 (A/unit), k2 (A s/unit), k_i (A/(unit s)); ``n_bar`` = k1 and ``h`` = k_i / n_bar
    are the thesis's names for the integral gain's factors."""

    k1: float
    k2: float
    ki: float

    @property
    def n_bar(self) -> float:
        return self.k1

    @property
    def h(self) -> float:
        return self.ki / self.k1


def check_poles(poles: Sequence[complex], order: int) -> np.ndarray:
    """``order`` poles in the open left half plane, complex ones in conjugate pairs."""
    p = np.asarray(list(poles), dtype=complex)
    if p.shape != (order,):
        raise ValueError(f"{order} poles are needed, got {len(p)}")
    if not np.all(p.real < 0.0):
        raise ValueError(f"every pole must have a negative real part, got {list(p)}")
    if not np.allclose(np.sort_complex(p), np.sort_complex(p.conj())):
        raise ValueError(f"complex poles must come in conjugate pairs, got {list(p)}")
    return p


def place_ipd(model: InertiaModel, poles: Sequence[complex]) -> IpdGains:
    """I-PD gains that place the augmented loop's three poles (scipy ``place_poles``)."""
    p = check_poles(poles, 3)
    a = np.array([[0.0, 1.0, 0.0], [0.0, -model.a_1_s, 0.0], [-1.0, 0.0, 0.0]])
    b = np.array([[0.0], [model.b], [0.0]])
    k = signal.place_poles(a, b, p).gain_matrix[0]
    return IpdGains(k1=float(k[0]), k2=float(k[1]), ki=float(-k[2]))


def design_radius(poles: Sequence[complex], period_s: float) -> float:
    """The largest |z| = exp(Re(p) T) of the poles sampled at ``period_s``: how fast the
    slowest designed pole decays per sample."""
    return max(math.exp(complex(p).real * period_s) for p in poles)


class IpdController:
    """The discrete I-PD law, one :meth:`step` per sample (see the module docstring)."""

    def __init__(self, gains: IpdGains, period_s: float, limit_a: float) -> None:
        if not period_s > 0.0 or not limit_a > 0.0:
            raise ValueError(f"period_s ({period_s}) and limit_a ({limit_a}) must be positive")
        self.gains = gains
        self.period_s = period_s
        self.limit_a = limit_a
        self.reset(0.0)

    def reset(self, position: float) -> None:
        """At rest at ``position``, no current (a bumpless start from standstill)."""
        self._integral = position * self.gains.k1 / self.gains.ki  # k_i z = k1 q: i = 0
        self._previous = position

    def step(self, reference: float, position: float, feedforward_a: float = 0.0) -> float:
        """The current for this sample; ``feedforward_a`` (a learned table's entry) joins the
        law's current before the limit, and the anti-windup judges the sum: what the motor
        gets."""
        g, t = self.gains, self.period_s
        velocity = (position - self._previous) / t
        self._previous = position
        u = g.ki * self._integral - g.k1 * position - g.k2 * velocity + feedforward_a
        error = reference - position
        clamped = min(max(u, -self.limit_a), self.limit_a)
        if clamped == u or (u > 0.0) != (error > 0.0):
            self._integral += t * error
        return clamped
