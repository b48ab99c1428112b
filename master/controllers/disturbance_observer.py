"""A disturbance observer on a nominal model ``Pn = Kp / (s (Tp s + 1))`` with a second-order
Q-filter (the book, 2.114-2.115; seed-machines.md 1.2 item 4).

Everything that makes the plant's output differ from the nominal model's response to the
command is, at the plant's input, one disturbance d (load, friction, ripple, model error)::

    d_hat = Q(s) [Pn(s)^-1 y - u],      Q(s) = f2 / (s^2 + f1 s + f2)    (f1 = 2 zeta wq, f2 = wq^2)

and the command is the controller's ``u_c - d_hat``. ``Q Pn^-1`` is proper (Q has the plant's
relative degree two), so the observer needs no derivative of the encoder beyond what Q
filters. Below Q's bandwidth the loop sees the nominal plant; above it the observer is off.

The sampled observer is Tustin of both filters (``scipy.signal.cont2discrete``,
``method="bilinear"``), run as direct-form difference equations; ``u`` is the command held over
the previous period (the observer's estimate for this sample cannot use the command it is
about to correct: that is the algebraic loop the one-sample shift breaks). Tustin's filters are
not the zero-order-hold plant's exact inverse: a step of the command itself reads as a brief
disturbance, a fifth of the step for about 5 ms with a 150 Hz Q on the book's stage
(tests/pmlm/test_controllers.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal


@dataclass(frozen=True)
class QFilter:
    """``wq^2 / (s^2 + 2 zeta wq s + wq^2)``: bandwidth ``frequency_hz``, damping ``zeta``."""

    frequency_hz: float
    damping_ratio: float = 0.7071

    def __post_init__(self) -> None:
        if not self.frequency_hz > 0.0 or not self.damping_ratio > 0.0:
            raise ValueError(f"Q-filter frequency_hz ({self.frequency_hz}) and damping_ratio "
                             f"({self.damping_ratio}) must be positive")

    @property
    def f1(self) -> float:
        return 2.0 * self.damping_ratio * 2.0 * math.pi * self.frequency_hz

    @property
    def f2(self) -> float:
        return (2.0 * math.pi * self.frequency_hz) ** 2


class _Filter:
    """A discrete transfer function ``num/den`` (z, highest power first), one sample per step."""

    def __init__(self, num: np.ndarray, den: np.ndarray) -> None:
        self.b = np.asarray(num, float) / den[0]
        self.a = np.asarray(den, float) / den[0]
        n = max(len(self.a), len(self.b))
        self.b = np.r_[np.zeros(n - len(self.b)), self.b]
        self.a = np.r_[np.zeros(n - len(self.a)), self.a]
        self.reset(0.0)

    def reset(self, value: float) -> None:
        n = len(self.a)
        # steady state for a constant input `value` with unit DC gain assumed away: start at rest
        self.x = np.zeros(n - 1)
        self.y = np.zeros(n - 1)
        self._settle(value)

    def _settle(self, value: float) -> None:
        self.x[:] = value
        dc = float(np.sum(self.b) / np.sum(self.a)) if np.sum(self.a) != 0.0 else 0.0
        self.y[:] = dc * value

    def step(self, u: float) -> float:
        y = float(self.b[0] * u + np.dot(self.b[1:], self.x) - np.dot(self.a[1:], self.y))
        if len(self.x):
            self.x = np.r_[u, self.x[:-1]]
            self.y = np.r_[y, self.y[:-1]]
        return y


class DisturbanceObserver:
    """The sampled observer (see the module docstring); :meth:`step` gives ``d_hat`` in command
    units from this sample's position and the command held over the last period."""

    def __init__(self, kp: float, tp_s: float, q: QFilter, period_s: float) -> None:
        if not kp > 0.0 or not tp_s > 0.0 or not period_s > 0.0:
            raise ValueError(f"kp ({kp}), tp_s ({tp_s}) and period_s ({period_s}) must be positive")
        self.kp, self.tp_s, self.q, self.period_s = kp, tp_s, q, period_s
        # Q Pn^-1 = f2 (Tp s^2 + s) / (Kp (s^2 + f1 s + f2)); Q = f2 / (s^2 + f1 s + f2)
        den = [1.0, q.f1, q.f2]
        qinv = signal.cont2discrete(([q.f2 * tp_s / kp, q.f2 / kp, 0.0], den), period_s,
                                    method="bilinear")
        qu = signal.cont2discrete(([q.f2], den), period_s, method="bilinear")
        self._on_y = _Filter(np.ravel(qinv[0]), np.ravel(qinv[1]))
        self._on_u = _Filter(np.ravel(qu[0]), np.ravel(qu[1]))
        self.estimate = 0.0

    def reset(self, position: float) -> None:
        """At rest at ``position`` with no command and no disturbance."""
        self._on_y.reset(position)
        self._on_u.reset(0.0)
        self.estimate = 0.0

    def step(self, position: float, last_command: float) -> float:
        self.estimate = self._on_y.step(position) - self._on_u.step(last_command)
        return self.estimate
