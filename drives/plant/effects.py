"""The plant-effect library: one vocabulary shared by the drive's plant and the twin.

Sign convention: every effect's ``force(q, dq, t)`` is a *load force* in newtons, i.e. the
force the drive has to overcome (friction resists motion, so it has the sign of the velocity).
The mechanics are therefore::

    M * ddq = F_drive - sum(effect.force(q, dq, t))

and the inverse-dynamic model used for least squares is::

    F_drive = M * ddq + sum(theta_j * regressor_j(q, dq, ddq, t))

Structural effects (``backlash``, ``resonance``, ``time_delay``, ``saturation``,
``quantisation``, and ``external_force`` injected at the drive output) do not add a load force
given the rigid state: they change the structure of the simulation. Their semantics live in
:func:`plant_substep` and :func:`drive_sample` below, which are numba ``@njit`` kernels used both
by the twin's replay (``twin/replay.py``) and, later, by the drive's compiled plant:

- ``time_delay``: the force applied during sample ``k`` is ``gtau * u(k - d)``, ``d`` in samples,
  fractional delays interpolate linearly between the two neighbouring samples.
- ``saturation``: the total voltage (controller + injected disturbances) is clipped to
  ``+/- umax_v`` before the drive gain.
- ``quantisation``: the measured position is ``round(q * counts_per_m) / counts_per_m``.
- ``resonance`` and ``backlash``: the mechanics become two masses, motor ``M*(1-r)`` (carrying
  the encoder, the drive force and cogging) and load ``M*r`` (carrying friction, spring, offset
  and a load-side external force), coupled by a spring/damper. ``resonance`` sets the free-free
  mode ``omega^2 = k (1/m1 + 1/m2)`` and its damping ratio; ``backlash`` turns the spring into a
  dead zone of total width ``gap_m`` (damping only acts in contact). Backlash without resonance
  uses its own contact frequency and mass fraction.
- ``lugre_friction``: a bristle state (state[4]) integrated exactly for frozen velocity; rigid
  mechanics only. Use it instead of Coulomb/Stribeck (both would count the dry friction twice).
- ``external_force``: a pulse train. With ``at_drive = 1`` it is added to the drive output
  voltage (``amplitude_n / gtau`` volts), so it is part of the measured voltage, as the EMPS
  pulses are; with ``at_drive = 0`` it is a force on the load, not seen in the voltage.
- ``motor_viscous_friction``: viscous friction on the motor body of the two-mass model (the
  motor's bearings, the screw), where ``viscous_friction`` acts on the load; integrated
  implicitly (unconditionally stable). On a rigid plant the two are one body and add up.
- ``linkage``: the load is a joint turned by the screw through an inverted slider-crank (a
  trunnion-mounted screw pushing a tiller arm, the fin actuator's mechanism), so the ratio
  depends on the angle. It needs the two-mass model (``resonance``: the compliance of the
  transmission). The load coordinate stays in metres: ``q_load = r theta``, the joint angle
  times the arm, i.e. the screw travel the joint would need at its zero-angle ratio; every
  load effect (friction, spring, offset) acts on it as on a carriage, so a joint's torque
  ``tau`` is the force ``tau / r`` and a torsional spring ``k_theta`` is ``k_theta / r^2``.
  The motor side meets the load where the screw extension equals :func:`linkage_travel` of
  ``q_load`` instead of ``q_load`` itself; the coupling force ``F`` acts on the joint through
  the slope ``rho = dx/dq_load`` (virtual work: the load gets ``rho F``). Without ``linkage``
  ``x = q_load`` and ``rho = 1``: the plain two-mass model.

Parameters are exportable as a flat float64 vector (:func:`model_to_flat`) whose slots are the
``P_*`` constants, so a compiled kernel takes one array and stays generic.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar

import numpy as np
from numba import njit

# ----------------------------------------------------------------------------------------------
# Flat parameter layout shared by every compiled kernel (drive plant and twin replay).
# ----------------------------------------------------------------------------------------------
P_MASS = 0  # total moving mass, kg
P_FV = 1  # viscous friction, N s/m
P_FC = 2  # Coulomb friction, N
P_OFFSET = 3  # constant load force, N
P_ASYM_FC = 4  # direction-independent dry force, N  (Fc+ = Fc + d, Fc- = Fc - d)
P_ASYM_FV = 5  # direction-dependent viscous part, N s/m (Fv+ = Fv + d, Fv- = Fv - d)
P_STR_DFS = 6  # Stribeck excess Fs - Fc at zero speed, N
P_STR_VS = 7  # Stribeck velocity, m/s
P_STR_DELTA = 8  # Stribeck shape exponent, 1
P_COG_AMP = 9  # cogging amplitude, N
P_COG_PERIOD = 10  # cogging period in position, m
P_COG_PHASE = 11  # cogging phase, rad
P_SPRING_K = 12  # position spring, N/m
P_SPRING_Q0 = 13  # spring rest position, m
P_EXT_AMP = 14  # external force amplitude, N
P_EXT_ONSET = 15  # first onset, s
P_EXT_WIDTH = 16  # pulse width, s
P_EXT_PERIOD = 17  # pulse period, s (0: a single pulse)
P_EXT_COUNT = 18  # number of pulses (0: unlimited)
P_EXT_AT_DRIVE = 19  # 1: injected in the drive voltage, 0: force on the load
P_DELAY = 20  # delay of the drive force, samples
P_BL_GAP = 21  # backlash total gap, m
P_BL_RATIO = 22  # backlash load-mass fraction (used without resonance), 1
P_BL_FREQ = 23  # backlash contact frequency (used without resonance), Hz
P_RES_FREQ = 24  # flexible-mode frequency, Hz
P_RES_ZETA = 25  # flexible-mode damping ratio, 1
P_RES_RATIO = 26  # load-mass fraction of the two-mass model, 1
P_UMAX = 27  # voltage saturation, V
P_QUANT = 28  # encoder resolution, counts per metre (0: none)
P_LUGRE_S0 = 29  # LuGre bristle stiffness, N/m (0: LuGre off)
P_LUGRE_S1 = 30  # LuGre bristle damping, N s/m
P_LUGRE_FC = 31  # LuGre Coulomb level, N
P_LUGRE_FS = 32  # LuGre static level, N
P_LUGRE_VS = 33  # LuGre Stribeck velocity, m/s
P_LINK_ARM = 34  # linkage: arm radius r at the joint, m (0: no linkage, the load meets the motor 1:1)
P_LINK_PIVOT = 35  # linkage: distance a from the screw's trunnion to the joint axis, m
P_FV_MOTOR = 36  # viscous friction on the motor side of a two-mass transmission, N s/m
P_COG_HALF_SPEED = 37  # speed at which the cogging amplitude has halved, m/s (0: no fall)
N_FLAT = 38

DEFAULT_UMAX_V = 10.0


# ----------------------------------------------------------------------------------------------
# Scalar laws, compiled, usable from any @njit kernel.
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def sign(v: float) -> float:
    if v > 0.0:
        return 1.0
    if v < 0.0:
        return -1.0
    return 0.0


@njit(cache=True)
def stribeck_force(v: float, fc: float, fs: float, vs: float, delta: float, fv: float) -> float:
    """Stribeck curve: (Fc + (Fs - Fc) exp(-(|v|/vs)^delta)) sign(v) + Fv v, in N."""
    if vs <= 0.0:
        return fc * sign(v) + fv * v
    return (fc + (fs - fc) * math.exp(-((abs(v) / vs) ** delta))) * sign(v) + fv * v


@njit(cache=True)
def ripple_amplitude_scale(v: float, half_speed: float) -> float:
    """``1 / (1 + |v| / v_half)``: the force ripple's amplitude relative to its amplitude at
    rest, falling with speed (the book, 2.130: a linear motor's ripple is periodic in position
    and its amplitude falls with speed; the law is not given, this one halves it at
    ``half_speed``). ``half_speed <= 0``: 1 at every speed (no fall)."""
    if half_speed <= 0.0:
        return 1.0
    return 1.0 / (1.0 + abs(v) / half_speed)


@njit(cache=True)
def cogging_force(q: float, v: float, amp: float, period: float, phase: float,
                  half_speed: float) -> float:
    """``A(v) sin(2 pi q / period + phase)``, ``A(v) = amp`` x :func:`ripple_amplitude_scale`."""
    if period <= 0.0:
        return 0.0
    return amp * ripple_amplitude_scale(v, half_speed) * math.sin(2.0 * math.pi * q / period + phase)


@njit(cache=True)
def spring_force(q: float, k: float, q0: float) -> float:
    return k * (q - q0)


@njit(cache=True)
def pulse_train(t: float, onset: float, width: float, period: float, count: float) -> float:
    """1 inside a pulse, 0 outside. period <= 0: one pulse; count <= 0: unlimited."""
    if t < onset or width <= 0.0:
        return 0.0
    tau = t - onset
    if period > 0.0:
        n = math.floor(tau / period)
        if count > 0.0 and n >= count:
            return 0.0
        tau = tau - n * period
    return 1.0 if tau < width else 0.0


@njit(cache=True)
def dead_zone(x: float, half_gap: float) -> float:
    if x > half_gap:
        return x - half_gap
    if x < -half_gap:
        return x + half_gap
    return 0.0


@njit(cache=True)
def quantise(q: float, counts_per_m: float) -> float:
    if counts_per_m <= 0.0:
        return q
    return math.floor(q * counts_per_m + 0.5) / counts_per_m


@njit(cache=True)
def linkage_travel(q_load: float, arm: float, pivot: float) -> tuple[float, float]:
    """Screw extension (m) that meets a joint at ``q_load = arm * theta``, and its slope.

    Inverted slider-crank: the screw pivots on a trunnion at distance ``pivot`` (a) from the
    joint axis; its nut drives a pin on an arm of radius ``arm`` (r), square to the screw at
    theta = 0. The pin-to-trunnion length is ``l^2 = a^2 + r^2 - 2 r^2 cos(theta)
    + 2 a r s sin(theta)`` with ``s = sqrt(1 - r^2/a^2)`` (law of cosines, the arm at
    acos(r/a) + theta from the trunnion line), so ``dl/dtheta = r`` at zero: the nominal
    ratio. Returns ``(l(theta) - l(0), (dl/dtheta) / r)``; ``arm <= 0``: ``(q_load, 1)``.
    """
    if arm <= 0.0:
        return q_load, 1.0
    th = q_load / arm
    s = math.sqrt(max(1.0 - (arm / pivot) ** 2, 0.0))
    l2 = pivot * pivot + arm * arm - 2.0 * arm * arm * math.cos(th) + 2.0 * pivot * arm * s * math.sin(th)
    ln = math.sqrt(l2)
    l0 = pivot * s
    slope = (arm * arm * math.sin(th) + pivot * arm * s * math.cos(th)) / ln
    return ln - l0, slope / arm


@njit(cache=True)
def lugre_step(z: float, v: float, h: float, s0: float, fc: float, fs: float, vs: float) -> float:
    """One step of the LuGre bristle state dz/dt = v - s0 |v| z / g(v) (exact for frozen v)."""
    g = fc + (fs - fc) * math.exp(-((v / vs) ** 2)) if vs > 0.0 else fc
    if g <= 0.0 or s0 <= 0.0:
        return z
    a = s0 * abs(v) / g
    if a * h < 1e-12:
        return z + v * h
    zss = v / a
    return zss + (z - zss) * math.exp(-a * h)


@njit(cache=True)
def smooth_load_force(q: float, v: float, t: float, p: np.ndarray) -> float:
    """Load force of the effects that do not depend on the sign of v (N)."""
    f = p[P_OFFSET]
    f += cogging_force(q, v, p[P_COG_AMP], p[P_COG_PERIOD], p[P_COG_PHASE], p[P_COG_HALF_SPEED])
    f += spring_force(q, p[P_SPRING_K], p[P_SPRING_Q0])
    if p[P_EXT_AT_DRIVE] < 0.5 and p[P_EXT_AMP] != 0.0:
        f -= p[P_EXT_AMP] * pulse_train(
            t, p[P_EXT_ONSET], p[P_EXT_WIDTH], p[P_EXT_PERIOD], p[P_EXT_COUNT]
        )
    return f


@njit(cache=True)
def dry_force(s: float, speed: float, p: np.ndarray) -> float:
    """Dry friction (N) for direction s (+1/-1) at |v| = speed: Coulomb, Stribeck, asymmetry."""
    f = s * p[P_FC] + p[P_ASYM_FC]
    if p[P_STR_VS] > 0.0:
        f += s * p[P_STR_DFS] * math.exp(-((speed / p[P_STR_VS]) ** p[P_STR_DELTA]))
    return f


@njit(cache=True)
def _linear_motion(v: float, f: float, c: float, m: float, h: float) -> tuple[float, float]:
    """Exact solution of m dv/dt = f - c v over h for constant f: (v(h), q(h) - q(0))."""
    a = c * h / m
    if a < 1e-9:
        return v + h * f / m, h * v + 0.5 * h * h * f / m
    e = math.exp(-a)
    vinf = f / c
    return vinf + (v - vinf) * e, vinf * h + (v - vinf) * (m / c) * (1.0 - e)


@njit(cache=True)
def friction_body_step(v: float, fa: float, m: float, h: float, p: np.ndarray) -> tuple[float, float]:
    """Advance the body that carries the friction by h seconds: (new velocity, displacement).

    ``fa`` is every other force on the body (N), held constant over h. With the dry friction of
    the current direction held too, the motion is linear and integrated exactly (so viscous
    friction is unconditionally stable and a coarse step is accurate). Dry friction uses a
    stick/slip switch so that sign(v) never chatters: a body whose velocity would cross zero
    stops at the crossing, and leaves rest (at once, within the same step, or later) only when
    fa exceeds the breakaway force of that direction (Coulomb + Stribeck excess + asymmetry).
    """
    s = sign(v)
    if s == 0.0:
        if fa > dry_force(1.0, 0.0, p):
            s = 1.0
        elif fa < dry_force(-1.0, 0.0, p):
            s = -1.0
        else:
            return 0.0, 0.0
    c = p[P_FV] + s * p[P_ASYM_FV]
    f = fa - dry_force(s, abs(v), p)
    vn, dx = _linear_motion(v, f, c, m, h)
    if vn * s >= 0.0:
        return vn, dx
    # the velocity crosses zero inside the step: stop there (time of the crossing, exact)
    if c * h / m < 1e-9:
        tc = -v * m / f if f != 0.0 else h
    else:
        vinf = f / c
        tc = -(m / c) * math.log(vinf / (vinf - v)) if (vinf - v) != 0.0 and vinf / (vinf - v) > 0 else h
    tc = min(max(tc, 0.0), h)
    _, dx = _linear_motion(v, f, c, m, tc)
    # at rest for the rest of the step: breakaway decides whether it leaves the other way (a
    # reversal under a drive force); dropping that remainder delayed every reversal by up to a
    # step, which cost the twin's replay 0.2-2 % of the voltage at 5 sub-steps per 1 kHz sample
    rest = h - tc
    if rest <= 0.0:
        return 0.0, dx
    if fa > dry_force(1.0, 0.0, p):
        s = 1.0
    elif fa < dry_force(-1.0, 0.0, p):
        s = -1.0
    else:
        return 0.0, dx
    c = p[P_FV] + s * p[P_ASYM_FV]
    vn, dx2 = _linear_motion(0.0, fa - dry_force(s, 0.0, p), c, m, rest)
    if vn * s <= 0.0:
        return 0.0, dx
    return vn, dx + dx2


@njit(cache=True)
def plant_substep(state: np.ndarray, f_drive: float, t: float, h: float, p: np.ndarray) -> None:
    """Advance the mechanics by h seconds under drive force f_drive (N), in place.

    ``state`` = [q_motor, v_motor, q_load, v_load, z_lugre] (m, m/s, m, m/s, m). Rigid when
    neither resonance nor backlash is set (q_load follows q_motor).
    """
    m = p[P_MASS]
    two_mass = p[P_RES_FREQ] > 0.0 or p[P_BL_GAP] > 0.0
    if not two_mass:
        q = state[0]
        v = state[1]
        fa = f_drive - smooth_load_force(q, v, t, p) - p[P_FV_MOTOR] * v
        if p[P_LUGRE_S0] > 0.0:
            z = state[4]
            zdot_v = v - p[P_LUGRE_S0] * abs(v) * z / max(
                p[P_LUGRE_FC]
                + (p[P_LUGRE_FS] - p[P_LUGRE_FC]) * math.exp(-((v / max(p[P_LUGRE_VS], 1e-9)) ** 2)),
                1e-9,
            )
            fa -= p[P_LUGRE_S0] * z + p[P_LUGRE_S1] * zdot_v
            state[4] = lugre_step(z, v, h, p[P_LUGRE_S0], p[P_LUGRE_FC], p[P_LUGRE_FS], p[P_LUGRE_VS])
        vn, dx = friction_body_step(v, fa, m, h, p)
        state[1] = vn
        state[0] = q + dx
        state[2] = state[0]
        state[3] = vn
        return
    if p[P_RES_FREQ] > 0.0:
        r = p[P_RES_RATIO]
        w = 2.0 * math.pi * p[P_RES_FREQ]
        zeta = p[P_RES_ZETA]
    else:
        r = p[P_BL_RATIO]
        w = 2.0 * math.pi * p[P_BL_FREQ]
        zeta = 0.5  # contact is well damped; a light one makes impacts chaotic
    r = min(max(r, 0.02), 0.98)
    m1 = m * (1.0 - r)
    m2 = m * r
    mu = m1 * m2 / m
    k = w * w * mu
    c = 2.0 * zeta * w * mu
    # the motor side meets the load at the linkage's screw extension (q_load without one)
    x_meet, rho = linkage_travel(state[2], p[P_LINK_ARM], p[P_LINK_PIVOT])
    x = state[0] - x_meet
    dx = state[1] - rho * state[3]
    half = 0.5 * p[P_BL_GAP]
    xe = dead_zone(x, half)
    fk = k * xe
    if half <= 0.0 or xe != 0.0:
        fk += c * dx
    q1 = state[0]
    v1 = (state[1] + h / m1 * (
        f_drive - fk - cogging_force(q1, state[1], p[P_COG_AMP], p[P_COG_PERIOD], p[P_COG_PHASE],
                                     p[P_COG_HALF_SPEED])
    )) / (1.0 + h * p[P_FV_MOTOR] / m1)
    q2 = state[2]
    v2 = state[3]
    fa2 = rho * fk - (smooth_load_force(q2, v2, t, p) - cogging_force(
        q2, v2, p[P_COG_AMP], p[P_COG_PERIOD], p[P_COG_PHASE], p[P_COG_HALF_SPEED]))
    v2n, dx2 = friction_body_step(v2, fa2, m2, h, p)
    state[1] = v1
    state[0] = q1 + h * v1
    state[3] = v2n
    state[2] = q2 + dx2


@njit(cache=True)
def drive_voltage(u_ctrl: float, t: float, known_v: float, gtau: float, p: np.ndarray) -> float:
    """Total drive voltage (V): controller + known injection + at-drive external force, clipped."""
    u = u_ctrl + known_v
    if p[P_EXT_AT_DRIVE] >= 0.5 and p[P_EXT_AMP] != 0.0 and gtau != 0.0:
        u += p[P_EXT_AMP] / gtau * pulse_train(
            t, p[P_EXT_ONSET], p[P_EXT_WIDTH], p[P_EXT_PERIOD], p[P_EXT_COUNT]
        )
    umax = p[P_UMAX]
    if umax > 0.0:
        u = min(max(u, -umax), umax)
    return u


# ----------------------------------------------------------------------------------------------
# Effect objects
# ----------------------------------------------------------------------------------------------
Array = np.ndarray


def _sign(v: Array) -> Array:
    return np.sign(np.asarray(v, dtype=float))


@dataclass
class Effect:
    """Base of every effect. Subclasses are dataclasses whose field names carry the unit."""

    name: ClassVar[str] = ""
    #: parameter names that enter linearly (columns of ``regressors``)
    linear_params: ClassVar[tuple[str, ...]] = ()
    #: True when the effect acts through the simulation structure, not as a load force
    structural: ClassVar[bool] = False

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        """Load force in N (resisting motion when positive along dq)."""
        return np.zeros_like(np.asarray(q, dtype=float))

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        """Columns such that ``sum(getattr(self, k) * col)`` is ``force``; empty if not linear."""
        return {}

    def to_flat(self, p: Array) -> None:
        """Write this effect's parameters into the flat vector (``P_*`` slots)."""

    def params(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "params": self.params()}


