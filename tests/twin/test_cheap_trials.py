"""The cheap hypotheses get TRIAL_TOP_CHEAP (5) trial fits per step, the two-mass scans 3.

The R2 a linear effect's column reaches on the inverse-dynamic residual ranks its trial's gain
only loosely: on tests-block seed asymmetric_friction#3000026 (one of the seeds outside the 20
the benchmark reports; 20.7 kg, a direction-dependent viscous friction of 13.9 N s/m) the
asymmetry came fourth by R2 (0.0034) after Coulomb friction and the offset, behind cogging,
Stribeck friction and a spring, and with three trials it was never fitted, though its trial
takes three quarters of the estimation u error (0.86 -> 0.21 %).
"""

from __future__ import annotations

import pytest

from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from twin import diagnose as D
from twin.fit import errors

FOURTH_BY_R2 = SEED_BLOCKS["tests"] + 26


def test_a_weak_column_with_a_strong_trial_is_fitted(monkeypatch: pytest.MonkeyPatch) -> None:
    case = draw("asymmetric_friction", FOURTH_BY_R2)
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "asymmetric_friction" in ident.final.names
    without = ident.final.without("asymmetric_friction")
    assert ident.final_relerr["u"] < 0.5 * errors(without, est)["u"]
    # the premise: three trials per step leave it unfitted
    monkeypatch.setattr(D, "TRIAL_TOP_CHEAP", 3)
    three = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "asymmetric_friction" not in three.final.names
    assert three.final_relerr["u"] > 2.0 * ident.final_relerr["u"]
