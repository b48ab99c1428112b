"""Input shaping: ZV and ZVD shapers applied causally to the cyclic set-point stream.

A shaper is a train of impulses ``A_i`` at times ``t_i``; the shaped set-point is
``y(t) = sum_i A_i x(t - t_i)``. For a mode of frequency ``f`` and damping ratio ``zeta``,
with damped period ``T_d = 1 / (f sqrt(1 - zeta^2))`` and ``K = exp(-zeta pi / sqrt(1 - zeta^2))``:

- ZV: ``A = [1, K] / (1 + K)`` at ``t = [0, T_d/2]``: zero residual vibration at ``f``;
- ZVD: ``A = [1, 2K, K] / (1 + K)^2`` at ``t = [0, T_d/2, T_d]``: also zero derivative of the
  residual with respect to frequency, so it tolerates a wrong ``f`` far better, at the price
  of twice the delay.

The amplitudes sum to 1, so the shaped set-point ends where the unshaped one does; the move
takes ``t_last`` longer (the added move time).

:class:`CausalShaper` runs at the control period on a ring buffer of past set-points. The
impulse delays are in general not whole cycles (T_d/2 of a 9.2 Hz mode is 54.4 ms), so the
delayed sample is interpolated linearly between its two neighbours, the same first-order hold
a CSP drive applies between set-points. The shaper is linear, so position, velocity and
acceleration shaped by the same impulses stay consistent with each other, up to that
interpolation (shape all three: :meth:`CausalShaper.step_setpoint`).

scipy has no input-shaper design, and the causal streaming form with fractional delays is a
few lines, so it is written here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from master.trajectory import MultiAxisMove, Setpoint

#: Residual-vibration benchmark defaults (the gantry beam's first mode).
MODE_FREQUENCY_HZ = 9.2
MODE_DAMPING_RATIO = 0.02


@dataclass(frozen=True)
class InputShaper:
    """An impulse sequence; ``amplitudes`` sum to 1, ``times_s`` start at 0 and increase."""

    name: str
    amplitudes: tuple[float, ...]
    times_s: tuple[float, ...]
    frequency_hz: float
    damping_ratio: float

    @property
    def duration_s(self) -> float:
        """The time the shaper adds to a move (its last impulse)."""
        return self.times_s[-1]

    def added_cycles(self, cycle_s: float) -> int:
        """Control cycles the shaped stream needs after the unshaped one has ended."""
        return math.ceil(self.duration_s / cycle_s - 1e-9)

    def shape(self, samples: np.ndarray, cycle_s: float) -> np.ndarray:
        """Shape a whole sampled stream (time along axis 0), extended by the added cycles.

        The stream is assumed at rest at its first value before it starts, and holds its last
        value after it ends; the result is what :class:`CausalShaper` yields sample by sample.
        """
        x = np.asarray(samples, dtype=float)
        tail = np.repeat(x[-1:], self.added_cycles(cycle_s), axis=0)
        x = np.concatenate([x, tail], axis=0)
        shaper = CausalShaper(self, cycle_s, initial=x[0])
        return np.stack([shaper.step(xk) for xk in x])


def _damped_period_and_k(frequency_hz: float, damping_ratio: float) -> tuple[float, float]:
    if not frequency_hz > 0.0:
        raise ValueError(f"shaper frequency must be positive, got {frequency_hz} Hz")
    if not 0.0 <= damping_ratio < 1.0:
        raise ValueError(f"shaper damping ratio must be in [0, 1), got {damping_ratio}")
    root = math.sqrt(1.0 - damping_ratio**2)
    period = 1.0 / (frequency_hz * root)
    k = math.exp(-damping_ratio * math.pi / root)
    return period, k


def zv_shaper(frequency_hz: float, damping_ratio: float = 0.0) -> InputShaper:
    """Zero-vibration shaper: two impulses, half a damped period apart."""
    period, k = _damped_period_and_k(frequency_hz, damping_ratio)
    return InputShaper("ZV", (1.0 / (1.0 + k), k / (1.0 + k)), (0.0, period / 2.0),
                       frequency_hz, damping_ratio)


def zvd_shaper(frequency_hz: float, damping_ratio: float = 0.0) -> InputShaper:
    """Zero-vibration-and-derivative shaper: three impulses over one damped period."""
    period, k = _damped_period_and_k(frequency_hz, damping_ratio)
    norm = (1.0 + k) ** 2
    return InputShaper("ZVD", (1.0 / norm, 2.0 * k / norm, k * k / norm),
                       (0.0, period / 2.0, period), frequency_hz, damping_ratio)


SHAPERS = {"zv": zv_shaper, "zvd": zvd_shaper}


def make_shaper(kind: str, frequency_hz: float, damping_ratio: float = 0.0) -> InputShaper:
    """``kind`` is ``"zv"`` or ``"zvd"`` (case-insensitive)."""
    try:
        design = SHAPERS[kind.lower()]
    except KeyError:
        raise ValueError(f"unknown input shaper {kind!r}; known: {', '.join(SHAPERS)}") from None
    return design(frequency_hz, damping_ratio)


class CausalShaper:
    """The shaper as a per-cycle filter: ``step(x_k) -> y_k``, one call per control cycle.

    ``x_k`` may be a scalar or an array (several axes, or position/velocity/acceleration at
    once); the history before the first call is ``initial`` (at rest there).
    """

    def __init__(self, shaper: InputShaper, cycle_s: float, initial: float | np.ndarray = 0.0) -> None:
        if not cycle_s > 0.0:
            raise ValueError(f"cycle_s must be positive, got {cycle_s}")
        self.shaper = shaper
        self.cycle_s = float(cycle_s)
        taps: list[tuple[int, float, float]] = []  # (whole-cycle delay n, weight at n, at n+1)
        for amp, tau in zip(shaper.amplitudes, shaper.times_s, strict=True):
            d = tau / self.cycle_s
            n = math.floor(d + 1e-9)
            frac = max(d - n, 0.0)
            taps.append((n, amp * (1.0 - frac), amp * frac))
        self._taps = taps
        self._length = max(n for n, _, _ in taps) + 2
        self.reset(initial)

    def reset(self, value: float | np.ndarray = 0.0) -> None:
        """Refill the history with ``value`` (an axis at rest there)."""
        v = np.asarray(value, dtype=float)
        self._k = 0
        if v.ndim == 0:
            # One axis's position, every cycle (at 16 kHz on the up-axis): a list of floats, as
            # numpy's per-element overhead on a 0-d array is most of a cycle's filtering there.
            # The same products and sums in the same order, so bit for bit the array's result.
            self._history: list[float] | None = [float(v)] * self._length
            self._buffer = np.empty(0)
            return
        self._history = None
        self._buffer = np.repeat(v[np.newaxis, ...], self._length, axis=0)

    def step(self, x: float | np.ndarray) -> np.ndarray:
        """Push this cycle's set-point, return the shaped one."""
        if self._history is not None:
            return np.asarray(self.step_scalar(float(x)))
        length = self._length
        self._k = (self._k + 1) % length
        self._buffer[self._k] = x
        y = np.zeros_like(self._buffer[0])
        for n, w0, w1 in self._taps:
            y = y + w0 * self._buffer[(self._k - n) % length]
            if w1 != 0.0:
                y = y + w1 * self._buffer[(self._k - n - 1) % length]
        return y

    def step_scalar(self, x: float) -> float:
        """:meth:`step` for a shaper made with a scalar ``initial``: a float in, a float out."""
        history = self._history
        if history is None:
            raise TypeError("step_scalar needs a shaper made with a scalar initial value")
        length = self._length
        k = self._k = (self._k + 1) % length
        history[k] = x
        y = 0.0
        for n, w0, w1 in self._taps:
            y = y + w0 * history[(k - n) % length]
            if w1 != 0.0:
                y = y + w1 * history[(k - n - 1) % length]
        return y

    def step_setpoint(self, sp: Setpoint) -> Setpoint:
        """Shape one axis's set-point (position, velocity, acceleration, jerk alike).

        The shaper must have been made with a 4-vector ``initial`` (e.g. ``[x0, 0, 0, 0]``).
        """
        y = self.step(np.array([sp.position_m, sp.velocity_m_s, sp.acceleration_m_s2,
                                sp.jerk_m_s3]))
        return Setpoint(float(y[0]), float(y[1]), float(y[2]), float(y[3]))


