"""Fitting: inverse-dynamic linear least squares (IDIM-LS), then a simulation-error fit.

IDIM-LS follows the EMPS reference: zero-phase 4th-order Butterworth at 100 Hz on qm, central
differences for velocity and acceleration, then parallel decimation (``scipy.signal.decimate``,
zero-phase IIR) of the force and of every regressor column, and ordinary least squares on
``gtau*vir = M*ddq + sum(theta_j * column_j)``. Standard deviations come from
``sigma^2 (X^T X)^-1`` with ``sigma^2 = ||r||^2 / (N - p)``.

The simulation-error fit then minimises the replayed voltage error ``u_sim - vir`` with
``scipy.optimize.least_squares`` over the chosen parameters (scaled, bounded), starting from the
IDIM estimate; it is the only way to reach parameters that enter non-linearly (delay, resonance,
backlash gap, Stribeck velocity, cogging period, external-force amplitude). The Jacobian is by
forward differences, its replays in one parallel batch; its base point is the residual just
evaluated (kept by the replay cache), and none is computed after the step that ends the fit
(:data:`SIM_FIT_FTOL`, or the evaluations spent).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares, minimize
from scipy.signal import decimate

from drives.plant.effects import (
    DEFAULT_UMAX_V,
    Cogging,
    Effect,
    ExternalForce,
    ViscousFriction,
    model_to_flat,
)
from twin.datasets import Experiment
from twin.metrics import kinematics, relative_errors, relerr
from twin.replay import DEFAULT_NSUB, Simulation, simulate_batch_u, simulate_flat

IDIM_DECIMATION = 5
#: a replay fit ends at the accepted step that lowers the cost (half the squared relative
#: voltage error) by less than this fraction: the u error then moves in its 7th digit. The
#: fits of an EMPS identification took their last step at 1e-7 to 1e-10 (gradient tolerance
#: reached one Jacobian later), or went on to the evaluation limit gaining 1e-6 and less
SIM_FIT_FTOL = 1e-6

INF = np.inf
#: free parameters of the simulation-error fit: (field, scale, lower, upper); scale None means
#: 10 % of the current value (for strictly positive shape parameters)
FREE: dict[str, list[tuple[str, float | None, float, float]]] = {
    "mass": [("mass_kg", 5.0, 1e-3, INF)],
    # friction resists motion: a negative Fv or Fc is a structure standing in for another
    "viscous_friction": [("fv_n_s_m", 10.0, 0.0, INF)],
    "coulomb_friction": [("fc_n", 2.0, 0.0, INF)],
    "force_offset": [("offset_n", 1.0, -INF, INF)],
    "asymmetric_friction": [("dfc_n", 1.0, -INF, INF), ("dfv_n_s_m", 5.0, -INF, INF)],
    # Fs - Fc of either sign (SIGN_KEPT): a dry friction may fall with speed (Stribeck) or
    # rise (the EMPS screw: 14.7 N at rest, 21.4 N above ~30 mm/s)
    "stribeck_friction": [("dfs_n", 2.0, -INF, INF), ("vs_m_s", None, 1e-5, 1.0)],
    "cogging": [("amplitude_n", 1.0, -INF, INF), ("period_m", None, 1e-5, INF),
                ("phase_rad", 0.3, -INF, INF)],
    "position_spring": [("k_n_m", 10.0, -INF, INF)],
    "external_force": [("amplitude_n", 10.0, -INF, INF)],
    "time_delay": [("delay_samples", 0.3, 0.0, 50.0)],
    "backlash": [("gap_m", None, 1e-8, 0.05), ("load_mass_fraction", 0.05, 0.05, 0.95),
                 ("contact_frequency_hz", None, 20.0, 1000.0)],
    "resonance": [("frequency_hz", None, 1.0, 400.0), ("damping_ratio", 0.02, 0.002, 1.0),
                  ("load_mass_fraction", 0.05, 0.05, 0.95)],
    "saturation": [("umax_v", 0.05, 0.05, INF)],
    "lugre_friction": [],
    "quantisation": [],
}


#: parameters whose sign the replay fit keeps (bounds [0, inf) from zero or above, (-inf, 0]
#: from below): the sign is the hypothesis the detector named. Free to cross, a Stribeck
#: excess found at 5 mm/s turned into a deficit reaching 0.12 m/s, a bend of the viscous line
#: standing in for a backlash fit's error (a generated backlash record: validation u 2.3 %
#: against 1.0 % with the sign kept)
SIGN_KEPT = {"stribeck_friction.dfs_n"}


@dataclass
class Model:
    """A rigid mass plus a list of effects (the drive's plant vocabulary)."""

    mass_kg: float = 1.0
    effects: dict[str, Effect] = field(default_factory=dict)
    umax_v: float = DEFAULT_UMAX_V
    #: qualified parameter keys held at their value (e.g. dropped as collinear by IDIM-LS)
    fixed: set[str] = field(default_factory=set)

    @classmethod
    def baseline(cls, umax_v: float = DEFAULT_UMAX_V) -> Model:
        return cls(1.0, {"viscous_friction": ViscousFriction()}, umax_v)

    def copy(self) -> Model:
        return copy.deepcopy(self)

    def with_effect(self, eff: Effect) -> Model:
        m = self.copy()
        m.effects[eff.name] = copy.deepcopy(eff)
        return m

    def flat(self) -> np.ndarray:
        return model_to_flat(self.mass_kg, list(self.effects.values()), self.umax_v)

    @property
    def names(self) -> list[str]:
        return list(self.effects)

    def params(self) -> dict[str, float]:
        """Flat parameter dict with qualified keys ``<effect>.<field>`` plus ``mass_kg``."""
        out = {"mass_kg": float(self.mass_kg)}
        for name, e in self.effects.items():
            for k, v in e.params().items():
                out[f"{name}.{k}"] = v
        return out

    @property
    def delay_samples(self) -> float:
        """The drive-force delay of the model, samples (0 without ``time_delay``)."""
        e = self.effects.get("time_delay")
        return float(getattr(e, "delay_samples", 0.0)) if e is not None else 0.0

    def without(self, name: str) -> Model:
        m = self.copy()
        m.effects.pop(name, None)
        m.fixed = {k for k in m.fixed if not k.startswith(f"{name}.")}
        return m

    def effect_params(self, name: str) -> dict[str, float]:
        return {f"{name}.{k}": v for k, v in self.effects[name].params().items()}

    def to_dict(self) -> dict:
        return {
            "mass_kg": self.mass_kg,
            "umax_v": self.umax_v,
            "effects": [e.to_dict() for e in self.effects.values()],
        }


# ----------------------------------------------------------------------------------------------
# IDIM-LS
# ----------------------------------------------------------------------------------------------
@dataclass
class IdimData:
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    tau: np.ndarray  # gtau * vir, N
    t: np.ndarray


def delayed(x: np.ndarray, delay_samples: float) -> np.ndarray:
    """x(k - d) by linear interpolation, the first value held before the record."""
    if delay_samples == 0.0:
        return x
    k = np.arange(len(x), dtype=float)
    return np.interp(k - delay_samples, k, x)


def idim_data(exp: Experiment, delay_samples: float = 0.0) -> IdimData:
    """Filtered kinematics and the drive force; with a drive delay ``d`` the force that moves
    the axis at sample k is ``gtau * vir(k - d)``."""
    q, dq, ddq = kinematics(exp.qm, exp.ts)
    return IdimData(q, dq, ddq, exp.gtau * delayed(exp.vir, delay_samples), exp.t)


def regressor_matrix(model: Model, d: IdimData) -> tuple[list[tuple[str, str]], np.ndarray]:
    """Columns of the inverse-dynamic model; labels are (effect or 'mass', parameter)."""
    labels: list[tuple[str, str]] = [("mass", "mass_kg")]
    cols = [d.ddq]
    for name, e in model.effects.items():
        for k, c in e.regressors(d.q, d.dq, d.ddq, d.t).items():
            labels.append((name, k))
            cols.append(c)
        if isinstance(e, ExternalForce) and e.at_drive < 0.5:
            # a pulse train on the load is linear in its amplitude once its timing is known:
            # without this column its pulses stay in the force residual (72 N against a 4 N
            # Coulomb level, tuning seed), hide every friction term from the detectors and
            # bias the IDIM-LS restarts of the linear parameters
            labels.append((name, "amplitude_n"))
            cols.append(-e.template(d.t))
    return labels, np.column_stack(cols)


def _independent_columns(x: np.ndarray, tol: float = 1e-3) -> list[int]:
    """Columns kept in order, dropping any that the previous ones explain to 1 - tol.

    E.g. the constant part of the asymmetric dry friction, |sign(dq)|, is the offset column
    whenever the axis never rests: the data cannot tell them apart, so it is held at 0.
    """
    # the part of column j the kept columns do not explain, from the Gram matrix: the same
    # test as a least-squares fit of j on the kept columns, without one solve over every sample
    # per column
    g = x.T @ x
    keep: list[int] = []
    for j in range(x.shape[1]):
        cn = float(g[j, j])
        if cn == 0.0:
            continue
        if keep:
            gk = g[np.ix_(keep, keep)]
            b = g[keep, j]
            coef = np.linalg.lstsq(gk, b, rcond=None)[0]
            rest = cn - float(b @ coef)
            if rest < tol * cn:
                continue
        keep.append(j)
    return keep


def _decimate(x: np.ndarray, nd: int) -> np.ndarray:
    if nd <= 1:
        return x
    return decimate(x, nd, ftype="iir", zero_phase=True, axis=0)


@dataclass
class IdimResult:
    values: dict[str, float]
    std: dict[str, float]
    relerr: float  # force relative error of the decimated LS problem, %
    residual: np.ndarray  # full-rate residual tau - X theta, N


def rest_speed(dq: np.ndarray) -> float:
    """Speed below which the axis counts as resting for friction purposes (m/s)."""
    return 2e-3 * float(np.max(np.abs(dq)))


#: time either side of a velocity reversal or a start from rest where a backlash gap may be
#: open (the motor moving alone), s
CONTACT_GUARD_S = 0.03


def rigid_mask(model: Model, d: IdimData) -> np.ndarray:
    """Samples where the rigid inverse dynamics hold for this model's structure.

    All of them, except with backlash: around every velocity reversal and start from rest the
    gap opens and the motor moves alone, so ``tau = M ddq + friction`` does not hold there and
    would bias every linear estimate (a 130 um gap turned the IDIM-LS Coulomb friction to
    -17 N where the plant has +4 N)."""
    ok = np.ones(len(d.dq), bool)
    if "backlash" not in model.effects:
        return ok
    w = int(round(CONTACT_GUARD_S / float(d.t[1] - d.t[0])))
    s = np.sign(np.where(np.abs(d.dq) > rest_speed(d.dq), d.dq, 0.0))
    for k in np.nonzero(np.diff(s) != 0)[0]:
        ok[max(0, k - w): k + w + 1] = False
    return ok


def inverse_residual(model: Model, d: IdimData) -> np.ndarray:
    """tau - (M ddq + sum of the effects' load forces) with the model's current values (N)."""
    f = model.mass_kg * d.ddq
    for e in model.effects.values():
        f = f + e.force(d.q, d.dq, d.t)
    return d.tau - f


def idim_fit(model: Model, exp: Experiment, d: IdimData | None = None,
             nd: int = IDIM_DECIMATION) -> IdimResult:
    """Fit every linear parameter of ``model`` by IDIM-LS, in place; return the estimates."""
    d = d or idim_data(exp, model.delay_samples)
    labels, x = regressor_matrix(model, d)
    # the record ends are spoiled by the filter transients
    edge = 20
    xd = _decimate(x[edge:-edge], nd)
    yd = _decimate(d.tau[edge:-edge], nd)
    # at rest dry friction is anything below breakaway: those samples carry no friction law
    dqd = _decimate(d.dq[edge:-edge], nd)
    moving = (np.abs(dqd) > rest_speed(d.dq)) & rigid_mask(model, d)[edge:-edge][::nd][: len(dqd)]
    xd, yd = xd[moving], yd[moving]
    keep = _independent_columns(xd)
    keep = [j for j in keep if labels[j][0] == "mass"
            or f"{labels[j][0]}.{labels[j][1]}" not in model.fixed]
    for j, (name, key) in enumerate(labels):
        if j not in keep and name == "external_force":
            continue  # pulses that fall at rest: the replay fit, not IDIM-LS, places them
        if j not in keep and name != "mass":
            model.fixed.add(f"{name}.{key}")
            if not isinstance(model.effects[name], Cogging):
                setattr(model.effects[name], key, 0.0)
    labels = [labels[j] for j in keep]
    x = x[:, keep]
    xd = xd[:, keep]
    theta, *_ = np.linalg.lstsq(xd, yd, rcond=None)
    r = yd - xd @ theta
    dof = max(len(yd) - len(theta), 1)
    sigma2 = float(r @ r) / dof
    try:
        cov = sigma2 * np.linalg.inv(xd.T @ xd)
        std = np.sqrt(np.abs(np.diag(cov)))
    except np.linalg.LinAlgError:
        std = np.full(len(theta), np.nan)
    values: dict[str, float] = {}
    stds: dict[str, float] = {}
    cog: dict[str, float] = {}
    for (name, key), v, s in zip(labels, theta, std, strict=True):
        qual = "mass_kg" if name == "mass" else f"{name}.{key}"
        values[qual] = float(v)
        stds[qual] = float(s)
        if name == "mass":
            model.mass_kg = float(v)
        elif isinstance(model.effects[name], Cogging):
            cog[key] = float(v)
        else:
            setattr(model.effects[name], key, float(v))
    if cog and "cogging" in model.effects:
        eff = model.effects["cogging"]
        assert isinstance(eff, Cogging)
        eff.set_linear(cog.get("a_sin_n", 0.0), cog.get("a_cos_n", 0.0))
    return IdimResult(values, stds, 100 * float(np.linalg.norm(r) / np.linalg.norm(yd)),
                      d.tau - x @ theta)


# ----------------------------------------------------------------------------------------------
# Simulation-error fit
# ----------------------------------------------------------------------------------------------
def free_parameters(model: Model, names: list[str] | None = None) -> list[tuple[str, str, float, float, float]]:
    """(effect, field, scale, lower, upper) for the effects in ``names`` (default: all + mass)."""
    names = names if names is not None else ["mass", *model.effects]
    out = []
    for name in names:
        for fld, scale, lo, hi in FREE.get(name, []):
            if f"{name}.{fld}" in model.fixed:
                continue
            cur = model.mass_kg if name == "mass" else getattr(model.effects[name], fld)
            s = scale if scale is not None else max(abs(cur) * 0.1, 1e-9)
            if f"{name}.{fld}" in SIGN_KEPT:
                lo, hi = (max(lo, 0.0), hi) if cur >= 0 else (lo, min(hi, 0.0))
            out.append((name, fld, s, lo, hi))
    return out


def _set(model: Model, name: str, fld: str, v: float) -> None:
    if name == "mass":
        model.mass_kg = float(v)
    else:
        setattr(model.effects[name], fld, float(v))


def _get(model: Model, name: str, fld: str) -> float:
    return model.mass_kg if name == "mass" else float(getattr(model.effects[name], fld))


def sim_fit(model: Model, exp: Experiment, names: list[str] | None = None, max_nfev: int = 40,
            nsub: int = DEFAULT_NSUB, use_known: bool = True) -> Model:
    """Minimise the replayed voltage error over the free parameters; returns a new model."""
    model = model.copy()
    spec = free_parameters(model, names)
    if not spec:
        return model
    scale = np.array([p[2] for p in spec])
    lo = np.array([p[3] for p in spec]) / scale
    hi = np.array([p[4] for p in spec]) / scale
    x0 = np.array([_get(model, n, f) for n, f, *_ in spec]) / scale
    span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    x0 = np.minimum(np.maximum(x0, lo + 1e-6 * span), hi - 1e-6 * span)
    w = exp.weight if exp.weight is not None else 1.0
    norm = float(np.linalg.norm(exp.vir * w))
    base = model.flat()
    index = _flat_index(model, spec)

    def flat_of(x: np.ndarray) -> np.ndarray:
        p = base.copy()
        if all(i >= 0 for i in index):
            p[index] = x * scale
            return p
        work = model.copy()
        for (n, f, *_), xi, s in zip(spec, x, scale, strict=True):
            _set(work, n, f, xi * s)
        return work.flat()

    # the last residual (where, its cost) and the last Jacobian (its cost)
    track: dict[str, Any] = {"nfev": 0, "x": None, "cost": 0.0, "J": None, "J_cost": 0.0,
                             "stop": False}

    def resid(x: np.ndarray) -> np.ndarray:
        r = w * (simulate_flat(exp, flat_of(x), nsub, use_known).u - exp.vir) / norm
        track.update(nfev=track["nfev"] + 1, x=x.copy(), cost=0.5 * float(r @ r))
        return r

    # forward differences, all perturbed replays in one parallel call. Impacts in a backlash
    # gap make the replay jump when a contact moves by a sub-step, so there the step is a
    # secant over 1 % of each scale instead of a tangent over 0.1 %
    rel = 1e-2 if "backlash" in model.effects else 1e-3

    def jac(x: np.ndarray) -> np.ndarray:
        # least_squares asks for a Jacobian after every accepted step, at the point whose
        # residual it has just evaluated
        at_last = track["x"] is not None and np.array_equal(track["x"], x)
        J_old = track["J"]
        if J_old is not None and at_last:
            # also after the last step, where nothing uses it: when the evaluations are spent,
            # or when this step is the one that ends the fit (it gained less than SIM_FIT_FTOL;
            # the callback then stops the fit)
            gain = (track["J_cost"] - track["cost"]) / max(track["J_cost"], 1e-300)
            if track["nfev"] >= max_nfev or gain < SIM_FIT_FTOL:
                track["stop"] = True
                return J_old
        h = rel * np.maximum(1.0, np.abs(x))
        h = np.where(x + h <= hi, h, -h)  # step inwards at an upper bound
        xs = [x] + [x + h[i] * (np.arange(len(x)) == i) for i in range(len(x))]
        u = simulate_batch_u(exp, np.array([flat_of(xi) for xi in xs]), nsub, use_known)
        lost = [i for i in range(len(x)) if not np.all(np.isfinite(u[i + 1]))]
        if lost:
            # a perturbed replay that diverged (an impact model stepped past what it can
            # integrate: tests seed backlash#3000088, a restart at a 0.3 load share)
            # would put NaN in the Jacobian, which least_squares cannot take: the difference
            # on the other side, where that is inside the bounds, else no slope this step
            u = np.array(u, copy=True)
            for i in lost:
                xo = x - h[i] * (np.arange(len(x)) == i)
                uo = None
                if lo[i] <= xo[i] <= hi[i]:
                    uo = simulate_batch_u(exp, np.array([flat_of(xo)]), nsub, use_known)[0]
                if uo is not None and np.all(np.isfinite(uo)):
                    h[i] = -h[i]
                    u[i + 1] = uo
                else:
                    u[i + 1] = u[0]
        J = np.column_stack([w * (u[i + 1] - u[0]) / (norm * h[i]) for i in range(len(x))])
        r0 = w * (u[0] - exp.vir) / norm
        track.update(J=J, J_cost=0.5 * float(r0 @ r0))
        return J

    res = least_squares(resid, x0, jac=jac, bounds=(lo, hi), max_nfev=max_nfev,
                        x_scale=1.0, method="trf", callback=lambda intermediate_result: track["stop"])
    for (n, f, *_), xi, s in zip(spec, res.x, scale, strict=True):
        _set(model, n, f, xi * s)
    return model


#: steps of the pattern search, in units of each parameter (:func:`_unit`), coarse to fine
PATTERN_STEPS = (0.03, 0.01, 0.003, 0.001)
#: moves tried either way along a parameter at each step: 1 to PATTERN_REACH steps
PATTERN_REACH = 3
PATTERN_SWEEPS = 2
#: the simplex's first edges, in units of each parameter; a load mass fraction's in absolute
#: terms (the valley of an impact in it is about 0.01 wide)
SIMPLEX_STEP = 0.01
SIMPLEX_STEP_FRACTION = 0.005
SIMPLEX_NFEV = 400
#: passes of :func:`impact_fit`, the next one run while the last lowered the error by
#: IMPACT_PASS_GAIN or more (a tests-block record: 2.68 % -> 2.02 % -> 1.77 %, the true model's
#: 1.83 %)
IMPACT_PASSES = 3
IMPACT_PASS_GAIN = 0.02


def _unit(fld: str, value: float, scale: float) -> float:
    """The size a search step is a fraction of: the value itself (at least its fit scale), a
    whole for a mass fraction."""
    return 1.0 if fld == "load_mass_fraction" else max(abs(value), scale)


def _pattern_search(model: Model, exp: Experiment, use_known: bool) -> tuple[Model, float]:
    """Coordinate search: along each free parameter in turn, the best of PATTERN_REACH steps
    either way (one parallel batch of replays) replaces the model when it lowers the error;
    steps shrink through PATTERN_STEPS, each size swept until nothing moves (PATTERN_SWEEPS at
    most)."""
    spec = free_parameters(model)
    best = model.copy()
    best_u = u_error(exp, simulate_flat(exp, best.flat(), use_known=use_known).u)
    for step in PATTERN_STEPS:
        for _ in range(PATTERN_SWEEPS):
            moved = False
            for name, fld, scale, lo, hi in spec:
                x0 = _get(best, name, fld)
                d = step * _unit(fld, x0, scale)
                options = []
                for j in range(-PATTERN_REACH, PATTERN_REACH + 1):
                    if j != 0 and lo <= x0 + j * d <= hi:
                        m = best.copy()
                        _set(m, name, fld, x0 + j * d)
                        options.append(m)
                if not options:
                    continue
                i, e = best_replayed(options, exp, use_known)
                if e < best_u:
                    best, best_u, moved = options[i], e, True
            if not moved:
                break
    return best, best_u


def _simplex_search(model: Model, exp: Experiment, use_known: bool) -> tuple[Model, float]:
    """Nelder-Mead over every free parameter, each in its own unit, bounds by clipping; it
    follows a valley that runs across the parameters, which the coordinate search zigzags."""
    spec = free_parameters(model)
    x0 = np.array([_get(model, n, f) for n, f, *_ in spec])
    units = np.array([_unit(f, x, s) for (_n, f, s, _lo, _hi), x in zip(spec, x0, strict=True)])
    lo = np.array([p[3] for p in spec])
    hi = np.array([p[4] for p in spec])

    def at(z: np.ndarray) -> Model:
        m = model.copy()
        for (name, fld, *_), v in zip(spec, np.clip(x0 + z * units, lo, hi), strict=True):
            _set(m, name, fld, float(v))
        return m

    def cost(z: np.ndarray) -> float:
        return u_error(exp, simulate_flat(exp, at(z).flat(), use_known=use_known).u)

    edges = [SIMPLEX_STEP_FRACTION if f == "load_mass_fraction" else SIMPLEX_STEP
             for _n, f, *_ in spec]
    simplex = np.vstack([np.zeros(len(spec)), np.diag(edges)])
    res = minimize(cost, np.zeros(len(spec)), method="Nelder-Mead",
                   options={"initial_simplex": simplex, "maxfev": SIMPLEX_NFEV,
                            "xatol": 1e-5, "fatol": 1e-4})
    return at(res.x), float(res.fun)


def impact_fit(model: Model, exp: Experiment, use_known: bool = True,
               nfev: int = 10) -> Model:
    """A replay fit for a model with impacts (a backlash gap), without derivatives.

    Each contact's instant moves with the parameters, and the voltage spike of the impact moves
    with it, so the replay error is a narrow V about the right values (a generated backlash
    record: 0.66 % at the true load mass fraction, 4-5 % at +-0.01) with a corner that a
    secant Jacobian steps across (the fit stopped at 4.8 %). A coordinate search, a short
    gradient fit, a simplex and a second coordinate search follow the valley down (0.42 %
    there), in passes while they gain (IMPACT_PASSES); the best model met is returned, never
    one worse than the start. The replay of a limit cycle, which locks to its record only close
    to the truth, has valleys of the same kind (``twin.diagnose.lost_replay_polish``)."""
    best = model
    best_u = u_error(exp, simulate_flat(exp, model.flat(), use_known=use_known).u)
    for _ in range(IMPACT_PASSES):
        a, _u = _pattern_search(best, exp, use_known)
        a = sim_fit(a, exp, None, max_nfev=nfev, use_known=use_known)
        b, _u = _simplex_search(a, exp, use_known)
        c, c_u = _pattern_search(b, exp, use_known)
        gain = 1.0 - c_u / best_u
        if c_u < best_u:
            best, best_u = c, c_u
        if gain < IMPACT_PASS_GAIN:
            break
    return best


def _flat_index(model: Model, spec: list[tuple[str, str, float, float, float]]) -> list[int]:
    """Slot of each free parameter in the flat vector (-1 when not a one-to-one slot)."""
    out = []
    for name, fld, *_ in spec:
        m1 = model.copy()
        p0 = m1.flat()
        _set(m1, name, fld, _get(m1, name, fld) + 1.2345)
        diff = np.nonzero(m1.flat() != p0)[0]
        out.append(int(diff[0]) if len(diff) == 1 else -1)
    return out


def replay(model: Model, exp: Experiment, nsub: int = DEFAULT_NSUB,
           use_known: bool = True) -> Simulation:
    return simulate_flat(exp, model.flat(), nsub, use_known)


def u_error(exp: Experiment, u: np.ndarray) -> float:
    """Relative error (%) of a replayed voltage ``u`` against the record's, with the record's
    weights (:attr:`Experiment.weight`): the ``u`` of :func:`errors`, for a voltage at hand."""
    return relerr(exp.vir, u, exp.weight)


def replayed_errors(models: list[Model], exp: Experiment, use_known: bool = True) -> list[float]:
    """The voltage error (%) of each model's replay of ``exp``, the replays in one parallel
    batch."""
    us = simulate_batch_u(exp, np.array([m.flat() for m in models]), use_known=use_known)
    return [u_error(exp, u) for u in us]


def best_replayed(models: list[Model], exp: Experiment,
                  use_known: bool = True) -> tuple[int, float]:
    """The index of the model whose replay of ``exp`` has the lowest voltage error (the first
    of equals), and that error (:func:`replayed_errors`)."""
    errs = replayed_errors(models, exp, use_known)
    i = int(np.argmin(errs))
    return i, errs[i]


def errors(model: Model, exp: Experiment, nsub: int = DEFAULT_NSUB,
           use_known: bool = True) -> dict[str, float]:
    sim = replay(model, exp, nsub, use_known)
    return relative_errors(exp.qm, exp.vir, sim.q, sim.u, exp.ts, exp.weight)
