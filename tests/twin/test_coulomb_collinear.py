"""Coulomb friction on a run that moves at about one speed each way (PRBS): the inverse
dynamics cannot see it, so its IDIM-LS gate is waived and the replay judges
(``twin.diagnose.COULOMB_COLLINEAR``).

On such a run ``sign(dq)`` is ``dq`` over a constant almost everywhere: the model's columns hold
95-97 % of it, a viscous term takes the Coulomb level's place in the inverse dynamics, and the
partial R2 the gate asks of it is near zero whatever the level. On a tuning-range seed
(time_delay#1000035, a 6.3 N level beside a 1.2-sample drive delay) IDIM-LS put it at -0.3 N,
it was never tried, and the final fit stayed at 5.1 % on the estimation run against the true
model's 0.57 % (validation 74 % against 0.28 %). The replay sees the starts from rest. Here a
tests-block plant with a 1.2-sample delay and PRBS as its estimation reference (the generators
integrate it independently of the twin).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.twin.generators.cases import SEED_BLOCKS, Case, draw, record
from twin import diagnose as D
from twin.datasets import Experiment


@pytest.fixture(scope="module")
def runs() -> tuple[Case, Experiment, Experiment]:
    case = draw("time_delay", SEED_BLOCKS["tests"] + 20)
    effects = dict(case.plant.effects)
    effects["time_delay"] = {"delay_samples": 1.2}
    case = replace(case, references=("prbs", "sines"), generator="euler",
                   plant=replace(case.plant, effects=effects))
    est, val = record(case)
    return case, est, val


def test_the_replay_judges_the_coulomb_level_the_inverse_dynamics_cannot_see(runs) -> None:  # type: ignore[no-untyped-def]
    case, est, val = runs
    lines: list[str] = []
    ident = D.identify(est, val, umax_v=case.loop.umax_v, log=lines.append)
    assert any("so the replay judges" in s for s in lines)  # the premise: the gate was waived
    fc = ident.final.effects["coulomb_friction"]
    assert fc.fc_n == pytest.approx(case.plant.effects["coulomb_friction"]["fc_n"], rel=0.1)  # type: ignore[attr-defined]


def test_with_the_gate_kept_the_level_is_missed(runs, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    case, est, val = runs
    with_rule = D.identify(est, val, umax_v=case.loop.umax_v)
    monkeypatch.setattr(D, "COULOMB_COLLINEAR", 0.0)  # the gate as before: always asked
    without = D.identify(est, val, umax_v=case.loop.umax_v)
    assert "coulomb_friction" not in without.final.effects
    assert with_rule.final_validation_relerr is not None
    assert without.final_validation_relerr is not None
    assert with_rule.final_validation_relerr["u"] < 0.6 * without.final_validation_relerr["u"]


def test_a_run_a_little_less_collinear_is_judged_by_the_replay_too() -> None:
    """Tests seed external_force#3000060 (of the block's seeds 50-69, opened for development in
    the eleventh session; 22 kg, PRBS estimation run, a -84 N load-side train, a 4.9 N Coulomb
    level): once the train is in, the model's columns leave 5.4 % of sign(dq) unexplained, just
    above the old 5 %, and IDIM-LS reads the level as -0.09 N. With the gate kept it was never
    tried (validation u 9.1 % against the true model's 0.53 %); the replay finds it."""
    from drives.plant.effects import ExternalForce
    from tests.twin.generators.truth import oracle_u, rigid_start
    from twin.fit import sim_fit

    case = draw("external_force", SEED_BLOCKS["tests"] + 60)
    rigid, est, val = rigid_start(case)
    model = rigid.copy()
    del model.effects["coulomb_friction"]
    model = model.with_effect(ExternalForce(**case.plant.effects["external_force"]))
    model = sim_fit(model, est, None, max_nfev=20)
    r = D.residuals(model, est, True)
    fit = D._PartialFit(model, r)
    col = np.sign(r.d.dq)
    assert 0.05 < fit.unexplained(col) < D.COULOMB_COLLINEAR  # the premise
    assert fit.r2(col)[0] < D.GATES["coulomb_friction"]
    cand = D.detect_coulomb(model, r, est)
    assert cand is not None and "so the replay judges" in cand.evidence
    est_raw, val_raw = record(case)
    ident = D.identify(est_raw, val_raw, umax_v=case.loop.umax_v)
    fc = ident.final.effects["coulomb_friction"]
    assert fc.fc_n == pytest.approx(case.plant.effects["coulomb_friction"]["fc_n"], rel=0.15)  # type: ignore[attr-defined]
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 1.5 * oracle_u(case, est_raw, val_raw)


@pytest.mark.parametrize(("generator", "fc_n"), [("euler", 3.0), ("ivp", 7.0)])
def test_the_level_is_found_at_other_sizes_and_on_either_integrator(generator: str,
                                                                    fc_n: float) -> None:
    """The same machine as above with another Coulomb level, on either generator: found within
    10 % and carried over (3.0 N -> 3.27, 7.0 N -> 7.02 N; validation 1.34x and 1.16x the
    oracle)."""
    from tests.twin.generators.truth import oracle_u

    case = draw("external_force", SEED_BLOCKS["tests"] + 60)
    effects = {**case.plant.effects, "coulomb_friction": {"fc_n": fc_n}}
    case = replace(case, generator=generator, plant=replace(case.plant, effects=effects))
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    fc = ident.final.effects["coulomb_friction"]
    assert fc.fc_n == pytest.approx(fc_n, rel=0.1)  # type: ignore[attr-defined]
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 1.5 * oracle_u(case, est, val)