# --- residual vibration of a second-order mode ---------------------------------------------


def mode_system(frequency_hz: float, damping_ratio: float) -> signal.StateSpace:
    """A load on a spring/damper behind the commanded position (base excitation).

    ``y'' + 2 zeta w (y' - r') + w^2 (y - r) = 0``, i.e.
    ``Y/R = (2 zeta w s + w^2) / (s^2 + 2 zeta w s + w^2)``: a tool on a flexible beam
    following the axis set-point ``r``.
    """
    w = 2.0 * math.pi * frequency_hz
    return signal.StateSpace(*signal.tf2ss([2.0 * damping_ratio * w, w * w],
                                           [1.0, 2.0 * damping_ratio * w, w * w]))


def residual_vibration(reference_m: np.ndarray, cycle_s: float, frequency_hz: float,
                       damping_ratio: float) -> float:
    """Amplitude (m) of the free vibration left at the end of ``reference_m``.

    The mode is simulated exactly for a reference interpolated linearly between samples
    (``scipy.signal.lsim`` with ``interp=True``, a first-order hold). At the last sample, with
    deflection ``e = y - r_end`` and rate ``e'``, the envelope of the free decay is
    ``sqrt(e^2 + ((e' + zeta w e) / w_d)^2)``. The reference must already be at rest at its
    end; compare streams of equal length, so every case has decayed for the same time.
    """
    r = np.asarray(reference_m, dtype=float)
    sys = mode_system(frequency_hz, damping_ratio)
    t = np.arange(r.size) * cycle_s
    x0 = _rest_state(sys, r[0])
    _, y, x = signal.lsim(sys, r, t, X0=x0, interp=True)
    a, b, c = sys.A, sys.B, sys.C
    y_end = float(y[-1])
    dy_end = float((c @ a @ x[-1]).item() + (c @ b).item() * r[-1])
    w = 2.0 * math.pi * frequency_hz
    wd = w * math.sqrt(1.0 - damping_ratio**2)
    e = y_end - r[-1]
    return math.hypot(e, (dy_end + damping_ratio * w * e) / wd)


