"""Generator B: fixed-step semi-implicit Euler at a sub-sample rate, Karnopp stick-slip friction.

Every sub-step of ``h = Ts / nsub`` updates the velocities from the forces at the start of the
step, then the positions from the new velocities (symplectic Euler; for the two-mass coupling it
is stable for ``omega * h < 2`` and is run at ``omega * h <= 0.05``). Dry friction follows
Karnopp's model: a body at rest stays at rest while the other forces on it are inside the
breakaway band, and a body whose velocity would change sign within a step stops there. The
transport delay is resolved on the sub-step grid, and a load-side pulse force is evaluated at
every sub-step. The loop is compiled with numba (its own code: nothing of the drive's kernels).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tests.twin.generators.spec import Loop, Plant, Sensors


@njit(cache=True)
def _pulse(t: float, onset: float, width: float, period: float, count: float) -> float:
    if t < onset:
        return 0.0
    tau = t - onset
    if period > 0.0:
        n = math.floor(tau / period)
        if count > 0 and n >= count:
            return 0.0
        tau -= n * period
    return 1.0 if tau < width else 0.0


@njit(cache=True)
def _slide(v: float, f_other: float, mass: float, h: float, c: np.ndarray) -> float:
    """Velocity after one step of the body carrying the friction (Karnopp).

    ``c`` = [fv, fc, dfc, dfv, dfs, vs, delta, breakaway+, breakaway-]."""
    if v == 0.0:
        if c[8] <= f_other <= c[7]:
            return 0.0
        s = 1.0 if f_other > c[7] else -1.0
    else:
        s = 1.0 if v > 0.0 else -1.0
    ff = (c[0] + s * c[3]) * v + s * c[1] + c[2]
    if c[4] != 0.0:
        ff += s * c[4] * math.exp(-((abs(v) / c[5]) ** c[6]))
    vn = v + h * (f_other - ff) / mass
    return vn if vn * s > 0.0 else 0.0


@njit(cache=True)
def _run(qg: np.ndarray, c: np.ndarray, e: np.ndarray, loop: np.ndarray, cpm: float,
         nsub: int) -> tuple[np.ndarray, np.ndarray]:
    """The closed loop; ``e`` = [m, cog_a, cog_p, cog_ph, k_sp, q0_sp, off, ext_amp, onset,
    width, period, count, at_drive, delay, r, w, zeta, gap, two], ``loop`` = [kp, kv, gtau,
    umax, ts]."""
    m, cog_a, cog_p, cog_ph, k_sp, q0_sp, off = e[0], e[1], e[2], e[3], e[4], e[5], e[6]
    ext_amp, onset, width, period, count = e[7], e[8], e[9], e[10], e[11]
    at_drive, delay, r, w, zeta, gap, two = e[12] >= 0.5, e[13], e[14], e[15], e[16], e[17], e[18] > 0.5
    kp, kv, gtau, umax, ts = loop[0], loop[1], loop[2], loop[3], loop[4]
    h = ts / nsub
    two_pi = 2 * math.pi
    m1, m2 = m * (1 - r), m * r
    mu = m1 * m2 / m
    k_c, c_c = w * w * mu, 2 * zeta * w * mu
    half = 0.5 * gap
    n = len(qg)
    qm = np.empty(n)
    u = np.empty(n)
    q1 = v1 = q2 = v2 = 0.0
    qm1 = qm2 = 0.0
    for k in range(n):
        tk = k * ts
        qmk = math.floor(q1 * cpm + 0.5) / cpm if cpm > 0 else q1
        uk = kp * kv * (qg[k] - qmk) - kv * (qmk - qm2) / (2 * ts)
        if at_drive and ext_amp != 0.0:
            uk += ext_amp / gtau * _pulse(tk, onset, width, period, count)
        uk = min(max(uk, -umax), umax)
        qm[k] = qmk
        u[k] = uk
        qm2 = qm1
        qm1 = qmk
        for j in range(nsub):
            t = tk + j * h
            # transport delay: the voltage that left the controller delay*Ts ago
            src = int(math.floor(k + j / nsub - delay + 1e-9))
            f_drive = gtau * u[src] if src >= 0 else 0.0
            f_ext = 0.0
            if ext_amp != 0.0 and not at_drive:
                f_ext = ext_amp * _pulse(t, onset, width, period, count)
            cog = cog_a * math.sin(two_pi * q1 / cog_p + cog_ph) if cog_a != 0.0 else 0.0
            if two:
                x = q1 - q2
                if x > half:
                    fk = k_c * (x - half) + c_c * (v1 - v2)
                elif x < -half:
                    fk = k_c * (x + half) + c_c * (v1 - v2)
                else:
                    fk = 0.0
                v1 += h * (f_drive - fk - cog) / m1
                v2 = _slide(v2, fk + f_ext - k_sp * (q2 - q0_sp) - off, m2, h, c)
                q1 += h * v1
                q2 += h * v2
            else:
                v1 = _slide(v1, f_drive + f_ext - cog - k_sp * (q1 - q0_sp) - off, m, h, c)
                q1 += h * v1
    return qm, u


def simulate(plant: Plant, loop: Loop, sensors: Sensors, qg: np.ndarray, seed: int,
             min_substeps: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop run: (measured position qm in m, recorded voltage vir in V)."""
    g = plant.get
    fv, fc = g("viscous_friction", "fv_n_s_m"), g("coulomb_friction", "fc_n")
    dfc, dfv = g("asymmetric_friction", "dfc_n"), g("asymmetric_friction", "dfv_n_s_m")
    dfs = g("stribeck_friction", "dfs_n")
    # breakaway forces of the two directions (the friction law at v = 0+ and 0-)
    c = np.array([fv, fc, dfc, dfv, dfs, g("stribeck_friction", "vs_m_s", 0.01),
                  g("stribeck_friction", "delta", 2.0), fc + dfc + dfs, -fc + dfc - dfs])
    ext = plant.effects.get("external_force", {})
    r, w, zeta, gap, two = plant.two_mass()
    e = np.array([
        plant.mass_kg, g("cogging", "amplitude_n"), g("cogging", "period_m", 1.0),
        g("cogging", "phase_rad"), g("position_spring", "k_n_m"), g("position_spring", "q0_m"),
        g("force_offset", "offset_n"), float(ext.get("amplitude_n", 0.0)),
        float(ext.get("onset_s", 0.0)), float(ext.get("width_s", 0.0)),
        float(ext.get("period_s", 0.0)), float(ext.get("count", 0.0)),
        float(ext.get("at_drive", 1.0)), g("time_delay", "delay_samples"), r, w, zeta, gap, two,
    ])
    lp = np.array([loop.kp_1_s, loop.kv_v_s_m, loop.gtau_n_v, loop.umax_v, loop.ts_s])
    nsub = max(min_substeps, int(math.ceil(w * loop.ts_s / 0.05)))
    qm, u = _run(np.ascontiguousarray(qg, dtype=np.float64), c, e, lp, sensors.counts_per_m, nsub)
    rng = np.random.default_rng(seed)
    return qm, u + rng.normal(0.0, sensors.voltage_noise_v, len(qg))
