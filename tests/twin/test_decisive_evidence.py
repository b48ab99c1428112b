"""The backward check: an effect the estimation run shows decisively is not taken out by the
validation run alone (``twin.diagnose.DECISIVE_GAIN``); a weaker one still is.

The validation veto of :func:`twin.diagnose.backward_check` guards against an effect that fits
the estimation run's noise or stands in for something else; it was applied whatever the
estimation run said. On the project's tuning seeds it took out effects that explained 58-66 %
of the estimation error the others leave (cogging#1000003: removed for a validation u of 26.7
against 25.9 %, where the true model itself replays that run at 21.2 %), while every false
cause it caught explained 43 % or less. Here the estimation run of a generated machine has
cogging and its validation run comes from the same machine with the cogging gone, so the
validation run speaks against the effect as strongly as it can.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import true_model
from twin import diagnose as D
from twin.fit import errors, sim_fit


@pytest.fixture(scope="module")
def runs():  # type: ignore[no-untyped-def]
    case = draw("cogging", SEED_BLOCKS["tests"] + 2)
    est, _ = record(case)
    without = {k: v for k, v in case.plant.effects.items() if k != "cogging"}
    _, val = record(replace(case, plant=replace(case.plant, effects=without)))
    model = sim_fit(true_model(case), est, None, max_nfev=8)
    return model, est, val


def test_the_runs_disagree(runs) -> None:  # type: ignore[no-untyped-def]
    model, est, val = runs
    reduced = sim_fit(model.without("cogging"), est, None, max_nfev=6)
    assert 1.0 - errors(model, est)["u"] / errors(reduced, est)["u"] > D.DECISIVE_GAIN
    assert errors(model, val)["u"] > 2.0 * errors(reduced, val)["u"]


def test_decisive_estimation_evidence_stays(runs) -> None:  # type: ignore[no-untyped-def]
    model, est, val = runs
    kept, removed = D.backward_check(model, est, val, [])
    assert "cogging" in kept.effects, removed


def test_below_decisive_the_validation_run_still_vetoes(runs, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    model, est, val = runs
    monkeypatch.setattr(D, "DECISIVE_GAIN", 1.0)
    kept, removed = D.backward_check(model, est, val, [])
    assert "cogging" not in kept.effects
    assert any(name == "cogging" and "validation" in why for name, why in removed)
