"""Generator A: a continuous-time plant integrated by LSODA, under a sampled EMPS cascade.

The mechanics are ordinary differential equations with smooth friction (``tanh(v / v_eps)``
in place of ``sign(v)``, so there is no stick state: at rest dry friction is a very stiff
viscous law, which LSODA handles by switching to its stiff (BDF) method). Between two samples
the drive force is held (zero-order hold); a transport delay of ``d`` samples shifts the
instants at which it changes, so a fractional delay splits a sample interval in two. A
load-side pulse force splits the intervals at its edges, so the integrator never steps over a
discontinuity of the input.

``scipy.integrate.ode`` (ODEPACK's LSODA) is used rather than ``solve_ivp(method="LSODA")``:
the algorithm is the same, but one solver object is re-started at every hold interval, which
costs about 0.1 ms per sample instead of 0.5 ms for building a new ``solve_ivp`` problem. The
right-hand sides are compiled with numba (their own code, nothing of the drive's kernels).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.integrate import ode

from tests.twin.generators.spec import Loop, Plant, Sensors

#: regularisation speed of the smooth dry friction, m/s
V_EPS_M_S = 5e-5


def _pulse(t: float, amp: float, onset: float, width: float, period: float, count: float) -> float:
    if amp == 0.0 or t < onset:
        return 0.0
    tau = t - onset
    if period > 0.0:
        n = math.floor(tau / period)
        if count > 0 and n >= count:
            return 0.0
        tau -= n * period
    return amp if tau < width else 0.0


def _edges(t0: float, t1: float, onset: float, width: float, period: float, count: float) -> list[float]:
    """Pulse edges strictly inside (t0, t1)."""
    out = []
    if period > 0.0:
        n0 = max(int(math.floor((t0 - onset) / period)) - 1, 0)
        n1 = int(math.floor((t1 - onset) / period)) + 1
        for n in range(n0, n1 + 1):
            if count > 0 and n >= count:
                break
            for e in (onset + n * period, onset + n * period + width):
                if t0 < e < t1:
                    out.append(e)
    else:
        out = [e for e in (onset, onset + width) if t0 < e < t1]
    return sorted(out)


F_DRIVE, F_EXT = 19, 20


@njit(cache=True)
def _friction(v: float, p: np.ndarray) -> float:
    """Smooth friction of the body that carries it (N): sign(v) -> tanh(v / V_EPS_M_S)."""
    s = math.tanh(v / V_EPS_M_S)
    f = p[6] * v + p[7] * s + p[8] * abs(s) + p[9] * v * s
    if p[10] != 0.0:
        f += p[10] * math.exp(-((abs(v) / p[11]) ** p[12])) * s
    return f


@njit(cache=True)
def _cogging(q: float, p: np.ndarray) -> float:
    return p[13] * math.sin(2 * math.pi * q / p[14] + p[15]) if p[13] != 0.0 else 0.0


@njit(cache=True)
def _rhs_rigid(_t: float, y: np.ndarray, p: np.ndarray) -> np.ndarray:
    q, v = y[0], y[1]
    a = (p[F_DRIVE] + p[F_EXT] - _friction(v, p) - _cogging(q, p) - p[16] * (q - p[17]) - p[18]) / p[0]
    return np.array([v, a])


@njit(cache=True)
def _rhs_two_mass(_t: float, y: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Motor (drive force, encoder, cogging) and load (friction, spring, offset, external
    force) coupled by a spring-damper; with a gap the coupling is a dead zone and its damping
    acts in contact only."""
    q1, v1, q2, v2 = y[0], y[1], y[2], y[3]
    x = q1 - q2
    half = p[5]
    if x > half:
        fk = p[3] * (x - half) + p[4] * (v1 - v2)
    elif x < -half:
        fk = p[3] * (x + half) + p[4] * (v1 - v2)
    else:
        fk = 0.0
    a1 = (p[F_DRIVE] - fk - _cogging(q1, p)) / p[1]
    a2 = (fk + p[F_EXT] - _friction(v2, p) - p[16] * (q2 - p[17]) - p[18]) / p[2]
    return np.array([v1, a1, v2, a2])


