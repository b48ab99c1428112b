"""A backlash's impacts: the replay fit follows the narrow valley they make.

Issue 14 asks for "backlash ... whose fits are far off" to be named with the validation ``u``
within 2x of the oracle's. On 60 more tuning-range seeds (1000020-1000079) the twin named every
backlash but missed that ratio in 16 of them, most with the fit stalled far above the true
model's estimation error (4.8 % against 0.66 %). The impact's voltage spike moves with the
instant of contact, which moves with the load mass fraction, the masses and the friction, so
the error is a narrow V about the right values; the secant Jacobian of the gradient fit steps
across its corner. :func:`twin.fit.impact_fit` (a coordinate search, a short gradient fit and a
simplex) follows it down; the final polish runs it when the model has a backlash.

The cases are the tests block's backlash machines (the generators integrate the plant
independently of the twin's replay), started off the truth as the selection left some of them.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from drives.plant.effects import Backlash
from tests.twin.generators.cases import SEED_BLOCKS, draw, record
from tests.twin.generators.truth import oracle_u, true_model
from twin import diagnose as D
from twin.datasets import Experiment
from twin.fit import Model, errors, impact_fit, sim_fit


def _case(k: int) -> tuple[Model, Experiment, Experiment, float]:
    case = draw("backlash", SEED_BLOCKS["tests"] + k)
    est, val = record(case)
    est, _ = D.calibrate_known(est, case.loop.umax_v)
    w = D.dwell_weights(est)
    if w is not None:
        est = replace(est, weight=w)
    return true_model(case), est, val, oracle_u(case, est, val)


@pytest.mark.parametrize("k", [0, 1])
def test_the_polish_follows_the_impact_valley_the_gradient_fit_stalls_in(k: int) -> None:
    truth, est, val, oracle = _case(k)
    start = truth.copy()
    start.effects["backlash"].load_mass_fraction += 0.012  # type: ignore[attr-defined]
    start.effects["coulomb_friction"].fc_n *= 1.06  # type: ignore[attr-defined]
    u_truth = errors(truth, est)["u"]
    # the premise: the gradient fit alone, as long as the polish's, stays above the truth
    stalled = sim_fit(start, est, None, max_nfev=2 * D.REFIT_NFEV)
    assert errors(stalled, est)["u"] > 1.3 * u_truth
    polished = D._polish(start, est, True)
    # within 10 % of the truth's error (1.05x on a fresh install, numpy 2.4.6 and scipy 1.17.1;
    # the stalled fit's 1.3x and more is what the polish is for)
    assert errors(polished, est)["u"] < 1.1 * u_truth
    # and it carries over: the validation run within the 2x of the oracle
    assert errors(polished, val)["u"] < 2.0 * oracle  # 1.26x on numpy 2.4.6, scipy 1.17.1
    assert errors(polished, val)["u"] < 0.75 * errors(stalled, val)["u"]


def test_the_search_never_returns_a_model_worse_than_its_start() -> None:
    truth, est, _val, _oracle = _case(3)
    found = impact_fit(truth, est)
    assert errors(found, est)["u"] <= errors(truth, est)["u"]
    # every free parameter stays within its bounds (the simplex clips)
    b = found.effects["backlash"]
    assert 0.05 <= b.load_mass_fraction <= 0.95  # type: ignore[attr-defined]
    assert b.gap_m > 0.0  # type: ignore[attr-defined]


def test_a_fit_in_the_wrong_impact_valley_is_restarted() -> None:
    """Tuning seed backlash#1000015 (52 kg, a gap of a few um, contact at 89 Hz), the machine
    the miss was found on: the selection left its backlash at a load mass fraction of 0.24 and
    71 Hz (truth 0.47), where the impact search stays (u 3.7 % against the true model's 0.52 %).
    The polish restarts the fraction and the contact frequency on a grid
    (:func:`twin.diagnose._backlash_restarts`) and reaches the truth's valley."""
    case = draw("backlash", SEED_BLOCKS["tuning"] + 15)
    est, val = record(case)
    truth = true_model(case)
    b = truth.effects["backlash"]
    assert isinstance(b, Backlash)
    stuck = truth.copy()
    stuck.effects["backlash"] = replace(b, load_mass_fraction=0.24, contact_frequency_hz=71.0)
    u_truth = errors(truth, est)["u"]
    alone = impact_fit(sim_fit(stuck, est, None, max_nfev=20), est)
    assert errors(alone, est)["u"] > 3.0 * u_truth  # the premise: the valley holds the search
    out = D._polish(stuck, est, True)
    assert errors(out, est)["u"] < 1.05 * u_truth
    eff = out.effects["backlash"]
    assert isinstance(eff, Backlash)
    assert eff.load_mass_fraction == pytest.approx(b.load_mass_fraction, abs=0.03)
    assert eff.contact_frequency_hz == pytest.approx(b.contact_frequency_hz, rel=0.1)
    assert errors(out, val)["u"] < 1.2 * oracle_u(case, est, val)
