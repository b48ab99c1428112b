"""Discrete control-loop building blocks, each at its own sample time.

Every block comes twice: a small class with ``step(...)`` for readable code,
and a pure function over plain floats (``*_step``) doing the same maths, so the
16 kHz hot path can call them from a numba-compiled kernel with the state held
in float arrays. The classes call the pure functions, so both agree bit for bit.

Anti-windup of the PI controller: conditional integration (clamping), chosen
over back-calculation because it has no tracking gain to tune and gives a hard
bound that tests can check: the integrator stays inside the output range, and
it does not integrate while the output is saturated in the direction the
error pushes. After a saturation of any length, the output leaves the limit on
the first sample where the error has changed sign (``kp*e + i < out_max`` when
``e < 0`` and ``i <= out_max``), so recovery does not depend on how long the
loop was saturated.
"""

from __future__ import annotations

import math

# --- pure functions (numba-friendly: floats in, floats out) ---------------------
# Each is self-contained (no calls to other Python functions) so that
# ``numba.njit(fn)`` compiles it as it stands; drives/plant/kernel.py does that.


def clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def pi_step(integral: float, error: float, kp: float, ki: float, dt_s: float,
            out_min: float, out_max: float) -> tuple[float, float]:
    """One PI sample; returns (output, new integral).

    The integral is the backward-Euler sum of ``ki * error * dt`` (so a step in
    the error acts on the output at once through both terms).
    """
    candidate = integral + ki * error * dt_s
    u = kp * error + candidate
    if (u > out_max and error > 0.0) or (u < out_min and error < 0.0):
        candidate = integral  # conditional integration: do not wind further into the limit
    # Clamps written out (not clamp()) so numba can compile this function on its own.
    candidate = out_min if candidate < out_min else out_max if candidate > out_max else candidate
    u = kp * error + candidate
    return (out_min if u < out_min else out_max if u > out_max else u), candidate


def p_step(error: float, feed_forward: float, kp: float, kff: float,
           out_min: float, out_max: float) -> float:
    """Proportional control with feed-forward: ``kp * error + kff * feed_forward``, limited."""
    u = kp * error + kff * feed_forward
    return out_min if u < out_min else out_max if u > out_max else u


def lowpass1_alpha(cutoff_hz: float, dt_s: float) -> float:
    """Exact (zero-order hold) discretisation of 1/(tau s + 1): alpha = 1 - exp(-dt/tau)."""
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 - math.exp(-dt_s / tau)


def lowpass1_step(y: float, x: float, alpha: float) -> float:
    return y + alpha * (x - y)


def biquad_step(x: float, z1: float, z2: float, b0: float, b1: float, b2: float,
                a1: float, a2: float) -> tuple[float, float, float]:
    """Direct form II transposed; returns (y, z1, z2). a0 is normalised to 1."""
    y = b0 * x + z1
    z1n = b1 * x - a1 * y + z2
    z2n = b2 * x - a2 * y
    return y, z1n, z2n


