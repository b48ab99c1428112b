"""Random held-out cases: a machine with hidden effects and two recordings of it.

A case is drawn from its category and seed alone (``draw``): mass 20-200 kg, loop gains placed
for that mass, encoder resolution and voltage noise of several sizes, two reference families
(one for the estimation run, another for the validation run), a generator (``ivp``: LSODA on
a smooth continuous plant; ``euler``: semi-implicit Euler with stick-slip friction), and the
hidden effect(s) with random parameters. ``record`` runs the generator twice.

Seed blocks are kept apart (``SEED_BLOCKS``): the diagnosis was tuned on ``tuning`` seeds only;
the benchmark and the tests use their own blocks, never looked at while tuning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tests.twin.generators import euler_plant, ivp_plant
from tests.twin.generators.references import FAMILIES
from tests.twin.generators.spec import Loop, Plant, Sensors
from twin.datasets import Experiment

SINGLE_EFFECTS = (
    "cogging",
    "resonance",
    "time_delay",
    "position_spring",
    "asymmetric_friction",
    "stribeck_friction",
    "external_force",
    "backlash",
)
CATEGORIES = ("null", *SINGLE_EFFECTS, "pair")
#: always present in the plant; the twin's baseline is mass + viscous, it must find the others
BASE_EFFECTS = ("viscous_friction", "coulomb_friction", "force_offset")
#: both two-mass structures at once are outside the vocabulary's semantics (one coupling)
EXCLUDED_PAIRS = {frozenset({"resonance", "backlash"})}
SEED_BLOCKS = {"tuning": 1_000_000, "benchmark": 2_000_000, "tests": 3_000_000}
DURATION_S = 5.0


@dataclass
class Case:
    category: str
    seed: int
    generator: str
    plant: Plant
    loop: Loop
    sensors: Sensors
    references: tuple[str, str]
    hidden: tuple[str, ...]
    duration_s: float = DURATION_S
    notes: dict[str, float] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.category}#{self.seed} ({self.generator}, {self.references[0]}/{self.references[1]})"


def _logu(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _hidden_effect(name: str, rng: np.random.Generator, m: float, stroke: float,
                   fv: float, fc: float, f_max: float) -> dict[str, float]:
    if name == "cogging":
        return {"amplitude_n": m * rng.uniform(0.03, 0.12), "period_m": _logu(rng, 0.004, 0.03),
                "phase_rad": rng.uniform(-math.pi, math.pi)}
    if name == "resonance":
        return {"frequency_hz": rng.uniform(15.0, 120.0), "damping_ratio": _logu(rng, 0.02, 0.15),
                "load_mass_fraction": rng.uniform(0.15, 0.7)}
    if name == "time_delay":
        return {"delay_samples": rng.uniform(0.7, 4.0)}
    if name == "position_spring":
        return {"k_n_m": rng.uniform(10.0, 60.0) / (0.5 * stroke),
                "q0_m": rng.uniform(-0.3, 0.3) * stroke}
    if name == "asymmetric_friction":
        return {"dfc_n": fc * rng.uniform(-0.1, 0.1),
                "dfv_n_s_m": fv * rng.uniform(0.15, 0.4) * rng.choice([-1.0, 1.0])}
    if name == "stribeck_friction":
        return {"dfs_n": fc * rng.uniform(0.3, 1.0), "vs_m_s": _logu(rng, 0.002, 0.02),
                "delta": rng.uniform(1.0, 2.0)}
    if name == "external_force":
        # at least three pulses per record, so that the period is seen in either run
        period = rng.uniform(0.6, 1.6)
        return {"amplitude_n": f_max * rng.uniform(0.1, 0.4) * rng.choice([-1.0, 1.0]),
                "onset_s": rng.uniform(0.2, 1.0), "width_s": rng.uniform(0.1, 0.45) * period,
                "period_s": period, "count": 0.0, "at_drive": float(rng.random() < 0.5)}
    if name == "backlash":
        return {"gap_m": _logu(rng, 2e-5, 4e-4), "load_mass_fraction": rng.uniform(0.3, 0.8),
                "contact_frequency_hz": rng.uniform(80.0, 250.0)}
    raise KeyError(f"no hidden effect {name!r}")


def draw(category: str, seed: int) -> Case:
    """The case of this category and seed (deterministic)."""
    if category not in CATEGORIES:
        raise KeyError(f"unknown category {category!r}; known: {', '.join(CATEGORIES)}")
    rng = np.random.default_rng([seed, CATEGORIES.index(category)])
    m = _logu(rng, 20.0, 200.0)
    fv = m * rng.uniform(0.8, 3.0)
    fc = m * rng.uniform(0.08, 0.35)
    offset = m * rng.uniform(0.01, 0.05) * rng.choice([-1.0, 1.0])
    stroke = rng.uniform(0.05, 0.25)
    if category == "null":
        hidden: tuple[str, ...] = ()
    elif category == "pair":
        while True:
            pick = tuple(sorted(rng.choice(SINGLE_EFFECTS, 2, replace=False).tolist()))
            if frozenset(pick) not in EXCLUDED_PAIRS:
                break
        hidden = pick
    else:
        hidden = (category,)
    gtau = rng.uniform(10.0, 50.0)
    f_max = 10.0 * gtau
    effects = {"viscous_friction": {"fv_n_s_m": fv}, "coulomb_friction": {"fc_n": fc},
               "force_offset": {"offset_n": offset}}
    for name in hidden:
        effects[name] = _hidden_effect(name, rng, m, stroke, fv, fc, f_max)
    plant = Plant(m, effects, contact_damping_ratio=rng.uniform(0.3, 0.7))
    # loop: velocity-loop bandwidth and position-loop damping placed for this mass
    wv = rng.uniform(60.0, 250.0)
    zeta = rng.uniform(0.35, 0.7)
    notes: dict[str, float] = {}
    limit_cycle = "time_delay" in hidden and rng.random() < 0.3
    if limit_cycle:
        effects["time_delay"]["delay_samples"] = rng.uniform(2.5, 4.0)
        zeta = 0.5
    kv = m * wv / gtau
    loop = Loop(kp_1_s=wv / (4 * zeta * zeta), kv_v_s_m=kv, gtau_n_v=gtau)
    # encoder: the velocity term of one count must stay well below the voltage range
    cpm = _logu(rng, 5e6, 1e8)
    cpm = max(cpm, kv / (2 * loop.ts_s * 0.3))
    sensors = Sensors(counts_per_m=cpm, voltage_noise_v=_logu(rng, 0.002, 0.05))
    fams = list(FAMILIES)
    refs = (fams[int(rng.integers(len(fams)))], fams[int(rng.integers(len(fams)))])
    # the LSODA generator costs about 0.5 ms per sample, the Euler one 10 us: 40 % / 60 %
    generator = "ivp" if rng.random() < 0.4 else "euler"
    # reference reach: the drive's force budget decides the acceleration; above 1 it saturates
    speed = rng.uniform(0.05, 0.4)
    a_cap = max(f_max - fc - fv * speed - abs(offset), 0.2 * f_max) / m
    # a delayed loop is kept off the limit by its reference; the limit cycle does it there
    notes["accel_m_s2"] = a_cap * rng.uniform(0.3, 0.8 if "time_delay" in hidden else 1.3)
    notes["speed_m_s"] = speed
    notes["stroke_m"] = stroke
    case = Case(category, seed, generator, plant, loop, sensors, refs, hidden, notes=notes)
    if limit_cycle:
        _place_limit_cycle(case)
    elif "time_delay" in hidden:
        _hold_loop(case)
    return case


def _hold_loop(case: Case) -> None:
    """Lower the loop gain until the delayed loop holds (no more than 2 % of the samples at
    the voltage limit), checked with the Euler generator on the estimation reference."""
    t, qg = _reference(case, 0)
    lp = case.loop
    for _ in range(20):
        _, vir = euler_plant.simulate(case.plant, lp, case.sensors, qg, seed=0)
        if float(np.mean(np.abs(vir) > lp.umax_v - 0.1)) <= 0.02:
            break
        lp = Loop(kp_1_s=lp.kp_1_s * 0.85, kv_v_s_m=lp.kv_v_s_m * 0.85, gtau_n_v=lp.gtau_n_v)
    case.loop = lp


def _place_limit_cycle(case: Case) -> None:
    """Raise the loop gain until the delayed loop limit-cycles against the voltage limit.

    The onset is sharp (on one case: 0 % of samples saturated at 0.45 of the gain that puts
    the velocity loop's crossover at a quarter turn of lag, 25 % at 0.5, 61 % at 0.55), so the
    gain is stepped up until 10-45 % of the estimation run's samples saturate. The search runs
    the Euler generator whatever the case's own generator is, so that it stays cheap."""
    d = case.plant.effects["time_delay"]["delay_samples"]
    crit = math.pi / (2 * (d + 1.5) * case.loop.ts_s)
    t, qg = _reference(case, 0)
    m, gtau = case.plant.mass_kg, case.loop.gtau_n_v
    stable = None
    for fac in np.arange(0.2, 1.2, 0.01):
        wv = fac * crit
        loop = Loop(kp_1_s=wv, kv_v_s_m=m * wv / gtau, gtau_n_v=gtau)
        _, vir = euler_plant.simulate(case.plant, loop, case.sensors, qg, seed=0)
        sat = float(np.mean(np.abs(vir) > loop.umax_v - 0.1))
        if sat < 0.1:
            stable = loop
            continue
        if sat <= 0.45:
            case.loop = loop
            case.notes["limit_cycle_intended"] = 1.0
            case.notes["saturated_search"] = sat
            return
        break
    # the onset jumped past the band: the highest gain that still held, delay and all
    if stable is not None:
        case.loop = stable


def _reference(case: Case, which: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng([case.seed, 7919 + which])
    t = np.arange(int(round(case.duration_s / case.loop.ts_s))) * case.loop.ts_s
    fam = FAMILIES[case.references[which]]
    return t, fam(t, rng, case.notes["stroke_m"], case.notes["speed_m_s"], case.notes["accel_m_s2"])


def record(case: Case) -> tuple[Experiment, Experiment]:
    """(estimation, validation): two runs of the same machine on different references."""
    sim = ivp_plant.simulate if case.generator == "ivp" else euler_plant.simulate
    out = []
    for which, tag in enumerate(("estimation", "validation")):
        t, qg = _reference(case, which)
        qm, vir = sim(case.plant, case.loop, case.sensors, qg, seed=case.seed * 2 + which)
        if not (np.all(np.isfinite(qm)) and np.all(np.isfinite(vir))):
            raise RuntimeError(f"{case.label}: the {tag} run diverged")
        out.append(Experiment(t, qg, qm, vir, case.loop.kp_1_s, case.loop.kv_v_s_m,
                              case.loop.gtau_n_v, None, f"{case.category}-{case.seed}-{tag}"))
    return out[0], out[1]


def saturated_fraction(exp: Experiment, umax_v: float = 10.0) -> float:
    """Share of samples at the voltage limit (noise allowed for)."""
    return float(np.mean(np.abs(exp.vir) > umax_v - 0.1))