@dataclass
class CoulombFriction(Effect):
    fc_n: float = 0.0
    name: ClassVar[str] = "coulomb_friction"
    linear_params: ClassVar[tuple[str, ...]] = ("fc_n",)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        return self.fc_n * _sign(dq)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        return {"fc_n": _sign(dq)}

    def to_flat(self, p: Array) -> None:
        p[P_FC] = self.fc_n


@dataclass
class ViscousFriction(Effect):
    fv_n_s_m: float = 0.0
    name: ClassVar[str] = "viscous_friction"
    linear_params: ClassVar[tuple[str, ...]] = ("fv_n_s_m",)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        return self.fv_n_s_m * np.asarray(dq, dtype=float)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        return {"fv_n_s_m": np.asarray(dq, dtype=float)}

    def to_flat(self, p: Array) -> None:
        p[P_FV] = self.fv_n_s_m


@dataclass
class MotorViscousFriction(Effect):
    """Viscous friction on the motor side of a two-mass transmission (see the module doc)."""

    fv_n_s_m: float = 0.0
    name: ClassVar[str] = "motor_viscous_friction"
    linear_params: ClassVar[tuple[str, ...]] = ("fv_n_s_m",)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        return self.fv_n_s_m * np.asarray(dq, dtype=float)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        return {"fv_n_s_m": np.asarray(dq, dtype=float)}

    def to_flat(self, p: Array) -> None:
        p[P_FV_MOTOR] = self.fv_n_s_m


