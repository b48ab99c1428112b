"""Benchmark: does the twin generalise to recordings it has never seen?

Run: ``.venv/bin/python -m benchmarks.twin_generalisation [--cases 20] [--workers 2]``

Each case is a machine drawn at random by the independent generators of
``tests/twin/generators`` (two integrators that share no code with the twin: LSODA on a smooth
continuous plant, or semi-implicit Euler with stick-slip friction; masses 20-200 kg; five
reference families; encoder resolution and voltage noise of several sizes; the voltage limit
reached or not), with one hidden effect, a pair of them, or none (the null case), on top of
viscous and Coulomb friction and a force offset. The twin fits the estimation run and is judged
on the validation run (another reference family). Printed:

- the confusion matrix: true category x effects the twin named (how many cases);
- per category: named (every hidden effect in the final model), false causes (an effect named
  that the plant does not have), and the distribution of validation ``u`` / oracle ``u``, the
  oracle being the true model replayed by the twin (``tests.twin.generators.truth``);
- the two figures of the issue: single-effect cases named with u within 2x of the oracle, and
  cases with a false cause.

The seeds come from the ``benchmark`` block of ``SEED_BLOCKS``, never used while tuning the
diagnosis (``--block tuning`` runs the block that was; ``--block tests``, the block the unit
tests draw from, is a third sample). The single-effect share comes with its 95 % interval: on
160 cases it is about +-5 points wide, and the blocks differ by that much. Final code of the
eleventh session (2026-12-25), single-effect cases named within 2x, counted as printed here
(a case with a false cause beside its named effect still counts; the false causes are the second
figure): benchmark 0-19 92.5 %, tests 0-19 88.1 %, and two blocks no session had looked at,
benchmark 40-59 88.8 % and tests 70-89 93.8 %; the four blocks never tuned on, pooled, 90.8 %
(581 of 640; 90.0 % if a false cause also fails the case), false causes 2.5, 2.5, 3.5 and 0.0 %.
The blocks opened for development: tuning 94.4 %, benchmark 20-39 90.6 %, tests 50-69 90.6 %.
More seeds of one block: ``--first 20 --cases 80 --categories external_force`` runs seeds 20-99 of the
category (tuning, 2026-12-24: 95.0 % named within 2x, 82.5 % before 8499cce; backlash seeds
0-79: 87.5 %, 85 % before f25b39f, 76 % before 82f0837). The limit-cycling delays (printed
apart) are the noisiest figure: their validation replay locks to the record or does not.

Run time: 200 cases (20 per category) took 430-470 s on 2 workers on the shared 2-core
machine (1-16 s per case; the backlash cases, whose final fit restarts and searches without
derivatives, are the slowest).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import binomtest

from tests.twin.generators.cases import (
    BASE_EFFECTS,
    CATEGORIES,
    SEED_BLOCKS,
    SINGLE_EFFECTS,
    draw,
    record,
    saturated_fraction,
)
from tests.twin.generators.truth import oracle_u
from twin.diagnose import identify

COLUMNS = (*SINGLE_EFFECTS, "coulomb_friction", "force_offset", "saturation")


@dataclass
class Outcome:
    category: str
    seed: int
    label: str
    hidden: tuple[str, ...]
    named: list[str]
    false_causes: list[str]
    val_u: float
    oracle_u: float
    est_u: float
    saturated: float
    seconds: float
    findings: list[str] = field(default_factory=list)
    notes: dict[str, float] = field(default_factory=dict)

    @property
    def all_named(self) -> bool:
        return set(self.hidden) <= set(self.named)

    @property
    def ratio(self) -> float:
        return self.val_u / max(self.oracle_u, 1e-9)

    @property
    def success(self) -> bool:
        return self.all_named and self.ratio <= 2.0 and not self.false_causes


def run_case(category: str, seed: int) -> Outcome:
    case = draw(category, seed)
    est, val = record(case)
    t0 = time.perf_counter()
    ident = identify(est, val, umax_v=case.loop.umax_v)
    seconds = time.perf_counter() - t0
    named = [n for n in ident.final.names if n != "viscous_friction"]
    truth = set(case.hidden) | set(BASE_EFFECTS)
    assert ident.final_validation_relerr is not None
    return Outcome(
        category, seed, case.label, case.hidden, named,
        [n for n in named if n not in truth],
        ident.final_validation_relerr["u"], oracle_u(case, est, val), ident.final_relerr["u"],
        max(saturated_fraction(est), saturated_fraction(val)), seconds,
        [f.effect for f in getattr(ident, "validation_findings", [])], dict(case.notes))


def _pct(x: float) -> str:
    return f"{100 * x:5.1f} %"


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """The 95 % (Wilson score) interval of a share measured on ``n`` cases: 160 cases pin a
    share near 90 % down to about +-5 points, so two seed blocks may differ by that much."""
    ci = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def report(outcomes: list[Outcome]) -> None:
    cats = [c for c in CATEGORIES if any(o.category == c for o in outcomes)]
    short = {n: n.split("_")[0][:8] for n in COLUMNS}
    print("\nconfusion matrix: true category (rows) x effects named (columns), number of cases")
    print(f"{'':22s}{'n':>4s}" + "".join(f"{short[c]:>9s}" for c in COLUMNS) + f"{'other':>9s}")
    for cat in cats:
        rows = [o for o in outcomes if o.category == cat]
        cnt = Counter(n for o in rows for n in o.named)
        other = sum(v for k, v in cnt.items() if k not in COLUMNS)
        print(f"{cat:22s}{len(rows):4d}" + "".join(f"{cnt.get(c, 0):9d}" for c in COLUMNS)
              + f"{other:9d}")
    print("\nper category: named = every hidden effect in the final model; u ratio = "
          "validation u / oracle u")
    print(f"{'':22s}{'named':>8s}{'false':>8s}{'ok':>8s}{'ratio p10':>11s}{'p50':>7s}{'p90':>7s}"
          f"{'max':>8s}{'s/case':>8s}")
    for cat in cats:
        rows = [o for o in outcomes if o.category == cat]
        r = np.array([o.ratio for o in rows])
        named = np.mean([o.all_named for o in rows])
        false = np.mean([bool(o.false_causes) for o in rows])
        ok = np.mean([o.success for o in rows])
        print(f"{cat:22s}{_pct(float(named)):>8s}{_pct(float(false)):>8s}{_pct(float(ok)):>8s}"
              f"{np.percentile(r, 10):11.2f}{np.percentile(r, 50):7.2f}{np.percentile(r, 90):7.2f}"
              f"{r.max():8.2f}{np.mean([o.seconds for o in rows]):8.2f}")
    single = [o for o in outcomes if len(o.hidden) == 1]
    if single:
        hits = sum(o.all_named and o.ratio <= 2.0 for o in single)
        lo, hi = wilson_interval(hits, len(single))
        print(f"\nsingle-effect cases named with u within 2x of the oracle: "
              f"{_pct(hits / len(single))} of {len(single)} (95 % interval {100 * lo:.1f}-"
              f"{100 * hi:.1f} %; target >= 90 %)")
    false = np.mean([bool(o.false_causes) for o in outcomes])
    print(f"cases with a false cause: {_pct(float(false))} of {len(outcomes)} (target < 5 %)")
    lc = [o for o in outcomes if o.notes.get("limit_cycle_intended")]
    if lc:
        print(f"limit-cycling delay cases: {len(lc)}, named {sum(o.all_named for o in lc)}, "
              f"u ratio {', '.join(f'{o.ratio:.2f}' for o in lc)}")
    bad = [o for o in outcomes if not o.success]
    if bad:
        print("\ncases that miss (named, false causes, validation u / oracle u):")
        for o in bad:
            print(f"  {o.label:58s} named {','.join(o.named) or '-'}; false "
                  f"{','.join(o.false_causes) or '-'}; u {o.val_u:.3g} / {o.oracle_u:.3g} %"
                  f" (sat {o.saturated:.2f})")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=20, help="cases per category (default 20)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--block", choices=sorted(SEED_BLOCKS), default="benchmark",
                    help="seed block (default: benchmark, never used while tuning)")
    ap.add_argument("--categories", default=",".join(CATEGORIES),
                    help=f"comma-separated subset of {','.join(CATEGORIES)}")
    ap.add_argument("--first", type=int, default=0, help="offset of the first seed in the block")
    args = ap.parse_args(argv)
    cats = [c.strip() for c in args.categories.split(",") if c.strip()]
    base = SEED_BLOCKS[args.block] + args.first
    jobs = [(c, base + i) for i in range(args.cases) for c in cats]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        outcomes = list(pool.map(run_case, *zip(*jobs, strict=True)))
    print(f"{len(outcomes)} cases ({args.cases} per category, seed block {args.block!r}) in "
          f"{time.perf_counter() - t0:.0f} s on {args.workers} worker(s)")
    report(outcomes)


if __name__ == "__main__":
    main()