def simulate(plant: Plant, loop: Loop, sensors: Sensors, qg: np.ndarray, seed: int,
             rtol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop run: (measured position qm in m, recorded voltage vir in V)."""
    g = plant.get
    m = plant.mass_kg
    fv, fc, off = g("viscous_friction", "fv_n_s_m"), g("coulomb_friction", "fc_n"), g("force_offset", "offset_n")
    dfc, dfv = g("asymmetric_friction", "dfc_n"), g("asymmetric_friction", "dfv_n_s_m")
    dfs = g("stribeck_friction", "dfs_n")
    vs = g("stribeck_friction", "vs_m_s", 0.01)
    delta = g("stribeck_friction", "delta", 2.0)
    cog_a, cog_p = g("cogging", "amplitude_n"), g("cogging", "period_m", 1.0)
    cog_ph = g("cogging", "phase_rad")
    k_sp, q0_sp = g("position_spring", "k_n_m"), g("position_spring", "q0_m")
    ext = plant.effects.get("external_force", {})
    ext_amp = float(ext.get("amplitude_n", 0.0))
    ext_args = tuple(float(ext.get(k, 0.0)) for k in ("onset_s", "width_s", "period_s", "count"))
    at_drive = float(ext.get("at_drive", 1.0)) >= 0.5
    delay = g("time_delay", "delay_samples")
    d0, frac = int(math.floor(delay)), delay - math.floor(delay)
    r, w, zeta, gap, two = plant.two_mass()
    kp, kv, gtau, umax, ts = loop.kp_1_s, loop.kv_v_s_m, loop.gtau_n_v, loop.umax_v, loop.ts_s
    cpm = sensors.counts_per_m

    two_m = bool(two)
    m1, m2 = (m * (1 - r), m * r) if two_m else (m, m)
    mu = m1 * m2 / m
    # the right-hand side's constants; the last two slots are the inputs held over a piece
    prm = np.array([m, m1, m2, w * w * mu, 2 * zeta * w * mu, 0.5 * gap, fv, fc, dfc, dfv, dfs,
                    vs, delta, cog_a, cog_p, cog_ph, k_sp, q0_sp, off, 0.0, 0.0])
    y = np.zeros(4 if two_m else 2)
    solver = ode(_rhs_two_mass if two_m else _rhs_rigid)
    # max_step keeps LSODA from stepping over a short stick transient at the start of a piece
    solver.set_integrator("lsoda", rtol=rtol, atol=1e-10, nsteps=100000, max_step=ts / 2)
    solver.set_f_params(prm)
    n = len(qg)
    qm = np.empty(n)
    u = np.empty(n)
    qm1 = qm2 = 0.0
    for k in range(n):
        tk = k * ts
        q_enc = float(y[0])
        qmk = math.floor(q_enc * cpm + 0.5) / cpm if cpm > 0 else q_enc
        dq_f = (qmk - qm2) / (2 * ts)
        uk = kp * kv * (qg[k] - qmk) - kv * dq_f
        if at_drive and ext_amp:
            uk += _pulse(tk, ext_amp, *ext_args) / gtau
        uk = min(max(uk, -umax), umax)
        qm[k], u[k] = qmk, uk
        qm2, qm1 = qm1, qmk
        # the voltage acting in this interval: u[k-d0-1] until tk + frac*ts, then u[k-d0]
        ia, ib = k - d0 - 1, k - d0
        ua = u[ia] if ia >= 0 else 0.0
        ub = u[ib] if ib >= 0 else 0.0
        cuts = [tk, tk + ts]
        if frac > 0.0:
            cuts.insert(1, tk + frac * ts)
        if not at_drive and ext_amp:
            cuts = sorted(set(cuts + _edges(tk, tk + ts, *ext_args)))
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            prm[F_DRIVE] = gtau * (ua if (frac > 0.0 and a < tk + frac * ts - 1e-15) else ub)
            prm[F_EXT] = _pulse(0.5 * (a + b), ext_amp, *ext_args) if not at_drive else 0.0
            solver.set_initial_value(y, a)
            y = solver.integrate(b)
            if not solver.successful():
                raise RuntimeError(f"LSODA failed at t = {a:.4f} s")
    rng = np.random.default_rng(seed)
    return qm, u + rng.normal(0.0, sensors.voltage_noise_v, n)
