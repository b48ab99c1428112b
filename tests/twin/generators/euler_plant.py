"""Generator B: fixed-step semi-implicit Euler at a sub-sample rate, Karnopp stick-slip friction.

Every sub-step of ``h = Ts / nsub`` updates the velocities from the forces at the start of the
step, then the positions from the new velocities (symplectic Euler; for the two-mass coupling it
is stable for ``omega * h < 2`` and is run at ``omega * h <= 0.05``). Dry friction follows
Karnopp's model: a body at rest stays at rest while the other forces on it are inside the
breakaway band, and a body whose velocity would change sign within a step stops there. The
transport delay is resolved on the sub-step grid, and a load-side pulse force is evaluated at
every sub-step. Plain Python floats: slow (about half a second per 6 s record) but obviously
nothing but the laws written below.
"""

from __future__ import annotations

import math

import numpy as np

from tests.twin.generators.spec import Loop, Plant, Sensors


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


def simulate(plant: Plant, loop: Loop, sensors: Sensors, qg: np.ndarray, seed: int,
             min_substeps: int = 20) -> tuple[np.ndarray, np.ndarray]:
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
    onset, width = float(ext.get("onset_s", 0.0)), float(ext.get("width_s", 0.0))
    period, count = float(ext.get("period_s", 0.0)), float(ext.get("count", 0.0))
    at_drive = float(ext.get("at_drive", 1.0)) >= 0.5
    delay = g("time_delay", "delay_samples")
    r, w, zeta, gap, two = plant.two_mass()
    kp, kv, gtau, umax, ts = loop.kp_1_s, loop.kv_v_s_m, loop.gtau_n_v, loop.umax_v, loop.ts_s
    cpm = sensors.counts_per_m
    nsub = max(min_substeps, int(math.ceil(w * ts / 0.05)))
    h = ts / nsub
    two_pi = 2 * math.pi

    # breakaway forces of the two directions (the friction law at v = 0+ and 0-)
    brk_pos = fc + dfc + dfs
    brk_neg = -fc + dfc - dfs

    def slide(v: float, f_other: float, mass: float) -> float:
        """Velocity after one step of the body carrying the friction (Karnopp)."""
        if v == 0.0:
            if brk_neg <= f_other <= brk_pos:
                return 0.0
            s = 1.0 if f_other > brk_pos else -1.0
        else:
            s = 1.0 if v > 0.0 else -1.0
        speed = abs(v)
        ff = (fv + s * dfv) * v + s * fc + dfc
        if dfs != 0.0:
            ff += s * dfs * math.exp(-((speed / vs) ** delta))
        vn = v + h * (f_other - ff) / mass
        return vn if vn * s > 0.0 else 0.0

    if two:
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
        if at_drive and ext_amp:
            uk += ext_amp / gtau * _pulse(tk, onset, width, period, count)
        uk = min(max(uk, -umax), umax)
        qm[k], u[k] = qmk, uk
        qm2, qm1 = qm1, qmk
        for j in range(nsub):
            t = tk + j * h
            # transport delay: the voltage that left the controller delay*Ts ago
            src = math.floor(k + j / nsub - delay + 1e-9)
            f_drive = gtau * u[src] if src >= 0 else 0.0
            f_ext = ext_amp * _pulse(t, onset, width, period, count) if (ext_amp and not at_drive) else 0.0
            cog = cog_a * math.sin(two_pi * q1 / cog_p + cog_ph) if cog_a else 0.0
            if two:
                x = q1 - q2
                if x > half:
                    fk = k_c * (x - half) + c_c * (v1 - v2)
                elif x < -half:
                    fk = k_c * (x + half) + c_c * (v1 - v2)
                else:
                    fk = 0.0
                v1 += h * (f_drive - fk - cog) / m1
                v2 = slide(v2, fk + f_ext - k_sp * (q2 - q0_sp) - off, m2)
                q1 += h * v1
                q2 += h * v2
            else:
                v1 = slide(v1, f_drive + f_ext - cog - k_sp * (q1 - q0_sp) - off, m)
                q1 += h * v1
    rng = np.random.default_rng(seed)
    return qm, u + rng.normal(0.0, sensors.voltage_noise_v, n)
