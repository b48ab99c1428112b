"""The Stribeck candidate also starts at the slower speeds the inverse dynamics rank low.

Benchmark seed stribeck_friction#2000038 (one of the block's seeds 20-39, opened for development
in the tenth session; 25 kg, an excess of 3.9 N at 2.0 mm/s over 4.4 N of Coulomb friction, a
PRBS estimation run reaching 0.14 m/s): the partial R2 of the Stribeck column on the inverse
dynamics grows with the Stribeck speed up to 61 mm/s, where it asks for 26 N, a bend of the
viscous line whose trial gains nothing; at 3.5 mm/s the column asks for 4.3 N with an R2 of
0.007. :func:`twin.diagnose._slower_excesses` gives the trial the best excess of each slower band
of the scan as further starts.
"""

from __future__ import annotations

import pytest

from drives.plant.effects import StribeckFriction
from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u
from twin import diagnose as D

SLOW_EXCESS = SEED_BLOCKS["benchmark"] + 38


def test_slower_bands_give_starts_below_the_best_point() -> None:
    # 30 scan points (R2, excess N, speed m/s), R2 growing with the speed: three bands of ten
    scan = [(0.01 * k, 1.0 + k, 0.001 * (k + 1)) for k in range(30)]
    starts = D._slower_excesses(scan, vs=0.0305)
    # below a third of the best point's speed only the first band has points; its best by R2
    assert len(starts) == 1
    s = starts[0]
    assert isinstance(s, StribeckFriction)
    assert s.vs_m_s == pytest.approx(0.010) and s.dfs_n == pytest.approx(10.0)
    # with the best point slower, no band lies below it
    assert D._slower_excesses(scan, vs=0.002) == []
    # a deficit is no start of an excess
    assert D._slower_excesses([(0.5, -3.0, 0.001)] * 3, vs=0.03) == []


def test_the_slow_excess_is_named_and_carries_over() -> None:
    case = draw("stribeck_friction", SLOW_EXCESS)
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "stribeck_friction" in ident.final.names
    s = ident.final.effects["stribeck_friction"]
    assert isinstance(s, StribeckFriction)
    truth = case.plant.effects["stribeck_friction"]
    assert s.vs_m_s < 3 * truth["vs_m_s"]
    assert abs(s.dfs_n / truth["dfs_n"] - 1.0) < 0.3
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 2.0 * oracle_u(case, est, val)
