"""Reference families for the generated recordings: what a user would command an axis to do.

Each function returns the position reference ``qg`` (m) on the sample grid ``t`` (s), starting
at rest at 0 and staying inside ``[-stroke/2, +stroke/2]``. The peak acceleration is bounded by
``accel_m_s2`` so that the case can decide whether the drive saturates. Nothing here is shared
with the twin's own excitation (``twin.replay.bang_bang_reference``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Reference = Callable[[np.ndarray, np.random.Generator, float, float, float], np.ndarray]


def _fade_in(t: np.ndarray, duration_s: float = 0.4) -> np.ndarray:
    """A C2 ramp 0 -> 1 (smootherstep), so a periodic reference starts at rest."""
    x = np.clip(t / duration_s, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)


def _peak_accel(q: np.ndarray, ts: float) -> float:
    return float(np.max(np.abs(np.gradient(np.gradient(q, ts), ts))))


def _fit(q: np.ndarray, ts: float, stroke_m: float, accel_m_s2: float) -> np.ndarray:
    """Scale a zero-mean shape so that it fills the stroke without exceeding the acceleration."""
    span = float(np.ptp(q))
    if span <= 0.0:
        return q
    scale = stroke_m / span
    a = _peak_accel(q * scale, ts)
    if a > accel_m_s2:
        scale *= accel_m_s2 / a
    return q * scale


def trapezoids(t: np.ndarray, rng: np.random.Generator, stroke_m: float, speed_m_s: float,
               accel_m_s2: float) -> np.ndarray:
    """Point-to-point moves with trapezoidal velocity (accelerate, cruise, brake) and dwells."""
    ts = float(t[1] - t[0])
    v = np.zeros(len(t))
    pos = 0.0
    k = int(0.2 / ts)
    while k < len(t):
        target = rng.uniform(-0.5, 0.5) * stroke_m
        dist = target - pos
        if abs(dist) < 0.05 * stroke_m:
            continue
        vmax = speed_m_s * rng.uniform(0.3, 1.0)
        amax = accel_m_s2 * rng.uniform(0.3, 1.0)
        # triangular when the cruise speed is not reached
        vpk = min(vmax, np.sqrt(abs(dist) * amax))
        ta = vpk / amax
        tc = abs(dist) / vpk - ta
        n = int(np.ceil((2 * ta + tc) / ts))
        tau = np.arange(n) * ts
        prof = np.minimum.reduce([tau / ta, np.ones(n), (2 * ta + tc - tau) / ta]) * vpk
        prof = np.clip(prof, 0.0, None)
        # scale the samples so that the move lands exactly on its target
        prof *= abs(dist) / (prof.sum() * ts)
        stop = min(k + n, len(t))
        v[k:stop] = np.sign(dist) * prof[: stop - k]
        pos = target
        k = stop + int(rng.uniform(0.05, 0.5) / ts)
    return np.concatenate([[0.0], np.cumsum(v[:-1]) * ts])


def sines(t: np.ndarray, rng: np.random.Generator, stroke_m: float, speed_m_s: float,
          accel_m_s2: float) -> np.ndarray:
    """One to three sines of random frequency (0.2-2 Hz) and phase."""
    ts = float(t[1] - t[0])
    q = np.zeros(len(t))
    for _ in range(int(rng.integers(1, 4))):
        f = rng.uniform(0.2, 2.0)
        q += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    q = (q - q[0]) * _fade_in(t)
    return _fit(q - 0.5 * (q.max() + q.min()) * _fade_in(t), ts, stroke_m, accel_m_s2)


def chirp(t: np.ndarray, rng: np.random.Generator, stroke_m: float, speed_m_s: float,
          accel_m_s2: float) -> np.ndarray:
    """A logarithmic chirp, amplitude falling as 1/f so the speed stays level."""
    ts = float(t[1] - t[0])
    f0, f1 = rng.uniform(0.2, 0.6), rng.uniform(2.0, 6.0)
    dur = float(t[-1])
    k = np.log(f1 / f0) / dur
    f = f0 * np.exp(k * t)
    phase = 2 * np.pi * f0 * (np.exp(k * t) - 1.0) / k
    if rng.random() < 0.5:  # downward sweeps as well
        f, phase = f[::-1], phase[-1] - phase[::-1]
    q = np.sin(phase) / (f / f0) * _fade_in(t)
    return _fit(q, ts, stroke_m, accel_m_s2)


def multisine(t: np.ndarray, rng: np.random.Generator, stroke_m: float, speed_m_s: float,
              accel_m_s2: float) -> np.ndarray:
    """Schroeder-phased multisine over 0.2-5 Hz, amplitudes falling as 1/f."""
    ts = float(t[1] - t[0])
    nf = int(rng.integers(5, 15))
    freqs = np.geomspace(rng.uniform(0.15, 0.4), rng.uniform(2.0, 5.0), nf)
    phases = -np.pi * np.arange(nf) * (np.arange(nf) + 1) / nf  # Schroeder (low crest factor)
    q = np.asarray(sum(np.sin(2 * np.pi * fk * t + ph) / fk
                       for fk, ph in zip(freqs, phases, strict=True)), dtype=float)
    q = (q - q[0]) * _fade_in(t)
    return _fit(np.asarray(q), ts, stroke_m, accel_m_s2)


def prbs(t: np.ndarray, rng: np.random.Generator, stroke_m: float, speed_m_s: float,
         accel_m_s2: float) -> np.ndarray:
    """A pseudo-random binary sequence of velocity (+/-v, switching on a clock of 0.1-0.4 s)
    with a restoring drift towards the centre, integrated and smoothed to bounded acceleration."""
    ts = float(t[1] - t[0])
    hold = int(rng.uniform(0.1, 0.4) / ts)
    v = np.zeros(len(t))
    pos = 0.0
    level = speed_m_s * rng.uniform(0.3, 0.8)
    for k0 in range(int(0.2 / ts), len(t), hold):
        s = 1.0 if rng.random() < 0.5 else -1.0
        # keep inside the stroke: push back when near an end
        if abs(pos) > 0.3 * stroke_m:
            s = -np.sign(pos)
        v[k0:k0 + hold] = s * level
        pos += s * level * hold * ts
    # a moving average of the velocity bounds the acceleration (level / window)
    win = max(int(level / (accel_m_s2 * ts)), 1)
    v = np.convolve(v, np.ones(win) / win, mode="full")[: len(t)]
    v = np.convolve(v, np.ones(win) / win, mode="full")[: len(t)]
    q = np.concatenate([[0.0], np.cumsum(v[:-1]) * ts])
    return _fit(q - np.mean(q) * _fade_in(t), ts, stroke_m, accel_m_s2)


FAMILIES: dict[str, Reference] = {
    "trapezoids": trapezoids,
    "sines": sines,
    "chirp": chirp,
    "multisine": multisine,
    "prbs": prbs,
}