def _rest_state(sys: signal.StateSpace, r0: float) -> np.ndarray:
    """The state at rest with the output at ``r0`` (solves A x + B r0 = 0)."""
    return np.linalg.solve(sys.A, -sys.B[:, 0] * r0)


def benchmark_move(cycle_s: float = 0.001) -> np.ndarray:
    """The reference move of the benchmark: 0.1 m, 0.5 m/s, 5 m/s^2, 500 m/s^3 (ruckig)."""
    move = MultiAxisMove(0.0, 0.1, 0.5, 5.0, 500.0, cycle_s)
    return move.sampled()[1][:, 0]


def residual_vibration_table(frequency_hz: float = MODE_FREQUENCY_HZ,
                             damping_ratio: float = MODE_DAMPING_RATIO,
                             frequency_errors: tuple[float, ...] = (0.0, 0.10),
                             cycle_s: float = 0.001,
                             settle_s: float = 0.5) -> list[dict[str, float | str]]:
    """Residual vibration after the benchmark move: unshaped, ZV and ZVD.

    The shapers are designed for ``frequency_hz``; the mode is simulated at
    ``frequency_hz * (1 + error)`` for each error. Every stream is padded to the same length
    (the ZVD move plus ``settle_s``), so all residuals are read at the same instant.
    Rows: ``shaper``, ``frequency_error``, ``mode_hz``, ``residual_m``, ``percent_of_unshaped``,
    ``added_time_s``.
    """
    reference = benchmark_move(cycle_s)
    shapers: list[InputShaper | None] = [None, zv_shaper(frequency_hz, damping_ratio),
                                         zvd_shaper(frequency_hz, damping_ratio)]
    streams = {}
    for sh in shapers:
        streams[sh.name if sh else "unshaped"] = (
            sh.shape(reference, cycle_s) if sh else reference, sh.duration_s if sh else 0.0)
    n = max(s.size for s, _ in streams.values()) + round(settle_s / cycle_s)
    rows: list[dict[str, float | str]] = []
    for err in frequency_errors:
        mode_hz = frequency_hz * (1.0 + err)
        base = None
        for name, (stream, added) in streams.items():
            padded = np.concatenate([stream, np.full(n - stream.size, stream[-1])])
            amp = residual_vibration(padded, cycle_s, mode_hz, damping_ratio)
            if base is None:
                base = amp
            rows.append({"shaper": name, "frequency_error": err, "mode_hz": mode_hz,
                         "residual_m": amp, "percent_of_unshaped": 100.0 * amp / base,
                         "added_time_s": added})
    return rows