@dataclass
class StribeckFriction(Effect):
    """Excess of static over Coulomb friction, decaying with speed: Fs = Fc + dfs_n."""

    dfs_n: float = 0.0
    vs_m_s: float = 0.01
    delta: float = 2.0
    name: ClassVar[str] = "stribeck_friction"
    linear_params: ClassVar[tuple[str, ...]] = ("dfs_n",)

    def shape(self, dq: Array) -> Array:
        dq = np.asarray(dq, dtype=float)
        return np.exp(-((np.abs(dq) / self.vs_m_s) ** self.delta)) * _sign(dq)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        return self.dfs_n * self.shape(dq)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        return {"dfs_n": self.shape(dq)}

    def to_flat(self, p: Array) -> None:
        p[P_STR_DFS] = self.dfs_n
        p[P_STR_VS] = self.vs_m_s
        p[P_STR_DELTA] = self.delta


@dataclass
class AsymmetricFriction(Effect):
    """Direction-dependent friction: Fc+ = Fc + dfc_n, Fc- = Fc - dfc_n, same for Fv."""

    dfc_n: float = 0.0
    dfv_n_s_m: float = 0.0
    name: ClassVar[str] = "asymmetric_friction"
    linear_params: ClassVar[tuple[str, ...]] = ("dfc_n", "dfv_n_s_m")

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        dq = np.asarray(dq, dtype=float)
        return self.dfc_n * np.abs(_sign(dq)) + self.dfv_n_s_m * np.abs(dq)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        dq = np.asarray(dq, dtype=float)
        return {"dfc_n": np.abs(_sign(dq)), "dfv_n_s_m": np.abs(dq)}

    def to_flat(self, p: Array) -> None:
        p[P_ASYM_FC] = self.dfc_n
        p[P_ASYM_FV] = self.dfv_n_s_m


