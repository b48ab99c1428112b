"""A Stribeck candidate is judged by its trial fit, not turned away by the R2 of its column.

The inverse-dynamic residual a Stribeck excess leaves is small beside what a Coulomb level fitted
without it absorbs, and of either sign (:func:`twin.diagnose.detect_stribeck`): on tuning seed
stribeck_friction#1000006 (23 kg, PRBS estimation run, an excess of 1.8 N below 18 mm/s) the
column's best partial R2 was 0.0086, as a deficit, under the gate of 0.01 it had; its trial,
which also starts from the inverse dynamics and from zero, found the excess (1.68 N at 18 mm/s)
and lowered the estimation u error by 16 %, the validation error from 1.46x to 0.97x the
oracle's. On 40 null cases of the tuning block, the candidate the gate now lets through was
refused by the acceptance (5 % of the estimation error) or as implausible in every case.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from drives.plant.effects import StribeckFriction
from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u
from twin import diagnose as D

WEAK_COLUMN = SEED_BLOCKS["tuning"] + 6


@pytest.mark.parametrize("vs_m_s", [None, 0.012])
def test_a_weak_stribeck_column_still_gets_its_trial(vs_m_s: float | None,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    case = draw("stribeck_friction", WEAK_COLUMN)
    if vs_m_s is not None:  # another Stribeck speed than the seed's own
        eff = dict(case.plant.effects)
        eff["stribeck_friction"] = {**eff["stribeck_friction"], "vs_m_s": vs_m_s}
        case = replace(case, plant=replace(case.plant, effects=eff))
    est, val = record(case)
    oracle = oracle_u(case, est, val)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "stribeck_friction" in ident.final.names
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 1.5 * oracle
    s = ident.final.effects["stribeck_friction"]
    assert isinstance(s, StribeckFriction)
    true = case.plant.effects["stribeck_friction"]
    assert s.dfs_n == pytest.approx(true["dfs_n"], rel=0.4)
    assert s.vs_m_s == pytest.approx(true["vs_m_s"], rel=0.4)
    # the premise: behind the old gate the excess is not named
    monkeypatch.setitem(D.GATES, "stribeck_friction", 0.01)
    gated = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "stribeck_friction" not in gated.final.names
