"""Relative errors between a measured and a simulated experiment, as in the EMPS benchmark.

Position is low-passed with a zero-phase 4th-order Butterworth at 100 Hz (``filtfilt``) and
differentiated by central differences, for the measured and the simulated position alike, as
the EMPS reference does for its IDIM-LS and its simulation figures. The force error is the
relative error on the applied voltage (simulated total voltage vs measured ``vir``), the same
as on ``gtau * vir`` since ``gtau`` is a constant.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, filtfilt

FILTER_ORDER = 4
FILTER_CUTOFF_HZ = 100.0


def relerr(y: np.ndarray, yhat: np.ndarray, weight: np.ndarray | None = None) -> float:
    """100 * ||w (y - yhat)|| / ||w y||, in percent (w = 1 without ``weight``)."""
    if weight is not None:
        y = np.asarray(y) * weight
        yhat = np.asarray(yhat) * weight
    den = float(np.linalg.norm(y))
    return 100.0 * float(np.linalg.norm(np.asarray(y) - np.asarray(yhat))) / (den if den > 0 else 1.0)


def lowpass(q: np.ndarray, ts: float, cutoff_hz: float = FILTER_CUTOFF_HZ) -> np.ndarray:
    wn = min(cutoff_hz * 2.0 * ts, 0.99)
    b, a = butter(FILTER_ORDER, wn)
    return filtfilt(b, a, q)


def central_diff(x: np.ndarray, ts: float) -> np.ndarray:
    """(x[k+1] - x[k-1]) / (2 Ts); one-sided at the ends."""
    return np.gradient(x, ts)


def kinematics(q: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Filtered position, velocity and acceleration (m, m/s, m/s^2)."""
    qf = lowpass(q, ts)
    dq = central_diff(qf, ts)
    ddq = central_diff(dq, ts)
    return qf, dq, ddq


def relative_errors(
    qm: np.ndarray, vir: np.ndarray, q_sim: np.ndarray, u_sim: np.ndarray, ts: float,
    u_weight: np.ndarray | None = None,
) -> dict[str, float]:
    """Keys q, v, a, u: relative errors in percent (``u`` weighted by ``u_weight``)."""
    qf, dq, ddq = kinematics(qm, ts)
    qfs, dqs, ddqs = kinematics(q_sim, ts)
    return {
        "q": relerr(qf, qfs),
        "v": relerr(dq, dqs),
        "a": relerr(ddq, ddqs),
        "u": relerr(vir, u_sim, u_weight),
    }