@dataclass
class Cogging(Effect):
    """Cogging, or a linear motor's force ripple: ``A(v) sin(2 pi q / period_m + phase_rad)``,
    periodic in position. ``A(v) = amplitude_n / (1 + |v| / half_amplitude_speed_m_s)``: the
    amplitude at rest, falling with speed to half at ``half_amplitude_speed_m_s`` (the book's
    linear-motor ripple, 2.130; seed-machines.md 1.1: "amplitude falls with speed", no law
    given). ``half_amplitude_speed_m_s = 0`` (the default): a fixed amplitude."""

    amplitude_n: float = 0.0
    period_m: float = 0.01
    phase_rad: float = 0.0
    half_amplitude_speed_m_s: float = 0.0
    name: ClassVar[str] = "cogging"
    linear_params: ClassVar[tuple[str, ...]] = ("a_sin_n", "a_cos_n")

    def params(self) -> dict[str, float]:
        # without a fall the parameters are today's cogging's (reports, the twin's fits and the
        # master's model, which has no fall, compare them key for key)
        out = super().params()
        if out["half_amplitude_speed_m_s"] == 0.0:
            del out["half_amplitude_speed_m_s"]
        return out

    def amplitude_scale(self, dq: Array) -> Array:
        """``A(v) / amplitude_n`` (1 without a fall)."""
        dq = np.asarray(dq, float)
        if self.half_amplitude_speed_m_s <= 0.0:
            return np.ones_like(dq)
        return 1.0 / (1.0 + np.abs(dq) / self.half_amplitude_speed_m_s)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        return self.amplitude_n * self.amplitude_scale(dq) * np.sin(
            2 * np.pi * np.asarray(q, float) / self.period_m + self.phase_rad)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        # amplitude/phase enter linearly as A sin + B cos (the fall, fixed, scales both); see
        # set_linear
        x = 2 * np.pi * np.asarray(q, float) / self.period_m
        scale = self.amplitude_scale(np.broadcast_to(np.asarray(dq, float), np.shape(x)))
        return {"a_sin_n": scale * np.sin(x), "a_cos_n": scale * np.cos(x)}

    def set_linear(self, a_sin_n: float, a_cos_n: float) -> None:
        self.amplitude_n = float(np.hypot(a_sin_n, a_cos_n))
        self.phase_rad = float(np.arctan2(a_cos_n, a_sin_n))

    def to_flat(self, p: Array) -> None:
        p[P_COG_AMP] = self.amplitude_n
        p[P_COG_PERIOD] = self.period_m
        p[P_COG_PHASE] = self.phase_rad
        p[P_COG_HALF_SPEED] = self.half_amplitude_speed_m_s


