"""A prerequisite looked for and not seen unlocks the effect that waits for it.

The more specific hypotheses wait for the simpler ones they extend (``PREREQUISITES``): an
asymmetric friction for the force offset, since a direction-dependent friction residual has a
mean. When the offset is looked for and shows nothing (its detector proposes no candidate, the
effect is "silent"), it is no more settled than before, and the asymmetry was never asked: a
tuning-seed machine (185 kg, chirps) whose asymmetric Coulomb term cancels most of its offset
while moving ended with Coulomb friction alone, validation u 3.3x the oracle's. A silent
prerequisite now counts as settled (:func:`twin.diagnose.askable`), as a rejected one does.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from drives.plant.effects import AsymmetricFriction
from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u
from twin import diagnose as D
from twin.fit import Model

HEAVY_CHIRPS = SEED_BLOCKS["tuning"] + 24  # the machine the miss was found on


def test_a_silent_prerequisite_unlocks_what_waits_for_it() -> None:
    model = Model(10.0, {})
    settled = {"coulomb_friction"}
    assert "asymmetric_friction" not in D.askable(model, settled)
    assert "asymmetric_friction" in D.askable(model, settled, silent={"force_offset"})
    assert "asymmetric_friction" in D.askable(model, settled | {"force_offset"})
    # not on the inverse dynamics of a limit-cycling record, and not Stribeck for Coulomb
    assert "asymmetric_friction" not in D.askable(model, settled, silent={"force_offset"},
                                                  silence_settles=False)
    assert "stribeck_friction" not in D.askable(model, set(), silent={"coulomb_friction"})


@pytest.mark.parametrize(("dfc_per_offset", "dfv_n_s_m"), [(-0.8, -60.0), (-1.0, -100.0)])
def test_an_asymmetry_that_hides_the_offset_is_named(dfc_per_offset: float,
                                                     dfv_n_s_m: float) -> None:
    # other sizes than the tuning seed's own (-0.74 of the offset, -78.5 N s/m)
    case = draw("asymmetric_friction", HEAVY_CHIRPS)
    eff = dict(case.plant.effects)
    eff["asymmetric_friction"] = {"dfc_n": dfc_per_offset * eff["force_offset"]["offset_n"],
                                  "dfv_n_s_m": dfv_n_s_m}
    case = replace(case, plant=replace(case.plant, effects=eff))
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    a = ident.final.effects.get("asymmetric_friction")
    assert isinstance(a, AsymmetricFriction)
    assert abs(a.dfv_n_s_m - dfv_n_s_m) < 0.1 * abs(dfv_n_s_m)
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 1.2 * oracle_u(case, est, val)
