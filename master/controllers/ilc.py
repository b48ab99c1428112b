"""Iterative learning control across repetitions of one move (the book, section 2.2.8; the SCARA
report's off-line ILC, seed-machines.md 1.2 item 6 and 3.2).

Between trials the learned feed-forward ``u_f`` is updated from the last trial's error
(reference - position, sampled) and added to the feedback's command in the next. The book's
update is ``u_f,i+1(t) = u_f,i(t) + Q(t) e_i(t + 1)`` with the output e = C xi: with the
axis's position and velocity errors as the output, the learning matrix is a proportional and
a derivative gain, the derivative the one that sees the command at t first (D-type)::

    u_f,i+1(t) = Qf[ u_f,i(t) + gamma (kp e_i(t + 1) + kd (e_i(t + 1) - e_i(t)) / h
                                       + ki h sum_{tau <= t} e_i(tau + 1)) ]

The book's convergence condition, ``rho = sup |I - Q C B| < 1`` (2.151-2.153), is on the
first Markov parameter; on a loop closed by a feedback C(s) it does not bound the transient
growth across trials (the sampled plant's first Markov parameter h^2/(2b) would allow a gain
tens of times the feedback's, which diverges within a few trials). The gains here are the
feedback's own PID, scaled by ``gamma`` (``ki`` 0: the PD alone, slower below the loop's
integral corner): the error's trial-to-trial factor is then ``1 - gamma L PS`` with
``L PS = C PS = T``, the complementary sensitivity, so that
``0 < gamma <= 1`` contracts wherever T is near 1 (the loop's bandwidth) and leaves the rest
to the filter.

``Qf`` is the SCARA report's robustness filter (6.9): a zero-phase Butterworth low-pass
(``scipy.signal.filtfilt``, squared magnitude) keeping the learning from accumulating what it
cannot repeat (the encoder's quantisation, the band above the loop's bandwidth). The whole
trial is known between trials, so the non-causal filter and e(t + 1) are both available.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal


@dataclass(frozen=True)
class DTypeIlc:
    """``kp`` and ``kd`` (command per unit, command s per unit: the feedback's), ``gamma``, the
    Q-filter's cut-off ``q_cutoff_hz`` (None: Qf = 1) and order, at sampling ``period_s``."""

    kp: float
    kd: float
    period_s: float
    gamma: float = 1.0
    q_cutoff_hz: float | None = None
    q_order: int = 2
    ki: float = 0.0

    def __post_init__(self) -> None:
        if self.ki < 0.0:
            raise ValueError(f"ki ({self.ki}) must not be negative")
        if self.kp < 0.0 or not self.kd > 0.0 or not self.period_s > 0.0:
            raise ValueError(f"kp ({self.kp}) must not be negative, kd ({self.kd}) and period_s "
                             f"({self.period_s}) must be positive (D-type: the derivative term "
                             "is the learning)")
        if not 0.0 < self.gamma < 2.0:
            raise ValueError(f"gamma ({self.gamma}) must lie in (0, 2)")
        if self.q_cutoff_hz is not None and not 0.0 < self.q_cutoff_hz < 0.5 / self.period_s:
            raise ValueError(f"q_cutoff_hz ({self.q_cutoff_hz}) must lie between 0 and the "
                             f"Nyquist frequency {0.5 / self.period_s:g} Hz")

    def update(self, feedforward: np.ndarray, error: np.ndarray) -> np.ndarray:
        """The next trial's feed-forward from this trial's (same length, one per sample)."""
        uf = np.asarray(feedforward, float)
        e = np.asarray(error, float)
        if uf.shape != e.shape or uf.ndim != 1 or len(uf) < 2:
            raise ValueError(f"feedforward {uf.shape} and error {e.shape} must be equal 1-D "
                             "records of two samples or more")
        ahead = np.r_[e[1:], e[-1]]  # e(t + 1); the last sample repeats (nothing after it)
        step = self.kp * ahead + self.kd * (ahead - e) / self.period_s
        if self.ki:
            step = step + self.ki * np.cumsum(ahead) * self.period_s
        nxt = uf + self.gamma * step
        if self.q_cutoff_hz is None:
            return nxt
        bq, aq = signal.butter(self.q_order, self.q_cutoff_hz * 2.0 * self.period_s)
        return np.asarray(signal.filtfilt(bq, aq, nxt), float)