@dataclass
class PositionSpring(Effect):
    k_n_m: float = 0.0
    q0_m: float = 0.0
    name: ClassVar[str] = "position_spring"
    linear_params: ClassVar[tuple[str, ...]] = ("k_n_m",)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        return self.k_n_m * (np.asarray(q, float) - self.q0_m)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        return {"k_n_m": np.asarray(q, float) - self.q0_m}

    def to_flat(self, p: Array) -> None:
        p[P_SPRING_K] = self.k_n_m
        p[P_SPRING_Q0] = self.q0_m


@dataclass
class ForceOffset(Effect):
    offset_n: float = 0.0
    name: ClassVar[str] = "force_offset"
    linear_params: ClassVar[tuple[str, ...]] = ("offset_n",)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        return np.full_like(np.asarray(q, float), self.offset_n)

    def regressors(self, q: Array, dq: Array, ddq: Array, t: Array) -> dict[str, Array]:
        return {"offset_n": np.ones_like(np.asarray(q, float))}

    def to_flat(self, p: Array) -> None:
        p[P_OFFSET] = self.offset_n


@dataclass
class ExternalForce(Effect):
    """Pulse train of amplitude_n (N); at_drive=1 adds it to the drive voltage (as EMPS pulses)."""

    amplitude_n: float = 0.0
    onset_s: float = 0.0
    width_s: float = 0.1
    period_s: float = 0.0
    count: float = 0.0
    at_drive: float = 1.0
    name: ClassVar[str] = "external_force"

    @property
    def structural(self) -> bool:  # type: ignore[override]
        return self.at_drive >= 0.5

    def template(self, t: Array) -> Array:
        t = np.asarray(t, float)
        tau = t - self.onset_s
        if self.period_s > 0:
            n = np.floor(tau / self.period_s)
            tau = tau - n * self.period_s
            ok = (self.count <= 0) | (n < self.count)
        else:
            ok = np.ones_like(t, bool)
        return ((t >= self.onset_s) & (tau < self.width_s) & ok).astype(float)

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        if self.at_drive >= 0.5:
            return np.zeros_like(np.asarray(t, float))
        return -self.amplitude_n * self.template(t)

    def to_flat(self, p: Array) -> None:
        p[P_EXT_AMP] = self.amplitude_n
        p[P_EXT_ONSET] = self.onset_s
        p[P_EXT_WIDTH] = self.width_s
        p[P_EXT_PERIOD] = self.period_s
        p[P_EXT_COUNT] = self.count
        p[P_EXT_AT_DRIVE] = self.at_drive


