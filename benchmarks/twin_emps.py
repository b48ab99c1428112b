"""Benchmark: the twin on the real EMPS data (wall time, errors vs published, flexible mode).

Run: .venv/bin/python -m benchmarks.twin_emps [path/to/emps]  (default: data/emps, shipped)

1. Wall time of the full fit (DATA_EMPS.mat, validated on DATA_EMPS_PULSES.mat with the pulses
   known); target < 10 s on the 2-core machine. Numba compilation is timed separately (first
   replay), it is cached on disk after the first run; the replays kept in memory are dropped
   before the fit, so it starts cold.
2. Final validation errors next to the published simulation figures.
3. The flexible mode the authors suspect in the pulse data ("a flexibility that was
   accidentally excited by the pulses"): the two-mass structure of the vocabulary fitted on
   the estimation run (as the diagnosis judges it) and on the pulse run, each checked on the
   other run; and the alternative the pulse edges point to, a drive lag (``time_delay``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from drives.plant.effects import Resonance, TimeDelay
from twin.datasets import EMPS_DIR, Experiment, load
from twin.diagnose import (
    ACCEPT_REL_GAIN,
    STRUCTURAL_REL_GAIN,
    calibrate_known,
    detect_resonance,
    identify,
    residuals,
)
from twin.fit import Model, errors, sim_fit
from twin.replay import clear_replay_cache

PUBLISHED_VALIDATION = {"q": 0.0080, "v": 0.479, "a": 19.8, "u": 8.94}
PUBLISHED_ESTIMATION = {"q": 0.0138, "v": 0.229, "a": 8.60, "u": 5.85}
TARGET_S = 10.0
#: evaluations of each replay fit of section 3
NFEV = 12


def _row(name: str, e: dict[str, float]) -> str:
    return f"  {name:38s}" + "".join(f"{e[k]:>10.4g}" for k in ("q", "v", "a", "u"))


def _two_mass_fits(model: Model, exp: Experiment) -> list[Model]:
    """The rigid model plus a two-mass mode fitted on ``exp`` from the resonance detector's
    best scan points and from a light, damped mode near the residual's peaks."""
    cand = detect_resonance(model, residuals(model, exp), exp)
    starts: list[Resonance] = [Resonance(85.0, 0.2, 0.15), Resonance(50.0, 0.1, 0.15)]
    if cand is not None:
        print(f"  resonance detector on {exp.name}: {cand.evidence}")
        starts = [e for e in (cand.effect, *cand.alternatives[:1]) if isinstance(e, Resonance)] + starts
    return [sim_fit(model.with_effect(e), exp, None, max_nfev=NFEV) for e in starts]


def _tag(m: Model) -> str:
    res = m.effects["resonance"]
    assert isinstance(res, Resonance)
    return (f"{res.frequency_hz:.4g} Hz z={res.damping_ratio:.2g} "
            f"r={res.load_mass_fraction:.2g}")


def flexible_mode(model: Model, est: Experiment, val: Experiment) -> None:
    header = "                                                 q         v         a         u"
    rigid_est = sim_fit(model, est, None, max_nfev=NFEV)
    e0, v0 = errors(rigid_est, est), errors(rigid_est, val)
    print("\n3a. two-mass mode fitted on the estimation run (the diagnosis' test), checked on "
          "the pulse run")
    flex = min(_two_mass_fits(rigid_est, est), key=lambda m: errors(m, est)["u"])
    e1, v1 = errors(flex, est), errors(flex, val)
    gain = 1.0 - e1["u"] / e0["u"]
    print(header)
    print(_row("rigid: estimation", e0))
    print(_row("rigid: pulses", v0))
    print(_row(f"two-mass {_tag(flex)}: estim.", e1))
    print(_row("two-mass: pulses", v1))
    print(f"  estimation u gain {100 * gain:.3g} % (a structure needs "
          f"{100 * STRUCTURAL_REL_GAIN:.3g} %); on the pulse run u {v0['u']:.3g} -> {v1['u']:.3g} %, "
          f"a {v0['a']:.3g} -> {v1['a']:.3g} %")

    print("\n3b. fitted on the pulse run, where the authors see the mode, checked on the "
          "estimation run")
    rigid_val = sim_fit(model, val, None, max_nfev=NFEV)
    print(header)
    print(_row("rigid refit on pulses: pulses", errors(rigid_val, val)))
    print(_row("rigid refit on pulses: estimation", errors(rigid_val, est)))
    for f in _two_mass_fits(rigid_val, val):
        print(_row(f"two-mass {_tag(f)}: pulses", errors(f, val)))
        print(_row("    cross-check on estimation", errors(f, est)))

    print("\n3c. the alternative: a drive lag (time_delay, samples), fitted on each run")
    print(header)
    for name, exp, other in (("estimation", est, val), ("pulses", val, est)):
        base = rigid_est if exp is est else rigid_val
        lag = sim_fit(base.with_effect(TimeDelay(0.25)), exp, None, max_nfev=NFEV)
        d = lag.delay_samples
        e_lag = errors(lag, exp)
        print(_row(f"delay {d:.3g} fitted on {name}: {name}", e_lag))
        print(_row(f"    cross-check on {'pulses' if exp is est else 'estimation'}",
                   errors(lag, other)))
        if exp is est:
            gain = 1.0 - e_lag["u"] / e0["u"]
            print(f"  estimation u gain of the delay {100 * gain:.3g} % (a step needs "
                  f"{100 * ACCEPT_REL_GAIN:.3g} %; the diagnosis proposes a delay from "
                  "0.3 samples on its inverse-dynamics scan)")


def main() -> None:
    data = Path(sys.argv[1]) if len(sys.argv) > 1 else EMPS_DIR
    est = load(data / "DATA_EMPS.mat")
    val = load(data / "DATA_EMPS_PULSES.mat")

    t0 = time.perf_counter()
    errors(Model.baseline(), est.slice(0, 100))  # compile (or load) the replay kernels
    t_compile = time.perf_counter() - t0

    clear_replay_cache()
    t0 = time.perf_counter()
    c0 = time.process_time()
    ident = identify(est, val)
    t_fit = time.perf_counter() - t0
    c_fit = time.process_time() - c0
    print(f"kernel compile/load: {t_compile:.2f} s")
    print(f"full EMPS fit with validation: {t_fit:.2f} s wall, {c_fit:.2f} s CPU "
          f"(target < {TARGET_S:.3g} s wall)")
    print("steps: " + " -> ".join(["baseline", *[s.effect for s in ident.steps]]))
    for name, score, why in ident.rejected:
        print(f"  not kept: {name} ({score:.3g}): {why}")
    for k, v in ident.final.params().items():
        print(f"  {k:40s} {v:.6g}")

    print("\nrelative errors, %                            q         v         a         u")
    print(_row("published, estimation", PUBLISHED_ESTIMATION))
    print(_row("twin final, estimation", ident.final_relerr))
    print(_row("published, validation", PUBLISHED_VALIDATION))
    assert ident.final_validation_relerr is not None
    print(_row("twin baseline, validation", ident.baseline_validation_relerr or {}))
    print(_row("twin final, validation", ident.final_validation_relerr))
    beats = all(ident.final_validation_relerr[k] < v for k, v in PUBLISHED_VALIDATION.items())
    print(f"  every validation error beats the published one: {beats}")

    # the pulse run with its injection at the amplitude the drive output shows, as the
    # identification uses it (twin.diagnose.calibrate_known)
    val_cal, _ = calibrate_known(val, ident.final.umax_v)
    t0 = time.perf_counter()
    flexible_mode(ident.final, est, val_cal)
    print(f"  ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
