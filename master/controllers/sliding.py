"""Adaptive robust (sliding-mode) control of a linear-motor axis with friction and ripple
estimates (the book, section 2.2.7, 2.125-2.137; seed-machines.md 1.2 item 5).

The plant in the book's normalised form (every force divided by the force gain K2, so in
command units, e.g. V)::

    b x'' + a x' = u - fc sgn(x') - fv x' - Ar1 cos(w x) - Ar2 sin(w x) - d

with a = K1/K2, b = M/K2, w = 2 pi / (ripple pitch). With e = x_d - x, the sliding variable
and the reference acceleration are::

    s = lambda1 int(e) + lambda2 e + e'                                             (2.125)
    v_r = x_d'' + lambda1 e + lambda2 e'          (so that s' = v_r - x'')

and the law, certainty-equivalent in the estimates plus a robust part with a boundary layer::

    u = b^ v_r + a^ x' + fc^ sgn(x') + fv^ x' + Ar1^ cos(w x) + Ar2^ sin(w x)
        + Kv s + k sat(s / Phi)

The estimates move with the boundary-layer error ``s_D = s - Phi sat(s/Phi)`` (zero inside the
layer, so the estimates stop drifting on the noise the layer absorbs), one gain each::

    b^' = kb v_r s_D,  a^' = ka x' s_D,  fc^' = kfc sgn(x') s_D,  fv^' = kfv x' sgn(x') s_D,
    Ar1^' = kr1 cos(w x) s_D,  Ar2^' = kr2 sin(w x) s_D                     (2.131-2.137)

With V = b s_D^2/2 + sum(parameter error^2 / (2 k)), V' = -Kv s s_D - k |s_D| <= 0 outside the
layer. ``fv x' sgn(x')`` is the book's viscous regressor (it is |x'|: the book's friction
F = [... + Fv |x'|] sgn(x'), 2.56). The book gives no gains: a machine file sets them.

:meth:`SlidingController.step` takes the measured position each sample; the velocity is the
backward difference (the encoder is all the book's controller had), the integral rectangular,
the estimates integrated by Euler over one period.

The friction and ripple regressors are evaluated on the reference (x_d, x_d') rather than on the
measurement (``desired_compensation``, the default): on a 1 um encoder sampled at 1 ms the
backward-difference velocity is +/-1 mm/s of noise, so sgn(x') chatters at every stop and the
Coulomb estimate, hundreds of mV, with it. On the reference the compensation is the same
wherever the axis tracks (x = x_d to within micrometres) and quiet at rest; the Lyapunov
argument keeps the difference as a bounded term the feedback and the boundary layer absorb.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass(frozen=True)
class SlidingGains:
    """lambda1 (1/s^2), lambda2 (1/s), Kv (command s/unit), k (command), Phi (unit/s) and the
    adaptation rates (per estimate, each in its estimate's units per (regressor x unit/s x s))."""

    lambda1: float
    lambda2: float
    kv: float
    k_robust: float
    boundary_layer: float
    rates: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("lambda1", "lambda2", "kv", "boundary_layer"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"SlidingGains.{name} must be positive, got {getattr(self, name)}")
        if self.k_robust < 0.0:
            raise ValueError(f"SlidingGains.k_robust must not be negative, got {self.k_robust}")
        unknown = set(self.rates) - set(ESTIMATES)
        if unknown:
            raise ValueError(f"SlidingGains.rates: unknown estimate(s) {sorted(unknown)}; known "
                             f"{list(ESTIMATES)}")


#: The estimates, in the book's order (2.131-2.137).
ESTIMATES = ("a", "b", "fc", "fv", "ar1", "ar2")


def sliding_poles(b: float, poles_1_s: Sequence[complex]) -> tuple[float, float, float]:
    """(lambda1, lambda2, Kv) that give the law three closed-loop poles: ``s`` decays at
    ``-Kv / b`` (b^ = b, the estimates exact: ``b s' = -Kv s``) and on the surface the error's
    integral follows ``p^2 + lambda2 p + lambda1`` (s = 0 is ``e'' + lambda2 e' + lambda1 e =
    0``). A complex pair sets the lambdas and the real pole Kv; three real poles: the first
    sets Kv, the other two the lambdas."""
    p = [complex(x) for x in poles_1_s]
    if len(p) != 3 or not all(x.real < 0.0 for x in p):
        raise ValueError(f"three poles in the open left half plane are needed, got {p}")
    real = [x for x in p if x.imag == 0.0]
    if not real:
        raise ValueError(f"one pole must be real (the sliding variable's), got {p}")
    first = real[0]
    rest = list(p)
    rest.remove(first)
    lambda2 = float(-(rest[0] + rest[1]).real)
    lambda1 = float((rest[0] * rest[1]).real)
    return lambda1, lambda2, float(-first.real * b)


class SlidingController:
    def __init__(self, gains: SlidingGains, initial: dict[str, float], ripple_pitch: float,
                 period_s: float, limit: float, *, desired_compensation: bool = True) -> None:
        if not ripple_pitch > 0.0 or not period_s > 0.0 or not limit > 0.0:
            raise ValueError(f"ripple_pitch ({ripple_pitch}), period_s ({period_s}) and limit "
                             f"({limit}) must be positive")
        unknown = set(initial) - set(ESTIMATES)
        if unknown:
            raise ValueError(f"initial estimates: unknown {sorted(unknown)}; known {list(ESTIMATES)}")
        self.gains = gains
        self.initial = {k: float(initial.get(k, 0.0)) for k in ESTIMATES}
        self.omega = 2.0 * math.pi / ripple_pitch
        self.period_s = period_s
        self.limit = limit
        self.desired_compensation = desired_compensation
        self.reset(0.0)

    def reset(self, position: float) -> None:
        self.estimates = dict(self.initial)
        self._integral = 0.0
        self._previous_position = position
        self._previous_error = 0.0

    def step(self, reference: float, velocity_ref: float, acceleration_ref: float,
             position: float) -> float:
        g, h, p = self.gains, self.period_s, self.estimates
        velocity = (position - self._previous_position) / h
        self._previous_position = position
        e = reference - position
        de = velocity_ref - velocity
        self._integral += e * h
        s = g.lambda1 * self._integral + g.lambda2 * e + de
        v_r = acceleration_ref + g.lambda1 * e + g.lambda2 * de
        xr, vr = (reference, velocity_ref) if self.desired_compensation else (position, velocity)
        sgn = 1.0 if vr > 0.0 else (-1.0 if vr < 0.0 else 0.0)
        cos_x, sin_x = math.cos(self.omega * xr), math.sin(self.omega * xr)
        regressors = {"a": vr, "b": v_r, "fc": sgn, "fv": vr * sgn,
                      "ar1": cos_x, "ar2": sin_x}
        sat = max(-1.0, min(1.0, s / g.boundary_layer))
        u = (sum(p[k] * regressors[k] for k in ESTIMATES) + g.kv * s + g.k_robust * sat)
        s_delta = s - g.boundary_layer * sat
        for k, rate in g.rates.items():
            p[k] += rate * regressors[k] * s_delta * h
        return max(-self.limit, min(self.limit, u))