@dataclass
class TimeDelay(Effect):
    delay_samples: float = 0.0
    name: ClassVar[str] = "time_delay"
    structural: ClassVar[bool] = True

    def to_flat(self, p: Array) -> None:
        p[P_DELAY] = self.delay_samples


@dataclass
class Backlash(Effect):
    gap_m: float = 0.0
    load_mass_fraction: float = 0.5
    contact_frequency_hz: float = 150.0
    name: ClassVar[str] = "backlash"
    structural: ClassVar[bool] = True

    def to_flat(self, p: Array) -> None:
        p[P_BL_GAP] = self.gap_m
        p[P_BL_RATIO] = self.load_mass_fraction
        p[P_BL_FREQ] = self.contact_frequency_hz


@dataclass
class Resonance(Effect):
    """Two-mass flexible mode: free-free frequency, damping ratio, load mass / total mass."""

    frequency_hz: float = 50.0
    damping_ratio: float = 0.05
    load_mass_fraction: float = 0.5
    name: ClassVar[str] = "resonance"
    structural: ClassVar[bool] = True

    def to_flat(self, p: Array) -> None:
        p[P_RES_FREQ] = self.frequency_hz
        p[P_RES_ZETA] = self.damping_ratio
        p[P_RES_RATIO] = self.load_mass_fraction


