"""Identify an axis as ``gain / (s (T s + 1))`` from a current excitation and its sampled response.

The excitation (:func:`prbs_current`) is a maximum-length pseudo-random binary sequence
(scipy's ``max_len_seq``: a linear feedback shift register of ``register_bits``), each bit held
for ``clock_cycles`` bus cycles, of +/- ``amplitude_a``: flat power up to about
0.44 / (bit time), zero mean to within one bit, so an integrating plant does not run away.

The fit (:func:`identify_inertia`), on the samples ``u[k]`` (the current the master sent in
cycle k) and ``y[k]`` (the position the drive returned in cycle k):

1. an equation-error least-squares start: the position increments ``w[k] = y[k] - y[k-1]``
   of the zero-order-hold model obey ``w[k] = alpha w[k-1] + b1 u[k-1-d] + b2 u[k-2-d]``,
   alpha = exp(-T_s/T), linear in (alpha, b1, b2) (``numpy.linalg.lstsq``);
2. the output-error refinement: (gain, T) minimise the squared difference between ``y`` and
   the model's simulated response to ``u`` (``scipy.optimize.least_squares``, the simulation
   by ``scipy.signal.lfilter`` of the exact ZOH transfer function). Equation error alone is
   biased by the encoder's quantisation in the regressors (errors in variables); the output
   error is not, quantisation being noise on y only;
3. the transport delay ``d`` (whole cycles) is the one of 0..``max_delay_cycles`` that fits
   best: on the bus a current sent after SYNC k acts from SYNC k+1, so y[k+2] is the first
   sample it moves (d = 1 beyond the hold).

The fit quality is the variance accounted for, ``VAF = 100 (1 - var(y - y_hat) / var(y))`` %
(the thesis's measure for its Box-Jenkins models).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

from master.controllers.model import InertiaModel


def prbs_current(register_bits: int, clock_cycles: int, amplitude_a: float) -> np.ndarray:
    """The maximum-length PRBS of ``register_bits``, each bit ``clock_cycles`` samples long,
    scaled to +/- ``amplitude_a`` (length ``(2**register_bits - 1) * clock_cycles``)."""
    if not 2 <= register_bits <= 24 or clock_cycles < 1 or not amplitude_a > 0.0:
        raise ValueError(f"PRBS: register_bits {register_bits} (2..24), clock_cycles "
                         f"{clock_cycles} (>= 1), amplitude_a {amplitude_a} (> 0)")
    bits = signal.max_len_seq(register_bits)[0].astype(float)
    return np.repeat(amplitude_a * (2.0 * bits - 1.0), clock_cycles)


@dataclass(frozen=True)
class IdentifiedModel:
    """gain (unit/s per A), time constant (s), delay (samples), VAF (%) of the fit."""

    gain_per_s_a: float
    time_constant_s: float
    delay_cycles: int
    vaf_pct: float
    period_s: float

    @property
    def model(self) -> InertiaModel:
        return InertiaModel.from_transfer_function(self.gain_per_s_a, self.time_constant_s)


def simulate(model: InertiaModel, u: np.ndarray, period_s: float, delay_cycles: int,
             y0: float = 0.0) -> np.ndarray:
    """The sampled response from rest at ``y0``: u[k] is held from sample k+d to k+d+1, so
    y[k+d+1] is the first sample it moves."""
    num, den = model.zoh_transfer(period_s)
    # y(z) = z^-d num/den u(z); num/den is strictly proper (one sample of hold)
    shifted = np.r_[np.zeros(delay_cycles), u][: len(u)]
    b = np.r_[np.zeros(len(den) - len(num)), num]
    return y0 + signal.lfilter(b, den, shifted)


def _arx_start(u: np.ndarray, y: np.ndarray, period_s: float, d: int) -> tuple[float, float]:
    w = np.diff(y)
    k = np.arange(2 + d, len(w))
    phi = np.column_stack([w[k - 1], u[k - 1 - d], u[k - 2 - d]])
    (alpha, b1, b2), *_ = np.linalg.lstsq(phi, w[k], rcond=None)
    alpha = float(np.clip(alpha, 1e-3, 1.0 - 1e-6))
    tau = -period_s / np.log(alpha)
    # the ZOH model's increments: w = gain T_s u at low frequency; b1 + b2 = gain T_s (1 - alpha)
    gain = float(b1 + b2) / (period_s * (1.0 - alpha))
    return (gain if gain > 0.0 else 1.0), tau


def identify_inertia(u: np.ndarray, y: np.ndarray, period_s: float, *,
                     max_delay_cycles: int = 3) -> IdentifiedModel:
    """Fit ``gain / (s (T s + 1))`` to a response ``y`` (from rest) to the current ``u``."""
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    if u.shape != y.shape or len(u) < 20:
        raise ValueError(f"u and y must be equal-length records of at least 20 samples, got "
                         f"{u.shape} and {y.shape}")
    y0 = float(y[0])
    best: tuple[float, IdentifiedModel] | None = None
    for d in range(max_delay_cycles + 1):
        gain0, tau0 = _arx_start(u, y, period_s, d)

        def residual(theta: np.ndarray, d: int = d) -> np.ndarray:
            m = InertiaModel.from_transfer_function(float(np.exp(theta[0])), float(np.exp(theta[1])))
            return simulate(m, u, period_s, d, y0) - y

        fit = optimize.least_squares(residual, np.log([gain0, max(tau0, 2.0 * period_s)]),
                                     x_scale=1.0, xtol=1e-12, ftol=1e-12)
        cost = float(np.sum(fit.fun**2))
        vaf = 100.0 * (1.0 - np.var(fit.fun) / np.var(y))
        found = IdentifiedModel(float(np.exp(fit.x[0])), float(np.exp(fit.x[1])), d, float(vaf),
                                period_s)
        if best is None or cost < best[0]:
            best = (cost, found)
    assert best is not None
    return best[1]
