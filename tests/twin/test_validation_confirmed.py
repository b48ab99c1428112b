"""An effect the estimation run cannot judge and the validation run can.

On tuning seed stribeck_friction#1000008 (26.6 kg, a noisy voltage record: 18 mV, floor 1.9 %)
the estimation run is a PRBS that passes the low speeds too fast for the Stribeck excess
(1.26 N below 17 mm/s) to matter: with Coulomb friction and the offset the loop stopped at
u 1.95 %, at its floor, and the excess fitted on that run lowers its error by 0.8 %. The
validation run, multisines, dwells at those speeds: without the excess its u error was 9.2 %
against the oracle's 1.37 %. With twice the excess the estimation run takes it, and the
backward check then took out the Coulomb friction, which the excess stood in for on that run
(3.2 % of its error) and not on the validation run (4.2x the oracle's error without it). :func:`twin.diagnose.validation_confirmed` fits the linear
effects' candidates on the estimation run as any trial is fitted and takes the one that halves
the validation error (``VAL_CONFIRM_GAIN``) without raising the estimation error; the
backward check then judges it, and what it cannot be told from on the estimation run, by the
validation run.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from tests.twin.generators.cases import SEED_BLOCKS, Case, draw, record
from tests.twin.generators.truth import oracle_u
from twin import diagnose as D

SLOW_VALIDATION = SEED_BLOCKS["tuning"] + 8  # the seed the miss was found on


def _case(dfs_n: float | None) -> Case:
    case = draw("stribeck_friction", SLOW_VALIDATION)
    if dfs_n is not None:  # another size of the excess than the seed's own
        eff = dict(case.plant.effects)
        eff["stribeck_friction"] = {**eff["stribeck_friction"], "dfs_n": dfs_n}
        case = replace(case, plant=replace(case.plant, effects=eff))
    return case


@pytest.mark.parametrize(("dfs_n", "on_validation"), [(None, True), (0.8, True), (2.0, False)])
def test_the_validation_run_judges_what_the_estimation_run_cannot(
        dfs_n: float | None, on_validation: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    case = _case(dfs_n)
    est, val = record(case)
    oracle = oracle_u(case, est, val)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert {"stribeck_friction", "coulomb_friction", "force_offset"} <= set(ident.final.names)
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 2.0 * oracle
    step = next(s for s in ident.steps if s.effect == "stribeck_friction")
    # the seed's excess and a smaller one are taken on the validation run's word (the
    # estimation run alone would not have taken them); twice the seed's, the estimation run
    # takes it, and the validation run keeps the Coulomb friction it stands in for there
    taken_by_estimation = step.relerr_after["u"] <= (1.0 - D.ACCEPT_REL_GAIN) * step.relerr_before["u"]
    assert taken_by_estimation is not on_validation
    if on_validation:
        assert step.validation_relerr_before is not None
        assert step.validation_relerr_after is not None
        assert step.validation_relerr_after["u"] <= 0.5 * step.validation_relerr_before["u"]
    # the premise: without the validation run's word, the excess or the Coulomb friction
    # beside it is missing and the validation error is several times the oracle's
    monkeypatch.setattr(D, "VAL_CONFIRM_GAIN", float("inf"))
    blind = D.identify(est, val, umax_v=case.loop.umax_v)
    assert not {"stribeck_friction", "coulomb_friction"} <= set(blind.final.names)
    assert blind.final_validation_relerr is not None
    assert blind.final_validation_relerr["u"] > 3.0 * oracle


def test_a_validation_run_at_its_floor_confirms_nothing() -> None:
    # the same machine without the excess: the validation run is explained down to its noise,
    # and no candidate is asked for its word
    case = _case(0.0)
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "stribeck_friction" not in ident.final.names
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < D.VAL_GAP * D.noise_floor_u(val,
                                                                              case.loop.umax_v)
    confirmed = D.validation_confirmed(ident.final, est, val, ident.final_relerr,
                                       case.loop.umax_v)
    assert confirmed is None