@dataclass
class Saturation(Effect):
    umax_v: float = DEFAULT_UMAX_V
    name: ClassVar[str] = "saturation"
    structural: ClassVar[bool] = True

    def to_flat(self, p: Array) -> None:
        p[P_UMAX] = self.umax_v


@dataclass
class Quantisation(Effect):
    counts_per_m: float = 0.0
    name: ClassVar[str] = "quantisation"
    structural: ClassVar[bool] = True

    def to_flat(self, p: Array) -> None:
        p[P_QUANT] = self.counts_per_m


@dataclass
class LuGreFriction(Effect):
    """Dynamic pre-sliding friction (LuGre). Replaces Coulomb/Stribeck when used."""

    sigma0_n_m: float = 1e5
    sigma1_n_s_m: float = 300.0
    fc_n: float = 0.0
    fs_n: float = 0.0
    vs_m_s: float = 0.01
    name: ClassVar[str] = "lugre_friction"
    structural: ClassVar[bool] = True  # has its own state, simulated in plant_substep

    def force(self, q: Array, dq: Array, t: Array) -> Array:
        # steady-state (sliding) characteristic, what the state converges to at constant speed
        dq = np.asarray(dq, float)
        g = self.fc_n + (self.fs_n - self.fc_n) * np.exp(-((dq / self.vs_m_s) ** 2))
        return g * _sign(dq)

    def to_flat(self, p: Array) -> None:
        p[P_LUGRE_S0] = self.sigma0_n_m
        p[P_LUGRE_S1] = self.sigma1_n_s_m
        p[P_LUGRE_FC] = self.fc_n
        p[P_LUGRE_FS] = self.fs_n
        p[P_LUGRE_VS] = self.vs_m_s


