"""Residual diagnosis: one test per effect of the vocabulary, and the identification loop.

Three residuals are examined after each model step:

- ``r_id``: the inverse-dynamic residual ``gtau*vir - (M ddq + sum of load forces)`` (N) of the
  current model, on the filtered measured kinematics (samples at rest are left out: dry
  friction there is anything below breakaway). Friction-like effects (Coulomb, asymmetry,
  Stribeck, cogging, spring, offset) and a drive delay show there; a test's regression
  coefficient is the candidate's starting value.
- ``r_u``: the replay residual ``vir - u_sim`` (V). Structural effects (resonance, backlash,
  load-side external force) show there.
- ``r_c``: the controller residual ``vir - known - (kp*kv*(qg - qm) - kv*dq_f)`` (V), computed
  from the measured position alone. It is zero up to noise unless something is injected at the
  drive output (EMPS pulses) or the output clips (saturation). It does not depend on the plant.

Each test returns a candidate effect initialised from the evidence, plus a one-line evidence
string. Structural candidates (resonance, backlash) are seeded by a coarse replay scan, since
their parameters enter far from linearly. Candidates are then made comparable by one score:
the relative reduction of the estimation-set voltage error ``u`` (replay, in %) achieved by a
quick trial fit of the current model plus the candidate (a short replay fit of every parameter,
from the current values and, for linear candidates, also from a fresh IDIM-LS start; the
better one counts). ``score = 1 - relerr_u(trial) / relerr_u(current)``, so 0.3 means the
candidate removes 30 % of the remaining voltage error, whatever the effect.

The best candidate is added, every parameter is refitted (replay fit from the trial model),
and the step is kept by :func:`accept`: the validation ``u`` error (when a validation set is
given) must fall by ``ACCEPT_REL_GAIN`` = 5 % of its value, or the estimation error must fall by
5 % while the validation error does not rise by more than 1 %. Below 5 %, measurement noise and
over-fitting are as likely as a real cause. If the best candidate is refused the next two are
tried. Candidates that did not help are set aside until the model changes; more specific
hypotheses wait for the simpler one they extend (``PREREQUISITES``: asymmetry after the offset,
Stribeck after Coulomb). The loop stops when no candidate passes, or when the estimation error
is within ``NOISE_STOP`` = 1.3x the floor that the voltage noise alone sets (:func:`noise_floor_u`,
from the spread of ``r_c``), since nothing is left to explain there. A last longer replay fit
polishes the final model.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import welch

from drives.plant.effects import (
    AsymmetricFriction,
    Backlash,
    Cogging,
    CoulombFriction,
    Effect,
    ExternalForce,
    ForceOffset,
    PositionSpring,
    Resonance,
    Saturation,
    StribeckFriction,
    TimeDelay,
)
from twin.datasets import Experiment
from twin.fit import (
    IdimData,
    IdimResult,
    Model,
    errors,
    idim_data,
    idim_fit,
    inverse_residual,
    replay,
    rest_speed,
    sim_fit,
)
from twin.metrics import relerr
from twin.replay import simulate_batch_u

_EDGE = 30
ACCEPT_REL_GAIN = 0.05
#: stop when the estimation u error is within this factor of the voltage-noise floor
NOISE_STOP = 1.3
VAL_TOLERANCE = 0.01
MIN_SCORE = 0.01
MAX_STEPS = 8
TRIAL_NFEV = 8
REFIT_NFEV = 12
TRIAL_SAMPLES = 8000
SCAN_SAMPLES = 5000


def controller_law(exp: Experiment) -> np.ndarray:
    """The EMPS controller output from the measured position (V), before saturation."""
    qm = exp.qm
    qm2 = np.concatenate([[qm[0], qm[0]], qm[:-2]])
    dqf = 0.5 * (qm - qm2) / exp.ts
    return exp.kp * exp.kv * (exp.qg - qm) - exp.kv * dqf


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) + 1e-15


def _r2(r: np.ndarray, cols: np.ndarray) -> tuple[float, np.ndarray]:
    """Fraction of var(r) explained by the columns, and the coefficients."""
    coef, *_ = np.linalg.lstsq(cols, r, rcond=None)
    fit = cols @ coef
    return float(fit @ fit) / max(float(r @ r), 1e-300), coef


@dataclass
class Residuals:
    d: IdimData
    r_id: np.ndarray  # N
    r_u: np.ndarray  # V
    r_q: np.ndarray  # m
    r_c: np.ndarray  # V
    law: np.ndarray  # V
    model_force: np.ndarray  # N, inverse-dynamic model force
    moving: np.ndarray  # samples where the axis moves and the filter has settled


def residuals(model: Model, exp: Experiment, use_known: bool = True) -> Residuals:
    d = idim_data(exp)
    r_id = inverse_residual(model, d)
    sim = replay(model, exp, use_known=use_known)
    known = exp.known_v if (use_known and exp.known_v is not None) else 0.0
    law = controller_law(exp)
    r_c = exp.vir - known - np.clip(law, -model.umax_v, model.umax_v)
    moving = np.abs(d.dq) > rest_speed(d.dq)
    moving[:_EDGE] = False
    moving[-_EDGE:] = False
    return Residuals(d, r_id, exp.vir - sim.u, exp.qm - sim.q, r_c, law, d.tau - r_id, moving)


@dataclass
class Candidate:
    effect: Effect
    evidence: str
    strength: float
    #: effects whose parameters the trial fit may move (default: the candidate only)
    trial_names: list[str] = field(default_factory=list)
    #: parameters the data cannot separate from others, held at their initial value
    fixed: set[str] = field(default_factory=set)
    #: restart the linear parameters from IDIM-LS in the trial (when the current replay fit
    #: is far off because the candidate's structure was missing, e.g. clipping)
    reinit_linear: bool = False


# ----------------------------------------------------------------------------------------------
# Tests, one per effect
# ----------------------------------------------------------------------------------------------
def _core(x: np.ndarray) -> np.ndarray:
    return x[_EDGE:-_EDGE]


def _mov(r: Residuals, x: np.ndarray) -> np.ndarray:
    return x[r.moving]


def test_coulomb(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    col = np.sign(r.d.dq)
    r2, c = _r2(_mov(r, r.r_id), _mov(r, col)[:, None])
    return Candidate(CoulombFriction(float(c[0])),
                     f"inverse-dynamic residual correlates with sign(dq): R2={r2:.3f} "
                     f"(coefficient {c[0]:.3g} N on the current model)", r2)


def test_offset(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    col = np.ones_like(r.d.q)
    r2, c = _r2(_mov(r, r.r_id), _mov(r, col)[:, None])
    return Candidate(ForceOffset(float(c[0])),
                     f"inverse-dynamic residual has a constant part: mean {c[0]:.3g} N, R2={r2:.3f}", r2)


def test_spring(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    q = r.d.q
    q0 = float(np.mean(_mov(r, q)))
    cols = np.column_stack([q - q0, np.ones_like(q)])
    r2, c = _r2(_mov(r, r.r_id), cols[r.moving])
    return Candidate(PositionSpring(float(c[0]), q0),
                     f"inverse-dynamic residual proportional to position: slope {c[0]:.3g} N/m, "
                     f"R2={r2:.3f}", r2)


def test_asymmetric(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    dq = r.d.dq
    pos = _mov(r, dq > 0)
    rr = _mov(r, r.r_id)
    # while moving, the direction-independent dry part dfc*|sign(dq)| is a constant force:
    # the data tell it from a force offset only through breakaway, so with an offset in the
    # model it is held at 0 and the offset carries it
    fixed = {"asymmetric_friction.dfc_n"} if "force_offset" in model.effects else set()
    cols = np.column_stack([np.abs(np.sign(dq)), np.abs(dq)])[r.moving]
    if fixed:
        cols = cols[:, 1:]
    r2, c = _r2(rr, cols)
    dfc, dfv = (0.0, float(c[0])) if fixed else (float(c[0]), float(c[1]))
    # the literal test: separate viscous fits of the friction force for dq>0 and dq<0
    ff = rr + _mov(r, model.effects["viscous_friction"].force(r.d.q, dq, r.d.t)
                   if "viscous_friction" in model.effects else 0.0 * dq)
    dqm = _mov(r, dq)
    side = {}
    for name, m in (("+", pos), ("-", ~pos)):
        if m.sum() > 10:
            side[name] = np.polyfit(dqm[m], ff[m], 1)[0]
    sides = ", ".join(f"Fv{k} {v:.4g}" for k, v in side.items())
    return Candidate(AsymmetricFriction(dfc, dfv),
                     f"friction differs for dq>0 / dq<0 (separate fits: {sides} N s/m), "
                     f"R2={r2:.3f}", r2, fixed=fixed)


def test_stribeck(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    dq = _mov(r, r.d.dq)
    rr = _mov(r, r.r_id)
    vmax = float(np.max(np.abs(dq)))
    best = (0.0, 0.0, 0.0)
    for vs in np.geomspace(max(rest_speed(dq) * 2, 1e-5), vmax * 0.1, 40):
        col = np.exp(-((np.abs(dq) / vs) ** 2)) * np.sign(dq)
        r2, c = _r2(rr, col[:, None])
        if r2 > best[0] and c[0] > 0:
            best = (r2, float(c[0]), float(vs))
    r2, dfs, vs = best
    if vs == 0.0:
        return None
    slow = np.abs(dq) < vs
    excess = float(np.mean(rr[slow] * np.sign(dq[slow]))) if slow.any() else 0.0
    return Candidate(StribeckFriction(dfs, vs, 2.0),
                     f"excess friction at low speed (|dq|<{vs:.2g} m/s: {excess:.3g} N): "
                     f"Fs-Fc~{dfs:.3g} N, R2={r2:.3f}", r2)


def _period_scan(x: np.ndarray, r: np.ndarray, periods: np.ndarray) -> tuple[float, float, np.ndarray]:
    best_r2, best_p, best_c = 0.0, 0.0, np.zeros(2)
    rr = float(r @ r)
    for p in periods:
        w = 2 * np.pi * x / p
        cols = np.column_stack([np.sin(w), np.cos(w)])
        coef, *_ = np.linalg.lstsq(cols, r, rcond=None)
        f = cols @ coef
        r2 = float(f @ f) / max(rr, 1e-300)
        if r2 > best_r2:
            best_r2, best_p, best_c = r2, float(p), coef
    return best_r2, best_p, best_c


def test_cogging(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    dec = 4
    q = _core(r.d.q)[::dec]
    t = _core(r.d.t)[::dec]
    rr = _core(r.r_id)[::dec]
    moving = np.abs(_core(r.d.dq)[::dec]) > 1e-3
    q, t, rr = q[moving], t[moving], rr[moving]
    if len(q) < 50:
        return None
    stroke = float(q.max() - q.min())
    if stroke <= 0:
        return None
    # the shortest period resolvable: a few samples per period at the typical speed
    vtyp = float(np.median(np.abs(_core(r.d.dq)[::dec][moving])))
    pmin = max(4 * vtyp * exp.ts * dec, stroke / 2000)
    periods = np.geomspace(pmin, stroke / 3, 300)
    r2q, pq, cq = _period_scan(q, rr, periods)
    if pq == 0.0:
        return None
    fine = np.linspace(pq * 0.97, pq * 1.03, 31)
    r2q, pq, cq = _period_scan(q, rr, fine)
    r2t, pt, _ = _period_scan(t, rr, np.geomspace(0.02, (t.max() - t.min()) / 3, 200))
    eff = Cogging(period_m=pq)
    eff.set_linear(float(cq[0]), float(cq[1]))
    score = r2q if r2q > r2t else 0.0
    return Candidate(eff, f"residual periodic in position: period {pq * 1e3:.4g} mm, R2={r2q:.3f} "
                     f"(best in time {pt:.3g} s, R2={r2t:.3f})", score)


def _scan(model: Model, exp: Experiment, effects: list[Effect]) -> tuple[Effect, float]:
    """Replay each candidate structure on the scan part; (best, its relative u gain)."""
    part = exp.slice(0, min(exp.n, SCAN_SAMPLES))
    e0 = relerr(part.vir, replay(model, part).u)
    ps = np.array([model.with_effect(e).flat() for e in effects])
    u = simulate_batch_u(part, ps)
    errs = [relerr(part.vir, ui) for ui in u]
    i = int(np.argmin(errs))
    return effects[i], 1.0 - errs[i] / e0


def test_resonance(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    fs = 1.0 / exp.ts
    x = _core(r.r_u)
    f, pxx = welch(x - x.mean(), fs=fs, nperseg=min(1024, len(x)))
    band = (f >= 5.0) & (f <= 0.35 * fs)
    if not band.any():
        return None
    # peaks of the residual spectrum relative to its own smooth background
    logp = np.log(pxx + 1e-300)
    k = 9
    bg = np.array([np.median(logp[max(0, i - k): i + k + 1]) for i in range(len(logp))])
    prom = np.where(band, logp - bg, -np.inf)
    peaks = [float(f[i]) for i in np.argsort(prom)[::-1][:3]]
    # the closed loop shifts the visible peak away from the free-free frequency, so the
    # spectral peaks seed a coarse replay scan over frequency and mass ratio
    grid = sorted(set(peaks) | set(np.geomspace(8.0, 0.3 * fs, 10).tolist()))
    cands: list[Effect] = [Resonance(fr, 0.05, ratio) for fr in grid for ratio in (0.2, 0.5, 0.8)]
    best, gain = _scan(model, exp, cands)
    assert isinstance(best, Resonance)
    return Candidate(best, f"spectral peak(s) in the voltage residual at "
                     f"{', '.join(f'{p:.3g}' for p in peaks)} Hz; two-mass replay scan best at "
                     f"{best.frequency_hz:.3g} Hz (u {100 * gain:.2g} % lower)",
                     gain, ["resonance", "mass"])


def _reversals(dq: np.ndarray) -> np.ndarray:
    s = np.sign(dq)
    moving = np.abs(dq) > 0.02 * np.max(np.abs(dq))
    idx = np.nonzero(moving)[0]
    if len(idx) < 2:
        return np.array([], int)
    flips = idx[1:][s[idx[1:]] != s[idx[:-1]]]
    return flips


def test_backlash(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    flips = _reversals(r.d.dq)
    w = int(round(0.03 / exp.ts))
    mask = np.zeros(exp.n, bool)
    for k in flips:
        mask[max(0, k - w): k + w] = True
    e = r.r_u**2
    inside = float(np.mean(e[mask])) if mask.any() else 0.0
    outside = float(np.mean(e[~mask])) if (~mask).any() else inside
    ratio = inside / max(outside, 1e-300)
    stroke = float(np.ptp(exp.qm))
    # the gap also acts at every start from rest, not only at reversals, so the scan runs
    # whatever the reversal ratio says; the replay error is sharp in gap and mass ratio (impacts), so the scan is fine-grained
    cands: list[Effect] = [Backlash(g, ratio_m, 150.0)
                           for g in np.geomspace(stroke * 2e-5, stroke * 1e-2, 16)
                           for ratio_m in (0.2, 0.35, 0.5, 0.65, 0.8)]
    best, gain = _scan(model, exp, cands)
    assert isinstance(best, Backlash)
    return Candidate(best, f"voltage residual at {len(flips)} velocity reversals is {ratio:.3g}x "
                     f"the rest; dead-zone replay scan best at gap {best.gap_m * 1e6:.3g} um "
                     f"(u {100 * gain:.2g} % lower)", gain, ["backlash", "mass"])


def test_delay(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    tau = _core(r.d.tau)
    fm = _core(r.model_force)
    lags = np.arange(-8, 9)
    c = np.array([np.dot(tau[8 + lg: len(tau) - 8 + lg], fm[8: len(fm) - 8]) for lg in lags])
    i = int(np.argmax(c))
    lag = float(lags[i])
    if 0 < i < len(c) - 1:
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        if den != 0:
            lag += 0.5 * (c[i - 1] - c[i + 1]) / den
    # tau(k - d) matches the motion at k: tau leads the model force by d samples
    d = -lag
    return Candidate(TimeDelay(max(d, 0.0)),
                     f"measured force leads the model force by {d:.3g} samples (cross-correlation)",
                     abs(d), ["time_delay", "mass"])


def _segments(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]]).astype(int)
    dm = np.diff(m)
    return list(zip(np.nonzero(dm == 1)[0], np.nonzero(dm == -1)[0], strict=True))


def test_external(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    at_drive = True
    x = r.r_c
    sig = _robust_sigma(x)
    kern = np.ones(5) / 5
    xs = np.convolve(x, kern, mode="same")
    mask = np.abs(xs) > max(8 * sig / np.sqrt(5), 1e-9)
    segs = [s for s in _segments(mask) if s[1] - s[0] >= 10]
    if not segs:
        at_drive = False
        x = r.r_u
        sig = _robust_sigma(x)
        xs = np.convolve(x, np.ones(25) / 25, mode="same")
        mask = np.abs(xs) > 6 * sig
        segs = [s for s in _segments(mask) if s[1] - s[0] >= 25]
        if not segs or sum(b - a for a, b in segs) > 0.6 * exp.n:
            return None
    # merge gaps shorter than 10 ms (noise crossings inside one burst)
    merged = [list(segs[0])]
    for a, b in segs[1:]:
        if a - merged[-1][1] < int(0.01 / exp.ts) + 1:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    # refine the edges to the sample: the first/last sample beyond half the burst level
    amp_v = float(np.median(np.concatenate([x[a:b] for a, b in merged])))
    half = 0.5 * amp_v
    w = int(0.01 / exp.ts) + 3
    edges = []
    for a, b in merged:
        lo = max(a - w, 0)
        hi = min(b + w, exp.n)
        inside = np.nonzero((x[lo:hi] - half) * np.sign(amp_v) > 0)[0]
        if len(inside) == 0:
            continue
        edges.append((lo + int(inside[0]), lo + int(inside[-1]) + 1))
    if not edges:
        return None
    merged = [list(e) for e in edges]
    # half a sample early: the pulse is sampled at k*Ts, so its edges fall between samples
    onsets = np.array([(a - 0.5) * exp.ts for a, _ in merged])
    widths = np.array([(b - a) * exp.ts for a, b in merged])
    period = 0.0
    count = 1.0
    if len(onsets) >= 3:
        dt = np.diff(onsets)
        if np.std(dt) < 0.05 * np.mean(dt):
            i = np.arange(len(onsets))
            period, onset0 = np.polyfit(i, onsets, 1)
            count = float(len(onsets))
            onsets = np.array([onset0])
    amp_v = float(np.mean(np.concatenate([x[a:b] for a, b in merged])))
    amp = amp_v * exp.gtau if at_drive else -amp_v * exp.gtau
    eff = ExternalForce(amp, float(onsets[0]), float(np.median(widths)), float(period),
                        count if period > 0 else 1.0, 1.0 if at_drive else 0.0)
    where = "the controller residual (injected at the drive)" if at_drive else "the replay residual"
    per = f", period {period:.4g} s" if period > 0 else ""
    # injected at the drive, the controller residual measures the pulse itself, independent
    # of the plant model: its amplitude is held there rather than traded against the mass
    fixed = {"external_force.amplitude_n"} if at_drive else set()
    return Candidate(eff, f"{len(merged)} burst(s) in {where}: first onset {eff.onset_s:.4g} s, "
                     f"width {eff.width_s:.4g} s{per}, amplitude {amp:.4g} N", float(len(merged)),
                     ["external_force"], fixed=fixed)


def test_saturation(model: Model, r: Residuals, exp: Experiment) -> Candidate | None:
    vmax = float(np.max(np.abs(exp.vir)))
    sig = _robust_sigma(r.r_c)
    known = exp.known_v if exp.known_v is not None else 0.0
    demand = np.abs(r.law + known)
    clipped = (np.abs(exp.vir) > vmax - 4 * sig) & (demand > np.abs(exp.vir) + 10 * sig)
    n = int(clipped.sum())
    if n < 5 or vmax >= model.umax_v - 1e-6:
        return None
    umax = float(np.median(np.abs(exp.vir[clipped])))
    return Candidate(Saturation(umax), f"voltage clips at {umax:.4g} V on {n} samples while the "
                     "controller asks for more", float(n), ["saturation"], reinit_linear=True)


TESTS: dict[str, Callable[[Model, Residuals, Experiment], Candidate | None]] = {
    "coulomb_friction": test_coulomb,
    "force_offset": test_offset,
    "asymmetric_friction": test_asymmetric,
    "stribeck_friction": test_stribeck,
    "cogging": test_cogging,
    "position_spring": test_spring,
    "time_delay": test_delay,
    "external_force": test_external,
    "saturation": test_saturation,
    "resonance": test_resonance,
    "backlash": test_backlash,
}

#: evidence gates: below these the test is not worth a trial fit (keeps the loop fast)
GATES = {
    "resonance": 0.02,  # relative u gain of the replay scan
    "backlash": 0.02,  # relative u gain of the replay scan
    "time_delay": 0.3,  # samples
    "cogging": 0.01,  # R2 in position, and above the best time periodicity
    "stribeck_friction": 0.01,
}
#: nested hypotheses: the more specific effect is only tested once the simpler one is in the
#: model or has been rejected. A direction-dependent friction residual has a mean, which a
#: constant offset explains with fewer assumptions; a Stribeck excess is an excess over Coulomb.
PREREQUISITES = {"asymmetric_friction": "force_offset", "stribeck_friction": "coulomb_friction"}
LINEAR = {"coulomb_friction", "force_offset", "asymmetric_friction", "stribeck_friction",
          "cogging", "position_spring"}
#: parameters the trial fit moves besides the IDIM ones
TRIAL_NONLINEAR = {"stribeck_friction": ["stribeck_friction"], "cogging": ["cogging"]}


def diagnose(model: Model, exp: Experiment, use_known: bool = True,
             exclude: set[str] | None = None) -> tuple[list[Candidate], Residuals]:
    """Run every test for the effects not yet in the model; return the candidates."""
    r = residuals(model, exp, use_known)
    out = []
    for name, test in TESTS.items():
        if name in model.effects or (exclude and name in exclude):
            continue
        pre = PREREQUISITES.get(name)
        if pre and pre not in model.effects and not (exclude and pre in exclude):
            continue
        c = test(model, r, exp)
        if c is None or c.strength < GATES.get(name, 0.0):
            continue
        out.append(c)
    return out, r


def trial(model: Model, cand: Candidate, exp: Experiment, use_known: bool = True) -> Model:
    """Quick fit of model + candidate: IDIM-LS for the linear parts, then a short replay fit.

    The replay fit moves the candidate's parameters together with the current model's (so that
    the trial is compared with a model fitted the same way) and runs on the first
    ``TRIAL_SAMPLES`` only, for speed; the score is measured on the whole record, so it stays
    comparable across candidates.
    """
    m = model.with_effect(cand.effect)
    m.fixed |= cand.fixed
    part = exp.slice(0, min(exp.n, TRIAL_SAMPLES))
    starts = [m]
    if cand.reinit_linear or cand.effect.name in LINEAR:
        # a second start with every linear parameter from IDIM-LS: when the current replay fit
        # compensated for the missing effect (e.g. a viscous term absorbing Coulomb under
        # clipping) its values are a poor start for the extended model
        m2 = m.copy()
        idim_fit(m2, exp)
        starts.append(m2)
    best, best_err = m, np.inf
    for s in starts:
        f = sim_fit(s, part, None, max_nfev=TRIAL_NFEV, use_known=use_known)
        e = errors(f, exp, use_known=use_known)["u"]
        if e < best_err:
            best, best_err = f, e
    return best


def refit(model: Model, exp: Experiment, use_known: bool = True,
          max_nfev: int = REFIT_NFEV) -> Model:
    # the trial model is the start: its candidate was initialised from the residual and
    # already moved with everything else on part of the record
    return sim_fit(model, exp, None, max_nfev=max_nfev, use_known=use_known)


@dataclass
class Step:
    effect: str
    evidence: str
    score: float
    params: dict[str, float]
    relerr_before: dict[str, float]
    relerr_after: dict[str, float]
    validation_relerr_before: dict[str, float] | None
    validation_relerr_after: dict[str, float] | None
    model: Model
    candidates: list[tuple[str, float, str]]
    #: IDIM-LS estimates of this step's structure and their standard deviations
    idim_values: dict[str, float] = field(default_factory=dict)
    idim_std: dict[str, float] = field(default_factory=dict)


@dataclass
class Identification:
    baseline: Model
    baseline_relerr: dict[str, float]
    baseline_validation_relerr: dict[str, float] | None
    steps: list[Step]
    final: Model
    final_relerr: dict[str, float]
    final_validation_relerr: dict[str, float] | None
    rejected: list[tuple[str, float, str]]
    idim: IdimResult  # IDIM-LS of the final structure (values, std)
    sensor: dict[str, float]


def accept(est_before: float, est_after: float, val_before: float | None,
           val_after: float | None) -> bool:
    """Keep a step? Errors are relative u errors in %.

    Without validation: the estimation error must fall by ACCEPT_REL_GAIN (relative). With
    validation: the validation error must fall by ACCEPT_REL_GAIN, or the estimation error
    must and the validation error must not rise by more than VAL_TOLERANCE. The second branch
    is for validation sets dominated by another, still missing effect (e.g. clipping that only
    the validation run reaches), which would otherwise block every first step.
    """
    est_gain = est_after <= (1.0 - ACCEPT_REL_GAIN) * est_before
    if val_before is None or val_after is None:
        return est_gain
    if val_after <= (1.0 - ACCEPT_REL_GAIN) * val_before:
        return True
    return est_gain and val_after <= (1.0 + VAL_TOLERANCE) * val_before


def noise_floor_u(exp: Experiment, umax_v: float, use_known: bool = True) -> float:
    """Relative u error (%) that the voltage noise alone causes.

    The controller residual ``r_c`` is the recorded voltage minus the controller law applied to
    the recorded position: its robust spread is the noise of the voltage record, independent
    of any plant model.
    """
    known = exp.known_v if (use_known and exp.known_v is not None) else 0.0
    r_c = exp.vir - known - np.clip(controller_law(exp), -umax_v, umax_v)
    return 100.0 * _robust_sigma(r_c) * np.sqrt(exp.n) / float(np.linalg.norm(exp.vir))


def encoder_resolution(exp: Experiment) -> float:
    """Counts per metre from the smallest position step, 0 when the record is not quantised."""
    d = np.abs(np.diff(exp.qm))
    d = d[d > 0]
    if len(d) == 0:
        return 0.0
    step = float(np.min(d))
    ratio = d / step
    if np.mean(np.abs(ratio - np.round(ratio)) < 1e-3) > 0.99:
        return 1.0 / step
    return 0.0


def identify(est: Experiment, val: Experiment | None = None, umax_v: float = 10.0,
             use_known: bool = True, max_steps: int = MAX_STEPS,
             log: Callable[[str], None] | None = None) -> Identification:
    """Baseline rigid model, then add the best-scoring effect while it helps (see module doc)."""
    say = log or (lambda s: None)
    model = Model.baseline(umax_v)
    idim_fit(model, est)
    model = sim_fit(model, est, None, max_nfev=REFIT_NFEV, use_known=use_known)
    base = model.copy()
    err = errors(model, est, use_known=use_known)
    verr = errors(model, val, use_known=use_known) if val is not None else None
    base_err, base_verr = err, verr
    floor = noise_floor_u(est, umax_v, use_known)
    say(f"baseline {model.names}: u {err['u']:.3g} % (noise floor {floor:.3g} %)")
    steps: list[Step] = []
    rejected: list[tuple[str, float, str]] = []
    excluded: set[str] = set()
    for _ in range(max_steps + len(TESTS)):
        if len(steps) >= max_steps or err["u"] < NOISE_STOP * floor:
            break
        cands, _r = diagnose(model, est, use_known, excluded)
        scored = []
        for c in cands:
            tm = trial(model, c, est, use_known)
            e_after = errors(tm, est, use_known=use_known)["u"]
            score = 1.0 - e_after / err["u"]
            scored.append((score, c, tm))
            say(f"  candidate {c.effect.name}: score {score:.4f} ({c.evidence})")
        scored.sort(key=lambda s: -s[0])
        accepted = False
        tried: set[str] = set()
        for score, c, tm in scored[:3]:
            if score < MIN_SCORE:
                break
            tried.add(c.effect.name)
            new = refit(tm, est, use_known)
            new_err = errors(new, est, use_known=use_known)
            new_verr = errors(new, val, use_known=use_known) if val is not None else None
            ref_before = verr["u"] if verr is not None else err["u"]
            ref_after = new_verr["u"] if new_verr is not None else new_err["u"]
            if accept(err["u"], new_err["u"],
                      None if verr is None else verr["u"],
                      None if new_verr is None else new_verr["u"]):
                idim = idim_fit(new.copy(), est)
                steps.append(Step(c.effect.name, c.evidence, float(score),
                                  new.effect_params(c.effect.name), err, new_err, verr, new_verr,
                                  new, [(s.effect.name, float(sc), s.evidence)
                                        for sc, s, _ in scored], idim.values, idim.std))
                say(f"step +{c.effect.name}: u {err['u']:.3g} -> {new_err['u']:.3g} %")
                model, err, verr = new, new_err, new_verr
                excluded.clear()
                accepted = True
                break
            rejected.append((c.effect.name, float(score), c.evidence))
            excluded.add(c.effect.name)
            say(f"  rejected {c.effect.name}: acceptance u {ref_before:.3g} -> {ref_after:.3g} %")
        if not accepted:
            # what did not help now is out until the model changes; that may unlock the
            # more specific hypotheses (PREREQUISITES)
            for _sc, c, _tm in scored:
                if c.effect.name not in tried:
                    rejected.append((c.effect.name, float(_sc), c.evidence))
                excluded.add(c.effect.name)
        if not accepted and not any(PREREQUISITES.get(n) in excluded for n in TESTS
                                    if n not in excluded and n not in model.effects):
            break
    if steps:
        # a last, longer replay fit of everything together
        polished = sim_fit(model, est, None, max_nfev=2 * REFIT_NFEV, use_known=use_known)
        p_err = errors(polished, est, use_known=use_known)
        if p_err["u"] < err["u"]:
            model, err = polished, p_err
            verr = errors(model, val, use_known=use_known) if val is not None else None
    idim = idim_fit(model.copy(), est)
    return Identification(base, base_err, base_verr, steps, model, err, verr, rejected, idim,
                          {"quantisation.counts_per_m": encoder_resolution(est)})
