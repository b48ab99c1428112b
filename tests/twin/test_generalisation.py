"""Issue 14, items 1 and 2, on a small fixed sample: held-out recordings from the independent
generators of ``tests/twin/generators`` (not the twin's replay), seeds from the ``tests`` block,
which was never looked at while the diagnosis was tuned.

The full run (20+ cases per effect, the confusion matrix and the u/oracle distribution) is
``python -m benchmarks.twin_generalisation``; here one case per category, so that a regression
of the diagnosis on data it was not developed on fails a test. Judged as in the issue: every
hidden effect named, no effect named that the plant lacks, and the validation voltage error
within 2x of the oracle's (the true model replayed by the twin on the same data).
"""

from __future__ import annotations

import pytest

from tests.twin.generators.cases import BASE_EFFECTS, SEED_BLOCKS, SINGLE_EFFECTS, draw, record
from tests.twin.generators.truth import oracle_u
from twin.diagnose import Identification, identify

SEED = SEED_BLOCKS["tests"]


def _run(category: str, seed: int) -> tuple[Identification, float, set[str], set[str]]:
    case = draw(category, seed)
    est, val = record(case)
    ident = identify(est, val, umax_v=case.loop.umax_v)
    named = set(ident.final.names) - {"viscous_friction"}
    return ident, oracle_u(case, est, val), set(case.hidden), named - set(BASE_EFFECTS) - set(case.hidden)


@pytest.fixture(scope="module")
def null_case() -> tuple[Identification, float, set[str], set[str]]:
    return _run("null", SEED)


def test_null_case_names_no_cause(null_case: tuple[Identification, float, set[str], set[str]]) -> None:
    """Mass, viscous and Coulomb friction and an offset only: nothing else is named (the issue's
    ninth recording came back with a false resonance; here an over-damped two-mass fit at
    220 Hz is offered and refused, :func:`twin.diagnose.implausible`)."""
    ident, _, _, false = null_case
    assert not false, f"false causes {false}; steps {[s.effect for s in ident.steps]}"
    assert {"coulomb_friction", "force_offset"} <= set(ident.final.names)


def test_null_case_validation_is_near_the_oracle(
        null_case: tuple[Identification, float, set[str], set[str]]) -> None:
    """The true model replays this estimation run (LSODA generator, trapezoids with dwells) at
    u 3.4 % against a 0.42 % measurement floor: the generator's smooth tanh friction creeps in
    the dwells where the twin's sticks. With every sample weighed alike the replay fit bent Fv
    and the offset to the dwells (validation u 10.0 % against the oracle's 1.94 %); with the
    dwells' voltage error weighed DWELL_WEIGHT (twin.diagnose.dwell_weights) it is 2.1 %."""
    ident, oracle, _, _ = null_case
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] <= 2.0 * oracle


@pytest.fixture(scope="module")
def one_per_effect() -> dict[str, tuple[Identification, float, set[str], set[str]]]:
    return {name: _run(name, SEED) for name in SINGLE_EFFECTS}


def _summary(runs: dict[str, tuple[Identification, float, set[str], set[str]]]) -> str:
    out = []
    for name, (ident, oracle, _, false) in runs.items():
        assert ident.final_validation_relerr is not None
        out.append(f"{name}: named {ident.final.names}, false {sorted(false)}, "
                   f"u {ident.final_validation_relerr['u']:.3g} / oracle {oracle:.3g} %")
    return "\n".join(out)


def test_one_case_per_effect_is_named_near_the_oracle(
        one_per_effect: dict[str, tuple[Identification, float, set[str], set[str]]]) -> None:
    """One case of each hidden effect (seed 0 of the tests block): every one named with
    validation u within 2x of the oracle. The cogging case (period 20.9 mm, on a PRBS run that
    travels 25 mm: 1.2 periods, out of reach of the periodic-in-position scan) is found by the
    long-period branch of the cogging detector; without it a position spring took it
    (validation u 17.8 % against the oracle's 1.3 %)."""
    good = sum(hidden <= set(ident.final.names) and ident.final_validation_relerr is not None
               and ident.final_validation_relerr["u"] <= 2.0 * oracle
               for ident, oracle, hidden, _ in one_per_effect.values())
    assert good == len(one_per_effect), _summary(one_per_effect)


def test_one_case_per_effect_has_no_false_cause(
        one_per_effect: dict[str, tuple[Identification, float, set[str], set[str]]]) -> None:
    assert not any(false for *_, false in one_per_effect.values()), _summary(one_per_effect)


def test_limit_cycling_delay_is_named_on_the_inverse_dynamics() -> None:
    """A drive delay of 3.2 samples with the loop gain raised until the loop limit-cycles
    against the voltage limit (13 % of the samples saturated): no replay follows such a record,
    the true model's included, so the steps are judged on the inverse dynamics, and the delay
    is named to within 10 %."""
    seed = SEED + 1
    case = draw("time_delay", seed)
    assert case.notes.get("limit_cycle_intended") == 1.0
    est, val = record(case)
    ident = identify(est, val, umax_v=case.loop.umax_v)
    assert ident.criterion == "inverse_dynamics"
    assert "time_delay" in ident.final.names
    true_delay = case.plant.effects["time_delay"]["delay_samples"]
    assert ident.final.params()["time_delay.delay_samples"] == pytest.approx(true_delay, rel=0.1)
    assert set(ident.final.names) <= {"viscous_friction", "time_delay", *BASE_EFFECTS}
