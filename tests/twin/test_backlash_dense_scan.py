"""A wide backlash gap is found by the dense scan where the coarse one steps over it.

Issue 14 lists "backlash ... whose fits are far off" among the hard cases. On benchmark seed
backlash#2000023 (one of the block's seeds 20-39, which the benchmark does not report and which
were opened for development in the tenth session; 25 kg, a 296 um gap, 45 % of the mass on the
load) the twin named nothing: the replay error of the rigid model with a gap is a needle about
the true gap and mass split (u 3.5 % there, 10-14 % at +-5 % of the gap, 30 % or worse at +-0.05
of the split, no better than no gap anywhere else), so the coarse scan's best point (50 um, 2 %
gain) started a trial that ended at 27 % of the rigid model's 33 %, short of the two-mass
structure's gain. :func:`twin.diagnose.detect_backlash` scans densely (``BACKLASH_DENSE_*``) when
the coarse scan gains little, on the rigid model with its dry friction and offset.
"""

from __future__ import annotations

import math

import pytest

from drives.plant.effects import Backlash
from tests.twin.generators.cases import SEED_BLOCKS, Case, draw, record
from tests.twin.generators.truth import rigid_start, true_model
from twin import diagnose as D
from twin.datasets import Experiment
from twin.fit import Model, errors

WIDE_GAP = SEED_BLOCKS["benchmark"] + 23


def _rigid_and_record() -> tuple[Case, Model, Experiment, Experiment]:
    case = draw("backlash", WIDE_GAP)
    return (case, *rigid_start(case))


def test_the_dense_scan_finds_the_needle_the_coarse_one_misses(
        monkeypatch: pytest.MonkeyPatch) -> None:
    case, rigid, est, _val = _rigid_and_record()
    truth = case.plant.effects["backlash"]
    r = D.residuals(rigid, est, True)
    found = D.detect_backlash(rigid, r, est)
    assert found is not None and isinstance(found.effect, Backlash)
    assert abs(math.log(found.effect.gap_m / truth["gap_m"])) < 0.1
    assert abs(found.effect.load_mass_fraction - truth["load_mass_fraction"]) < 0.03
    assert found.strength > 0.5
    # the premise: the coarse scan alone starts far from the gap and gains next to nothing
    monkeypatch.setattr(D, "BACKLASH_DENSE_BELOW", -math.inf)
    coarse = D.detect_backlash(rigid, r, est)
    assert coarse is not None and isinstance(coarse.effect, Backlash)
    assert coarse.effect.gap_m < 0.5 * truth["gap_m"]
    assert coarse.strength < 0.1


def test_the_wide_gap_is_named_and_fitted() -> None:
    case, _rigid, est, val = _rigid_and_record()
    raw_est, raw_val = record(case)
    ident = D.identify(raw_est, raw_val, umax_v=case.loop.umax_v)
    assert "backlash" in ident.final.names
    b = ident.final.effects["backlash"]
    assert isinstance(b, Backlash)
    assert abs(b.gap_m / case.plant.effects["backlash"]["gap_m"] - 1.0) < 0.05
    # the estimation run replayed about as well as the true model does (whose contact damping
    # the vocabulary fixes at 0.5: the generator's is 0.34)
    assert ident.final_relerr["u"] < 1.2 * errors(true_model(case), est)["u"]
    assert ident.final_relerr["u"] < 0.1 * ident.baseline_relerr["u"]
