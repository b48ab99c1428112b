"""The plant model a controller is designed on: an inertia with viscous damping, driven by current.

    J q'' + B q' = K_i i            q in the controller's unit (deg, rad or m), i in A

which is the transfer function ``q/i = gain / (s (T s + 1))`` with ``gain = K_i / B``
(unit/s per A) and ``T = J / B`` (s); in state space, x = (q, q')::

    x' = [[0, 1], [0, -a]] x + [0, b]^T i,      a = B / J (1/s),  b = K_i / J (unit/s^2 per A)

The identified fin actuator (thesis 3.11-3.14) is ``281.6 / (0.02092 s^2 + s)`` deg/A, or in
its physical form J_F = 5.79e-4 N m s^2/deg, B_F = 0.0277 N m s/deg, N K_t = 7.8 N m/A. The
two forms agree to four digits (7.8 / 0.0277 = 281.59, 5.79e-4 / 0.0277 = 0.020903), and
the thesis designed its state feedback on the physical form (b = 13 471.5) and its PID on the
transfer function (b = 281.6 / 0.02092 = 13 460.8): the published gains come out of each
form to their last digit, so a model remembers which form it was given.

Sampling: :meth:`zoh` is the exact zero-order-hold discretisation (scipy's
``cont2discrete``), the plant as a digital controller sees it from one sample to the next.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal


@dataclass(frozen=True)
class InertiaModel:
    """``J q'' + B q' = K_i i`` (see the module docstring), in the controller's unit.

    Attributes:
        inertia: J, torque (or force) s^2 per unit (N m s^2/deg for the fin).
        damping: B, torque (or force) s per unit (N m s/deg).
        current_gain: K_i, torque (or force) per A at the joint (N m/A: N K_t for the fin).
    """

    inertia: float
    damping: float
    current_gain: float

    def __post_init__(self) -> None:
        for name in ("inertia", "damping", "current_gain"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"InertiaModel.{name} must be positive, got {getattr(self, name)}")

    @classmethod
    def from_transfer_function(cls, gain_per_s_a: float, time_constant_s: float) -> InertiaModel:
        """From ``gain / (s (T s + 1))``; the torque scale is arbitrary (K_i = 1)."""
        if not gain_per_s_a > 0.0 or not time_constant_s > 0.0:
            raise ValueError(f"gain ({gain_per_s_a}) and time constant ({time_constant_s}) must "
                             "be positive")
        damping = 1.0 / gain_per_s_a
        return cls(inertia=time_constant_s * damping, damping=damping, current_gain=1.0)

    @property
    def a_1_s(self) -> float:
        """B / J, the open-loop pole at -a (1/s)."""
        return self.damping / self.inertia

    @property
    def b(self) -> float:
        """K_i / J, unit/s^2 per A."""
        return self.current_gain / self.inertia

    @property
    def gain_per_s_a(self) -> float:
        """K_i / B: the steady velocity per ampere, unit/s per A."""
        return self.current_gain / self.damping

    @property
    def time_constant_s(self) -> float:
        return self.inertia / self.damping

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) for x = (q, q')."""
        return (np.array([[0.0, 1.0], [0.0, -self.a_1_s]]), np.array([[0.0], [self.b]]))

    def zoh(self, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(Phi, Gamma) of the zero-order-hold discretisation at ``period_s``."""
        a, b = self.state_space()
        phi, gamma, *_ = signal.cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), period_s,
                                              method="zoh")
        return phi, gamma

    def zoh_transfer(self, period_s: float, delay_cycles: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """q(z)/i(z) of the sampled plant (polynomials in z, highest power first), with
        ``delay_cycles`` whole samples of transport delay (z^-d).

        In closed form (the fits and the filter search evaluate it hundreds of times; a test
        checks it against scipy's ``cont2discrete``): with alpha = exp(-h/T)::

            gain [(h - T (1 - alpha)) z + (T (1 - alpha) - h alpha)] / ((z - 1)(z - alpha))
        """
        h, tau, k = period_s, self.time_constant_s, self.gain_per_s_a
        alpha = np.exp(-h / tau)
        num = k * np.array([h - tau * (1.0 - alpha), tau * (1.0 - alpha) - h * alpha])
        den = np.convolve([1.0, -1.0], [1.0, -alpha])
        return num, np.convolve(den, np.r_[1.0, np.zeros(delay_cycles)])
