"""The values of a limit-cycling record's model, refitted on its replay.

A loop that limit-cycles against the voltage limit is identified on the inverse dynamics
(``Identification.criterion == "inverse_dynamics"``, :func:`twin.diagnose.replay_lost`): the
replay judges no step there. Its values, though, came from IDIM-LS alone, whose viscous
coefficient is off by tens of per cent under the limit cycle, and a replay of a limit cycle
follows the record only close to the true values. Of the limit-cycling delays of tests-block
seeds 20-79 (18 cases), 7 replayed the validation run at more than 2x the true model's error
with the IDIM values; after :func:`twin.diagnose.lost_replay_polish`, 3 (6 and 2 before the
replay held a fractional delay's force as a shifted hold: the truth's own replays moved, and
seed 64, here before, no longer made the premise). The two machines below are two of those
seven, each with its own delay, mass and references.
"""

from __future__ import annotations

import pytest

from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u, true_model
from twin import diagnose as D
from twin.fit import Model, errors

#: limit-cycling time-delay machines of the tests block, outside the 20 per effect the
#: generalisation benchmark reports
SEEDS = [SEED_BLOCKS["tests"] + 48, SEED_BLOCKS["tests"] + 42]


@pytest.mark.parametrize("seed", SEEDS)
def test_the_replay_polishes_a_limit_cycling_delay(seed: int,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    case = draw("time_delay", seed)
    assert case.notes.get("limit_cycle_intended") == 1.0
    est, val = record(case)
    oracle = oracle_u(case, est, val)
    with monkeypatch.context() as m:
        m.setattr(D, "lost_replay_polish", lambda model, exp, use_known=True: model)
        idim = D.identify(est, val, umax_v=case.loop.umax_v)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert ident.criterion == idim.criterion == "inverse_dynamics"  # the replay judged no step
    assert idim.final_validation_relerr is not None and ident.final_validation_relerr is not None
    # the premise: the IDIM values alone replay the validation run far worse than the truth
    assert idim.final_validation_relerr["u"] > 2.0 * oracle
    # the structure stays as the inverse dynamics chose it; only the values move
    assert ident.final.names == idim.final.names
    assert "time_delay" in ident.final.names
    # the replay of the estimation run locks to the record (tens of % -> a few %)
    assert ident.final_relerr["u"] < 0.2 * idim.final_relerr["u"]
    assert ident.final_validation_relerr["u"] <= 2.0 * oracle
    truth = true_model(case).params()
    got = ident.final.params()
    assert got["time_delay.delay_samples"] == pytest.approx(truth["time_delay.delay_samples"],
                                                            rel=0.05)
    assert got["viscous_friction.fv_n_s_m"] == pytest.approx(truth["viscous_friction.fv_n_s_m"],
                                                             rel=0.25)


def test_the_polish_is_never_worse_than_its_start() -> None:
    """Started from the true values of a limit-cycling record, the polish returns a model no
    worse on the estimation replay, with the same structure."""
    case = draw("time_delay", SEEDS[0])
    est, _ = record(case)
    truth: Model = true_model(case)
    out = D.lost_replay_polish(truth, est)
    assert out.names == truth.names
    assert errors(out, est)["u"] <= errors(truth, est)["u"]