def notch_coefficients(notch_hz: float, q: float, dt_s: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of (s^2 + w0^2) / (s^2 + (w0/q) s + w0^2), bilinear with prewarping.

    Prewarping places the zero exactly at ``notch_hz`` in discrete time; the
    gain is 1 at DC and at Nyquist.
    """
    fs = 1.0 / dt_s
    if not 0.0 < notch_hz < fs / 2.0:
        raise ValueError(f"notch frequency {notch_hz} Hz must lie in (0, {fs / 2.0}) Hz")
    if q <= 0.0:
        raise ValueError(f"notch quality factor must be positive, got {q}")
    w0 = 2.0 * math.pi * notch_hz * dt_s
    cw, alpha = math.cos(w0), math.sin(w0) / (2.0 * q)
    a0 = 1.0 + alpha
    return 1.0 / a0, -2.0 * cw / a0, 1.0 / a0, -2.0 * cw / a0, (1.0 - alpha) / a0


# --- objects ------------------------------------------------------------------------


class PiController:
    """PI with conditional-integration anti-windup (see module docstring)."""

    def __init__(self, kp: float, ki: float, dt_s: float, out_min: float, out_max: float) -> None:
        if out_min >= out_max:
            raise ValueError(f"PiController: out_min {out_min} must be below out_max {out_max}")
        if dt_s <= 0.0:
            raise ValueError(f"PiController: dt_s must be positive, got {dt_s}")
        self.kp, self.ki, self.dt_s = kp, ki, dt_s
        self.out_min, self.out_max = out_min, out_max
        self.integral = 0.0
        self.output = 0.0

    def step(self, error: float) -> float:
        self.output, self.integral = pi_step(self.integral, error, self.kp, self.ki, self.dt_s,
                                             self.out_min, self.out_max)
        return self.output

    def reset(self, integral: float = 0.0) -> None:
        """Bumpless start: preset the integral (e.g. to the present output)."""
        self.integral = clamp(integral, self.out_min, self.out_max)
        self.output = self.integral

    @property
    def saturated(self) -> bool:
        return self.output >= self.out_max or self.output <= self.out_min


class PController:
    """P with velocity feed-forward: the position loop (output = velocity command)."""

    def __init__(self, kp: float, *, kff: float = 1.0, out_min: float = -math.inf,
                 out_max: float = math.inf) -> None:
        self.kp, self.kff = kp, kff
        self.out_min, self.out_max = out_min, out_max
        self.output = 0.0

    def step(self, error: float, feed_forward: float = 0.0) -> float:
        self.output = p_step(error, feed_forward, self.kp, self.kff, self.out_min, self.out_max)
        return self.output


class LowPass1:
    """First-order low pass, exactly discretised (step response 1 - exp(-k dt / tau))."""

    def __init__(self, cutoff_hz: float, dt_s: float, initial: float = 0.0) -> None:
        if cutoff_hz <= 0.0 or dt_s <= 0.0:
            raise ValueError(f"LowPass1: cutoff_hz and dt_s must be positive, got {cutoff_hz}, {dt_s}")
        self.cutoff_hz, self.dt_s = cutoff_hz, dt_s
        self.alpha = lowpass1_alpha(cutoff_hz, dt_s)
        self.y = initial

    @property
    def tau_s(self) -> float:
        return 1.0 / (2.0 * math.pi * self.cutoff_hz)

    def step(self, x: float) -> float:
        self.y = lowpass1_step(self.y, x, self.alpha)
        return self.y


class Biquad:
    """A second-order section; :meth:`notch` builds the usual resonance notch."""

    def __init__(self, b0: float, b1: float, b2: float, a1: float, a2: float) -> None:
        self.b0, self.b1, self.b2, self.a1, self.a2 = b0, b1, b2, a1, a2
        self.z1 = 0.0
        self.z2 = 0.0

    @classmethod
    def notch(cls, notch_hz: float, q: float, dt_s: float) -> Biquad:
        return cls(*notch_coefficients(notch_hz, q, dt_s))

    @property
    def coefficients(self) -> tuple[list[float], list[float]]:
        """(b, a) in scipy.signal order."""
        return [self.b0, self.b1, self.b2], [1.0, self.a1, self.a2]

    def step(self, x: float) -> float:
        y, self.z1, self.z2 = biquad_step(x, self.z1, self.z2, self.b0, self.b1, self.b2,
                                          self.a1, self.a2)
        return y

    def reset(self, x: float = 0.0) -> None:
        """Steady state for a constant input ``x`` (gain at DC applied)."""
        b_sum = self.b0 + self.b1 + self.b2
        a_sum = 1.0 + self.a1 + self.a2
        y = x * b_sum / a_sum
        self.z2 = self.b2 * x - self.a2 * y
        self.z1 = y - self.b0 * x
