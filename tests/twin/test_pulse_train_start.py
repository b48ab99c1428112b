"""A burst at the record's start does not break a pulse train's timing.

Benchmark seed external_force#2000030 (one of the block's seeds 20-39, opened for development in
the tenth session; 172 kg, a 38 N load-side train of 0.34 s pulses every 1.497 s from 0.565 s):
the inverse-dynamic residual holds the three pulses and, before them, 50 ms of the filters' start
transient at the same level. Four bursts at no common period are no train of the vocabulary, so
``external_force`` was never tried (validation u 28 % against the true model's 1.17 %). A burst
in the first samples has no onset of its own (:func:`twin.diagnose.detect_external`): the train
is timed on the others, and taken back over the start where one of its pulses would be under
way there.
"""

from __future__ import annotations

import numpy as np
import pytest

from drives.plant.effects import ExternalForce
from tests.twin.generators.cases import SEED_BLOCKS, draw
from tests.twin.generators.truth import fitted_rigid_residuals, identified_against_oracle
from tests.twin.test_pulse_trains import detect_on_baseline, with_train
from twin import diagnose as D

STARTS_WITH_A_TRANSIENT = SEED_BLOCKS["benchmark"] + 30


def test_the_train_is_timed_on_its_pulses_not_on_the_start_transient() -> None:
    case = draw("external_force", STARTS_WITH_A_TRANSIENT)
    truth = case.plant.effects["external_force"]
    model, r, est = fitted_rigid_residuals(case)
    # the premise: the load-side residual's two levels start with a burst at sample 0
    xs = D._load_force_residual(model, r, est)
    mask = D._two_levels(np.convolve(xs, np.ones(25) / 25, mode="same"), r.moving)
    segs = [s for s in D._segments(mask) if s[1] - s[0] >= 25]
    assert segs[0][0] <= D._EDGE and len(segs) == 4
    cand = D.detect_external(model, r, est)
    assert cand is not None and isinstance(cand.effect, ExternalForce)
    f = cand.effect
    assert abs(f.onset_s - truth["onset_s"]) < 2e-3
    assert abs(f.period_s / truth["period_s"] - 1.0) < 0.005
    assert abs(f.width_s - truth["width_s"]) < 3e-3
    assert f.count == 0.0 and f.at_drive == 0.0


def test_the_train_is_named_and_carries_over() -> None:
    ident, oracle = identified_against_oracle(draw("external_force", STARTS_WITH_A_TRANSIENT))
    assert "external_force" in ident.final.names
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 1.2 * oracle


@pytest.mark.parametrize("k", [1, 2, 3])
def test_a_pulse_under_way_at_the_start_stays_in_the_train(k: int) -> None:
    """The same trains as tests/twin/test_pulse_trains.py (0.34 s pulses every 0.85 s), begun
    0.15 s before the record: its first burst, cut by the start, is left out of the timing,
    and the train taken back over it, so the replayed train has that pulse too."""
    case = with_train(draw("external_force", SEED_BLOCKS["tests"] + 40 + k), 6.0, 0.4, 0.85,
                      -0.15)
    cand, _ = detect_on_baseline(case)
    assert cand is not None and isinstance(cand.effect, ExternalForce)
    assert abs(cand.effect.onset_s + 0.15) < 2e-3
    assert abs(cand.effect.period_s - 0.85) < 1e-3
    assert abs(cand.effect.width_s - 0.34) < 2e-3
