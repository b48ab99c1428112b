"""Closed-loop replay of an experiment: the EMPS controller driving the effect-library plant.

Per sample k (period Ts, 1 kHz for EMPS), in this order:

1. the encoder reads ``qm(k) = quantise(q_motor)``;
2. the controller computes ``u = kp*kv*(qg(k) - qm(k)) - kv*dq_f`` with
   ``dq_f = (qf(k) - qf(k-1)) / Ts``, ``qf(k) = 0.5 qm(k) + 0.5 qm(k-1)``;
3. the known disturbance (volts, e.g. EMPS ``pulses_N``) and an at-drive external force are
   added and the sum is clipped to ``+/- umax`` (:func:`drives.plant.effects.drive_voltage`);
   this total is what the recording calls ``vir``;
4. the drive force ``gtau * u(k - delay)`` is held for one sample (zero-order hold) while the
   mechanics advance in ``nsub`` fixed sub-steps (:func:`drives.plant.effects.plant_substep`);
   a fractional delay shifts the instant the held force changes, as a transport delay does
   (``u(k - d0 - 1)`` for the first ``frac`` of the sample, then ``u(k - d0)``; the sub-step
   the change falls in is split there). A blend of the two held for the whole sample, as
   before, has the same impulse but not the same timing: on generated delayed loops the true
   model's validation error fell with the shifted hold (0.37 -> 0.28 %, 1.12 -> 0.84 %,
   benchmark seeds time_delay#2000029 and #2000034), and nothing changed without a delay.
   On the rigid body each sub-step is the exact solution of ``M dv/dt = F - Fv v - F_dry``
   with the position-dependent forces held, plus a stick/slip switch for dry friction; so a
   rigid body under forces that hold over the sample (mass, viscous and Coulomb friction,
   asymmetry, offset, a drive-side pulse) is integrated exactly in one step, reversals
   included; with position- or speed-dependent forces (cogging, spring, Stribeck) the default
   of 3 sub-steps matches 40 to 0.05 % of the voltage or better (EMPS estimation run: a
   2.5 mm cogging of 1.5 N 0.050 %, a Stribeck term at 5 mm/s 0.026 %, a spring 0.0005 %;
   at 5 sub-steps 0.029, 0.015 and 0.0003 %, for two thirds more work). Time-dependent load forces
   (a load-side pulse train) are taken at the middle of each sub-step, so a pulse edge is
   placed to within half a sub-step without bias. The two-mass structures (resonance,
   backlash) raise the sub-step count so that ``omega * h <= 0.1``.

The replay starts in the state the record starts in (:func:`initial_state`: position,
velocity and the two readings before the first sample, from the record's first samples), so
a record that begins in motion replays without a start transient.

Everything is fixed-step and deterministic; the whole record runs in one compiled call, and
:func:`replay_batch` runs many parameter vectors in parallel (finite-difference Jacobians and
scans of the fit). Replays already made are kept in memory (:func:`simulate_flat`,
:func:`simulate_batch_u`) keyed by the record's content and the parameter vector.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from drives.plant import effects as _effects_module
from drives.plant.effects import (
    DEFAULT_UMAX_V,
    P_BL_FREQ,
    P_BL_GAP,
    P_COG_AMP,
    P_DELAY,
    P_EXT_AMP,
    P_EXT_AT_DRIVE,
    P_LUGRE_S0,
    P_QUANT,
    P_RES_FREQ,
    P_SPRING_K,
    P_STR_DFS,
    Effect,
    drive_voltage,
    model_to_flat,
    plant_substep,
    quantise,
)
from drives.plant.kernel import stamp_cache_with_sources
from twin.datasets import Experiment
from twin.drive_replay import DriveExperiment

DEFAULT_NSUB = 3


@njit(cache=True)
def replay_kernel(
    qg: np.ndarray,
    known_v: np.ndarray,
    ts: float,
    kp: float,
    kv: float,
    gtau: float,
    p: np.ndarray,
    nsub: int,
    q0: float,
    v0: float,
    q_1: float,
    q_2: float,
) -> tuple[np.ndarray, np.ndarray]:
    n = qg.shape[0]
    qm_out = np.empty(n)
    u_out = np.empty(n)
    state = np.zeros(5)
    state[0] = q0
    state[1] = v0
    state[2] = q0
    state[3] = v0
    h = ts / nsub
    # the encoder's readings one and two samples before the record (the velocity filter's taps)
    qm1 = quantise(q_1, p[P_QUANT])
    qm2 = quantise(q_2, p[P_QUANT])
    # the explicit spring coupling of the two-mass model wants omega*h <= 0.1
    w = 0.0
    if p[P_RES_FREQ] > 0.0:
        w = 2.0 * math.pi * p[P_RES_FREQ]
    elif p[P_BL_GAP] > 0.0:
        w = 2.0 * math.pi * p[P_BL_FREQ]
    nsub = max(nsub, int(math.ceil(10.0 * w * ts)))
    # a rigid body whose forces do not change with position, speed or time inside a sample is
    # integrated exactly by one step (plant_substep: exact linear motion, stick/slip and a
    # reversal inside the step): sub-steps only for cogging, a spring, Stribeck friction,
    # LuGre and a load-side pulse train
    if (w == 0.0 and p[P_COG_AMP] == 0.0 and p[P_SPRING_K] == 0.0 and p[P_STR_DFS] == 0.0
            and p[P_LUGRE_S0] == 0.0 and not (p[P_EXT_AMP] != 0.0 and p[P_EXT_AT_DRIVE] < 0.5)):
        nsub = 1
    h = ts / nsub
    d = max(p[P_DELAY], 0.0)
    d0 = int(math.floor(d))
    frac = d - d0
    # a transport delay shifts the instants at which the held force changes: for the first
    # frac of a sample the older voltage still acts, then the newer one
    split = frac * ts
    for k in range(n):
        t = k * ts
        qmk = quantise(state[0], p[P_QUANT])
        dqf = 0.5 * (qmk - qm2) / ts
        u_ctrl = kp * kv * (qg[k] - qmk) - kv * dqf
        u = drive_voltage(u_ctrl, t, known_v[k], gtau, p)
        qm_out[k] = qmk
        u_out[k] = u
        ia = k - d0
        ib = ia - 1
        ua = u_out[ia] if ia >= 0 else u_out[0]
        ub = u_out[ib] if ib >= 0 else u_out[0]
        fa = gtau * ua
        fb = gtau * ub
        for j in range(nsub):
            t0 = j * h
            if split <= t0:
                plant_substep(state, fa, t + t0 + 0.5 * h, h, p)
            elif split >= t0 + h:
                plant_substep(state, fb, t + t0 + 0.5 * h, h, p)
            else:
                h1 = split - t0
                plant_substep(state, fb, t + t0 + 0.5 * h1, h1, p)
                plant_substep(state, fa, t + split + 0.5 * (h - h1), h - h1, p)
        qm2 = qm1
        qm1 = qmk
    return qm_out, u_out


@njit(cache=True, parallel=True)
def replay_batch(
    qg: np.ndarray,
    known_v: np.ndarray,
    ts: float,
    kp: float,
    kv: float,
    gtau: float,
    ps: np.ndarray,
    nsub: int,
    q0: float,
    v0: float,
    q_1: float,
    q_2: float,
) -> np.ndarray:
    """Replay one record under many parameter vectors (rows of ps) in parallel: voltages."""
    m = ps.shape[0]
    out = np.empty((m, qg.shape[0]))
    for i in prange(m):
        _, u = replay_kernel(qg, known_v, ts, kp, kv, gtau, ps[i], nsub, q0, v0, q_1, q_2)
        out[i] = u
    return out


@dataclass
class Simulation:
    t: np.ndarray
    q: np.ndarray  # simulated measured position, m
    u: np.ndarray  # simulated applied voltage (comparable with vir), V


#: samples at the start of a record from which its initial state is taken
INITIAL_STATE_SAMPLES = 5


def initial_state(exp: Experiment) -> tuple[float, float, float, float]:
    """Position and velocity at the first sample, and the positions one and two samples before.

    A record may start in motion, and accelerating (EMPS: 6.4 mm/s and 0.8 m/s^2 at t = 0). A
    quadratic through the first :data:`INITIAL_STATE_SAMPLES` positions gives the velocity at
    the first sample and the two readings before it, which the controller's velocity filter
    uses at once. A straight line through the same samples gave the velocity at their middle,
    8.0 mm/s instead of the 6.4 that the recorded voltage implies (the law inverted for
    qm(-1) and qm(-2)): the replay then started with a 0.57 V error that rang for 40 ms
    (EMPS estimation run: u 3.718 % with the line, 3.682 % with the quadratic). A record at
    rest gives the rest state, as before.
    """
    q0 = float(exp.qm[0])
    m = min(INITIAL_STATE_SAMPLES, exp.n)
    if m < 2:
        return q0, 0.0, q0, q0
    # in samples from the first one, so that the fit is well conditioned
    c = np.polyfit(np.arange(m, dtype=float), exp.qm[:m] - q0, 2 if m >= 3 else 1)
    at = np.polyval(c, [0.0, -1.0, -2.0])
    v0 = float(np.polyval(np.polyder(c), 0.0)) / exp.ts
    return q0, v0, q0 + float(at[1] - at[0]), q0 + float(at[2] - at[0])


# ----------------------------------------------------------------------------------------------
# Replays already made. A fit and a diagnosis ask for the same replay many times (the base
# point of every finite-difference Jacobian is the residual least_squares has just evaluated;
# the error of one model is asked for by several steps): 16 % of the replays of an EMPS
# identification. They are kept, keyed by the record's content and the parameter vector, so a
# repeat costs a hash instead of a replay. The arrays handed out are read-only: a caller that
# wrote into one would change what the next caller gets.
# ----------------------------------------------------------------------------------------------
_CACHE_ENTRIES = 96
_cache: OrderedDict[tuple[bytes, bytes], tuple[np.ndarray | None, np.ndarray]] = OrderedDict()


def _record_key(exp: Experiment, known: np.ndarray, nsub: int,
                state: tuple[float, float, float, float]) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(exp.qg, dtype=np.float64).data)
    h.update(np.ascontiguousarray(known, dtype=np.float64).data)
    h.update(np.array([exp.ts, exp.kp, exp.kv, exp.gtau, float(nsub), *state]).data)
    return h.digest()


def _cache_get(key: tuple[bytes, bytes], need_q: bool) -> tuple[np.ndarray | None, np.ndarray] | None:
    hit = _cache.get(key)
    if hit is None or (need_q and hit[0] is None):
        return None
    _cache.move_to_end(key)
    return hit


def _cache_put(key: tuple[bytes, bytes], q: np.ndarray | None, u: np.ndarray) -> None:
    for a in (q, u):
        if a is not None:
            a.setflags(write=False)
    _cache[key] = (q, u)
    _cache.move_to_end(key)
    while len(_cache) > _CACHE_ENTRIES:
        _cache.popitem(last=False)


def clear_replay_cache() -> None:
    """Forget every replay kept (for timing a fit from cold)."""
    _cache.clear()


@dataclass
class _Record:
    """What a replay of ``exp`` takes besides the parameters, and its cache key."""

    qg: np.ndarray
    known: np.ndarray
    ts: float
    kp: float
    kv: float
    gtau: float
    state: tuple[float, float, float, float]
    key: bytes

    @classmethod
    def of(cls, exp: Experiment, use_known: bool, nsub: int) -> _Record:
        # Every replay of an identification asks, for the same record (1 ms each on EMPS: the
        # content hash and the initial-state fit): kept on the record while it holds the same
        # arrays and settings (as Experiment.ts keeps its period; a changed record is a new one)
        arrays = (exp.qg, exp.qm, exp.t, exp.known_v)
        settings = (exp.kp, exp.kv, exp.gtau, use_known, nsub)
        kept = exp.__dict__.get("_replay_record")
        if kept is not None and kept[1] == settings and all(a is b for a, b in zip(kept[0], arrays,
                                                                                     strict=True)):
            return kept[2]
        rec = cls._made(exp, use_known, nsub)
        exp.__dict__["_replay_record"] = (arrays, settings, rec)
        return rec

    @classmethod
    def _made(cls, exp: Experiment, use_known: bool, nsub: int) -> _Record:
        known = exp.known_v if (use_known and exp.known_v is not None) else np.zeros(exp.n)
        known = np.ascontiguousarray(known, dtype=np.float64)
        state = initial_state(exp)
        return cls(np.ascontiguousarray(exp.qg, dtype=np.float64), known, exp.ts, exp.kp,
                   exp.kv, exp.gtau, state, _record_key(exp, known, nsub, state))


def simulate_flat(
    exp: Experiment, p: np.ndarray, nsub: int = DEFAULT_NSUB, use_known: bool = True
) -> Simulation:
    if isinstance(exp, DriveExperiment):  # a fieldbus trace: the drive's own cascade
        q, f = exp.replay(p)
        return Simulation(exp.t, q, f)
    rec = _Record.of(exp, use_known, nsub)
    p = np.ascontiguousarray(p, dtype=np.float64)
    key = (rec.key, p.tobytes())
    hit = _cache_get(key, need_q=True)
    if hit is not None and hit[0] is not None:
        return Simulation(exp.t, hit[0], hit[1])
    q0, v0, q_1, q_2 = rec.state
    q, u = replay_kernel(rec.qg, rec.known, rec.ts, rec.kp, rec.kv, rec.gtau, p, int(nsub),
                         q0, v0, q_1, q_2)
    _cache_put(key, q, u)
    return Simulation(exp.t, q, u)


def simulate_batch_u(
    exp: Experiment, ps: np.ndarray, nsub: int = DEFAULT_NSUB, use_known: bool = True
) -> np.ndarray:
    """Simulated voltages for each row of ps (parameter vectors), computed in parallel; rows
    already replayed come from memory, repeated rows are replayed once."""
    if isinstance(exp, DriveExperiment):
        return exp.replay_batch(ps)
    rec = _Record.of(exp, use_known, nsub)
    ps = np.ascontiguousarray(np.atleast_2d(ps), dtype=np.float64)
    out = np.empty((ps.shape[0], exp.n))
    keys = [(rec.key, row.tobytes()) for row in ps]
    todo: dict[tuple[bytes, bytes], int] = {}
    for i, key in enumerate(keys):
        hit = _cache_get(key, need_q=False)
        if hit is not None:
            out[i] = hit[1]
        elif key not in todo:
            todo[key] = i
    if todo:
        q0, v0, q_1, q_2 = rec.state
        u = replay_batch(rec.qg, rec.known, rec.ts, rec.kp, rec.kv, rec.gtau,
                         np.ascontiguousarray(ps[list(todo.values())]), int(nsub),
                         q0, v0, q_1, q_2)
        fresh = dict(zip(todo, u, strict=True))
        for i, key in enumerate(keys):
            if key in fresh:
                out[i] = fresh[key]
        for key, ui in fresh.items():
            _cache_put(key, None, ui.copy())
    return out


def simulate(
    exp: Experiment,
    mass_kg: float,
    effects: list[Effect],
    umax_v: float = DEFAULT_UMAX_V,
    nsub: int = DEFAULT_NSUB,
    use_known: bool = True,
) -> Simulation:
    """Replay ``exp`` closed-loop with a plant of ``mass_kg`` and ``effects``."""
    return simulate_flat(exp, model_to_flat(mass_kg, effects, umax_v), nsub, use_known)


def bang_bang_reference(
    duration_s: float,
    seed: int,
    ts: float = 1e-3,
    stroke_m: float = 0.2,
    accel_m_s2: tuple[float, float] = (0.3, 2.5),
    dwell_s: tuple[float, float] = (0.05, 0.25),
) -> tuple[np.ndarray, np.ndarray]:
    """An EMPS-like excitation: point-to-point moves with bang-bang acceleration and dwells.

    Returns (t, qg). Each move has a random length inside the stroke and a random
    acceleration (log-uniform, so slow and fast moves alike), then a random dwell.
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / ts))
    t = np.arange(n) * ts
    acc = np.zeros(n)
    pos = 0.0
    k = 0
    while k < n:
        target = rng.uniform(0.0, stroke_m)
        dist = target - pos
        if abs(dist) < 0.02 * stroke_m:
            continue
        a = float(np.exp(rng.uniform(*np.log(accel_m_s2))))
        half = int(round(np.sqrt(abs(dist) / a) / ts))
        a_eff = abs(dist) / (half * ts) ** 2 if half > 0 else 0.0
        s = np.sign(dist)
        acc[k : k + half] = s * a_eff
        acc[k + half : k + 2 * half] = -s * a_eff
        k += 2 * half + int(round(rng.uniform(*dwell_s) / ts))
        pos = target
    # exact double integration of the piecewise-constant acceleration
    v = np.concatenate([[0.0], np.cumsum(acc[:-1]) * ts])
    q = np.concatenate([[0.0], np.cumsum(v[:-1] * ts + 0.5 * acc[:-1] * ts * ts)])
    return t, q


