"""Benchmark: the twin on the real EMPS data (wall time, errors vs published, flexible mode).

Run: .venv/bin/python -m benchmarks.twin_emps [path/to/emps]  (default: data/emps, shipped)

1. Wall time of the full fit (DATA_EMPS.mat, validated on DATA_EMPS_PULSES.mat with the pulses
   known); target < 30 s on the 2-core machine. Numba compilation is timed separately (first
   replay), it is cached on disk after the first run.
2. Final validation errors next to the published simulation figures.
3. The flexible mode the authors suspect in the pulse data: the resonance test and a two-mass
   refit on DATA_EMPS_PULSES.mat, and what it buys on both files.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from drives.plant.effects import Resonance
from twin.datasets import EMPS_DIR, load
from twin.diagnose import detect_resonance, identify, residuals
from twin.fit import Model, errors, sim_fit

PUBLISHED_VALIDATION = {"q": 0.0080, "v": 0.479, "a": 19.8, "u": 8.94}
PUBLISHED_ESTIMATION = {"q": 0.0138, "v": 0.229, "a": 8.60, "u": 5.85}


def _row(name: str, e: dict[str, float]) -> str:
    return f"  {name:34s}" + "".join(f"{e[k]:>10.4g}" for k in ("q", "v", "a", "u"))


def main() -> None:
    data = Path(sys.argv[1]) if len(sys.argv) > 1 else EMPS_DIR
    est = load(data / "DATA_EMPS.mat")
    val = load(data / "DATA_EMPS_PULSES.mat")

    t0 = time.perf_counter()
    errors(Model.baseline(), est.slice(0, 100))  # compile (or load) the replay kernels
    t_compile = time.perf_counter() - t0

    t0 = time.perf_counter()
    ident = identify(est, val)
    t_fit = time.perf_counter() - t0
    print(f"kernel compile/load: {t_compile:.2f} s")
    print(f"full EMPS fit with validation: {t_fit:.2f} s wall (target < 30 s)")
    print("steps: " + " -> ".join(["baseline", *[s.effect for s in ident.steps]]))
    for k, v in ident.final.params().items():
        print(f"  {k:40s} {v:.6g}")

    print("\nrelative errors, %                        q         v         a         u")
    print(_row("published, estimation", PUBLISHED_ESTIMATION))
    print(_row("twin final, estimation", ident.final_relerr))
    print(_row("published, validation", PUBLISHED_VALIDATION))
    assert ident.final_validation_relerr is not None
    print(_row("twin baseline, validation", ident.baseline_validation_relerr or {}))
    print(_row("twin final, validation", ident.final_validation_relerr))
    beats = all(ident.final_validation_relerr[k] < v for k, v in PUBLISHED_VALIDATION.items())
    print(f"  every validation error beats the published one: {beats}")

    # the flexible mode: look for it where the pulses excite it
    print("\nflexible mode in the pulse data (DATA_EMPS_PULSES.mat, pulses known):")
    t0 = time.perf_counter()
    model = ident.final
    r = residuals(model, val)
    cand = detect_resonance(model, r, val)
    if cand is None:
        print("  no resonance candidate")
        return
    print(f"  evidence: {cand.evidence}")
    # start from the scan's best and from a light, damped mode near the residual peaks
    first = cand.effect
    assert isinstance(first, Resonance)
    starts = [first, Resonance(85.0, 0.2, 0.15), Resonance(50.0, 0.1, 0.15),
              Resonance(100.0, 0.1, 0.15)]
    rigid = sim_fit(model, val, None, max_nfev=30)
    print("                                             q         v         a         u")
    print(_row("rigid, refit on pulses: pulses", errors(rigid, val)))
    print(_row("rigid, refit on pulses: estimation", errors(rigid, est)))
    for e in starts:
        flex = sim_fit(model.with_effect(e), val, None, max_nfev=30)
        res = flex.effects["resonance"]
        assert isinstance(res, Resonance)
        tag = (f"{res.frequency_hz:.4g} Hz z={res.damping_ratio:.2g} "
               f"r={res.load_mass_fraction:.2g}")
        print(f"  two-mass from {e.frequency_hz:.3g} Hz -> {tag}")
        print(_row("    on pulses", errors(flex, val)))
        print(_row("    on estimation (cross-check)", errors(flex, est)))
    print(f"  ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
