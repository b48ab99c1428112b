"""A weak cheap step does not pre-empt the two-mass structures (``STRUCTURAL_ALONGSIDE``).

The forward selection scans backlash and resonance only in a round where no cheap hypothesis
earns a step. On a plant with backlash, Coulomb friction then took the first step at a score
of 0.18 (estimation u 46 -> 38 %), an offset and a Stribeck deficit followed with what was
left, and the backlash scan, run last from a model whose viscous friction had bent to the
gap (92 against 340 N s/m), found too little: the final error stayed at 32 % where the true
model gives 1.2 % (tuning seed backlash#1000011). Now a round whose best cheap trial removes
less than a fifth of the error scans the structures too, and the better goes first (each
stage keeps its two tries). Here a generated backlash plant of the tests block.
"""

from __future__ import annotations

import math

import pytest

from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u
from twin import diagnose as D


@pytest.fixture(scope="module")
def case_runs():  # type: ignore[no-untyped-def]
    case = draw("backlash", SEED_BLOCKS["tests"] + 12)
    est, val = record(case)
    return case, est, val


def test_the_backlash_is_found_beside_a_weak_cheap_step(case_runs) -> None:  # type: ignore[no-untyped-def]
    case, est, val = case_runs
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "backlash" in ident.final.effects
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 2.0 * oracle_u(case, est, val)


def test_without_it_the_cheap_steps_go_first(case_runs, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    case, est, val = case_runs
    monkeypatch.setattr(D, "STRUCTURAL_ALONGSIDE", -math.inf)  # the rule before: never
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "backlash" not in ident.final.effects