def synthesize(
    t: np.ndarray,
    qg: np.ndarray,
    mass_kg: float,
    effects: list[Effect],
    seed: int,
    kp: float = 160.18,
    kv: float = 243.45,
    gtau: float = 35.15,
    umax_v: float = DEFAULT_UMAX_V,
    voltage_noise_v: float = 0.02,
    counts_per_m: float = 2e7,
    known_v: np.ndarray | None = None,
    nsub: int = 20,
    name: str = "synthetic",
) -> Experiment:
    """A 'measured' experiment from a known plant: quantised encoder, noisy voltage record."""
    p = model_to_flat(mass_kg, effects, umax_v)
    if counts_per_m > 0:
        p[P_QUANT] = counts_per_m
    exp = Experiment(t, qg, np.zeros_like(qg), np.zeros_like(qg), kp, kv, gtau, known_v, name)
    known = known_v if known_v is not None else np.zeros_like(qg)
    q, u = replay_kernel(qg, known, float(t[1] - t[0]), kp, kv, gtau, p, nsub, 0.0, 0.0, 0.0,
                         0.0)
    rng = np.random.default_rng(seed)
    exp.qm = q
    exp.vir = u + rng.normal(0.0, voltage_noise_v, len(u))
    return exp


# these kernels inline the effect laws of drives/plant/effects.py: an edit there must be a cache
# miss here too (drives.plant.kernel.stamp_cache_with_sources)
stamp_cache_with_sources((replay_kernel, replay_batch), (_effects_module,))