@dataclass
class Linkage(Effect):
    """A joint driven through an inverted slider-crank (see :func:`linkage_travel`).

    ``arm_m`` is the arm radius r (the zero-angle ratio is ``2 pi r / lead`` motor radians per
    joint radian), ``pivot_distance_m`` the trunnion-to-joint distance a (> r). The load
    coordinate is ``r * theta`` (m); needs ``resonance`` for the transmission's compliance.
    """

    arm_m: float = 0.05
    pivot_distance_m: float = 0.2
    name: ClassVar[str] = "linkage"
    structural: ClassVar[bool] = True

    def to_flat(self, p: Array) -> None:
        if not self.pivot_distance_m > self.arm_m > 0.0:
            raise ValueError(f"linkage: pivot_distance_m ({self.pivot_distance_m}) must exceed "
                             f"arm_m ({self.arm_m}) > 0")
        p[P_LINK_ARM] = self.arm_m
        p[P_LINK_PIVOT] = self.pivot_distance_m

    def joint_angle_rad(self, q_load_m: float) -> float:
        """The joint angle of a load coordinate (rad)."""
        return q_load_m / self.arm_m

    def screw_travel_m(self, q_load_m: float) -> float:
        """The screw extension (from its zero-angle length) that meets ``q_load_m`` (m)."""
        return float(linkage_travel(q_load_m, self.arm_m, self.pivot_distance_m)[0])

    def ratio(self, q_load_m: float) -> float:
        """d(screw travel)/d(load coordinate): 1 at zero angle."""
        return float(linkage_travel(q_load_m, self.arm_m, self.pivot_distance_m)[1])

    def load_for_travel_m(self, x_m: float) -> float:
        """Inverse of :meth:`screw_travel_m` (Newton's method; the travel is monotonic over
        the arm's useful range), m."""
        q = x_m
        for _ in range(50):
            x, rho = linkage_travel(q, self.arm_m, self.pivot_distance_m)
            step = (x - x_m) / rho
            q -= step
            if abs(step) < 1e-15:
                break
        return q


EFFECTS: dict[str, type[Effect]] = {
    cls.name: cls
    for cls in (
        CoulombFriction,
        ViscousFriction,
        StribeckFriction,
        AsymmetricFriction,
        Backlash,
        Cogging,
        Resonance,
        PositionSpring,
        ForceOffset,
        TimeDelay,
        ExternalForce,
        Saturation,
        Quantisation,
        LuGreFriction,
        Linkage,
        MotorViscousFriction,
    )
}


def effect_from_dict(name: str, params: dict[str, float] | None = None) -> Effect:
    """Build an effect from its vocabulary name and parameters (as written by ``to_dict``)."""
    if name not in EFFECTS:
        raise KeyError(f"unknown effect {name!r}; known: {', '.join(sorted(EFFECTS))}")
    cls = EFFECTS[name]
    allowed = {f.name for f in fields(cls)}
    params = dict(params or {})
    unknown = set(params) - allowed
    if unknown:
        raise KeyError(f"effect {name!r} has no parameter(s) {sorted(unknown)}; has {sorted(allowed)}")
    return cls(**{k: float(v) for k, v in params.items()})


def model_to_flat(mass_kg: float, effects: list[Effect], umax_v: float = DEFAULT_UMAX_V) -> Array:
    """Flat float64 parameter vector (``P_*`` slots) for the compiled kernels."""
    p = np.zeros(N_FLAT)
    p[P_MASS] = mass_kg
    p[P_STR_DELTA] = 2.0
    p[P_EXT_AT_DRIVE] = 1.0
    p[P_BL_RATIO] = 0.5
    p[P_BL_FREQ] = 150.0
    p[P_RES_RATIO] = 0.5
    p[P_UMAX] = umax_v
    for e in effects:
        e.to_flat(p)
    if p[P_LINK_ARM] > 0.0 and not (p[P_RES_FREQ] > 0.0 or p[P_BL_GAP] > 0.0):
        raise ValueError("linkage needs the two-mass model: add resonance (the transmission's "
                         "compliance) or backlash")
    return p
