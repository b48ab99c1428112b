"""The backward check asks whether the others, as they were found, explain what an effect did.

Taking an effect out, the check refits the rest (:func:`twin.diagnose.backward_check`). Free,
that refit let a cogging's period stretch until the sine stood in for the constant force taken
out: on tuning seed cogging#1000035 (179 kg, chirps over 10.9 mm of travel, a 29 mm cogging
period) the fit found 30 mm, and 52 mm once the offset was out, which the estimation run could
not tell from the offset (u 0.705 against 0.677 %). The offset went, and the validation run,
trapezoids over a longer travel, came out at 13x the oracle's error. The refit now holds the
period (``HELD_IN_BACKWARD``). The same machine with a 36 mm period (3.3 travels): the free
refit took the offset out at 19x the oracle's validation error; held, 2.2x (10.9 mm of travel
pin a sine three times as long only loosely). At 20 and 24 mm the refit finds no such way.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from drives.plant.effects import Cogging
from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u
from twin import diagnose as D

SHORT_TRAVEL = SEED_BLOCKS["tuning"] + 35  # the machine the miss was found on


@pytest.mark.parametrize(("period_m", "amplitude_n"), [(None, None), (0.036, 7.0)])
def test_a_long_cogging_period_does_not_take_the_offsets_place(
        period_m: float | None, amplitude_n: float | None,
        monkeypatch: pytest.MonkeyPatch) -> None:
    case = draw("cogging", SHORT_TRAVEL)
    if period_m is not None:  # other periods and sizes than the seed's own
        eff = dict(case.plant.effects)
        eff["cogging"] = {**eff["cogging"], "period_m": period_m, "amplitude_n": amplitude_n}
        case = replace(case, plant=replace(case.plant, effects=eff))
    est, val = record(case)
    oracle = oracle_u(case, est, val)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert {"cogging", "force_offset"} <= set(ident.final.names)
    c = ident.final.effects["cogging"]
    assert isinstance(c, Cogging)
    assert c.period_m == pytest.approx(case.plant.effects["cogging"]["period_m"], rel=0.1)
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 2.5 * oracle
    # the premise: with the period free in the refit, the offset is taken out and the
    # validation error is far above the oracle's (once the validation run, which keeps an
    # effect whose removal would double its error, VAL_KEEPS, is not asked either: it keeps
    # this offset on its own)
    monkeypatch.setattr(D, "HELD_IN_BACKWARD", set())
    monkeypatch.setattr(D, "VAL_KEEPS", float("inf"))
    free = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "force_offset" not in free.final.names
    assert free.final_validation_relerr is not None
    assert free.final_validation_relerr["u"] > 5.0 * oracle
