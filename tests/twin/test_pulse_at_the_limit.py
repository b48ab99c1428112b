"""A pulse injected at the drive while the voltage is at its limit is not seen there, not absent.

Tests seed external_force#3000066 (one of the block's seeds 50-69, opened for development in the
eleventh session; 44 kg, chirps on both runs, a -37 N drive-side train of 0.61 s pulses every
1.366 s): during the first pulse the controller asks for up to 20 V, the drive gives 10, and the
controller residual (the recorded voltage minus the clipped law) is zero for 43 ms whatever is
injected. The pulse showed as two bursts, the train as five at no common period, and
``external_force`` was never tried on the estimation run (validation u 8.3 % against the true
model's 0.20 %; the validation finding named the train there). :func:`twin.diagnose.detect_external`
now bridges a gap the residual is blind to, and takes the pulse's level from the samples it sees.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drives.plant.effects import ExternalForce
from tests.twin.generators.cases import SEED_BLOCKS, draw
from tests.twin.generators.truth import fitted_rigid_residuals, identified_against_oracle
from twin import diagnose as D

CLIPPED_PULSE = SEED_BLOCKS["tests"] + 66


def _raw_bursts(r: D.Residuals) -> list[tuple[int, int]]:
    """The controller residual's bursts of 10 samples or more, above 8 sigma of its noise."""
    sig = D._robust_sigma(np.diff(r.r_c)) / np.sqrt(2)
    xs = np.convolve(r.r_c, np.ones(5) / 5, mode="same")
    return [s for s in D._segments(np.abs(xs) > 8 * sig / np.sqrt(5)) if s[1] - s[0] >= 10]


def test_the_pulse_cut_by_the_limit_is_one_burst_of_a_regular_train() -> None:
    case = draw("external_force", CLIPPED_PULSE)
    truth = case.plant.effects["external_force"]
    model, r, est = fitted_rigid_residuals(case)
    # the premise: five raw bursts, the first two apart by a stretch at the voltage limit
    segs = _raw_bursts(r)
    assert len(segs) == 5
    gap = slice(segs[0][1], segs[1][0])
    assert np.all(np.abs(est.vir[gap]) > 9.9) and segs[1][0] - segs[0][1] > 20
    cand = D.detect_external(model, r, est)
    assert cand is not None and isinstance(cand.effect, ExternalForce)
    f = cand.effect
    assert f.at_drive == 1.0 and f.count == 0.0
    assert abs(f.onset_s - truth["onset_s"]) < 2e-3
    assert abs(f.period_s / truth["period_s"] - 1.0) < 0.005
    assert abs(f.width_s - truth["width_s"]) < 3e-3
    assert f.amplitude_n == pytest.approx(truth["amplitude_n"], rel=0.05)


@pytest.mark.parametrize(("generator", "amplitude_n", "period_s"),
                         [("euler", -30.0, 1.2), ("ivp", -45.0, 1.5)])
def test_the_bridge_holds_for_other_trains_and_integrators(generator: str, amplitude_n: float,
                                                            period_s: float) -> None:
    """The same machine with another train (level, period) and either generator: the first
    pulse still falls on the stretch at the limit, and the train is still found whole."""
    case = draw("external_force", CLIPPED_PULSE)
    effects = dict(case.plant.effects)
    effects["external_force"] = {**effects["external_force"], "amplitude_n": amplitude_n,
                                 "period_s": period_s}
    case = replace(case, generator=generator, plant=replace(case.plant, effects=effects))
    model, r, est = fitted_rigid_residuals(case)
    assert len(_raw_bursts(r)) == 5  # the premise: one pulse cut in two
    cand = D.detect_external(model, r, est)
    assert cand is not None and isinstance(cand.effect, ExternalForce)
    f = cand.effect
    assert abs(f.onset_s - effects["external_force"]["onset_s"]) < 3e-3
    assert abs(f.period_s / period_s - 1.0) < 0.005
    assert f.amplitude_n == pytest.approx(amplitude_n, rel=0.05)


def test_the_train_is_named_and_carries_over() -> None:
    ident, oracle = identified_against_oracle(draw("external_force", CLIPPED_PULSE))
    assert "external_force" in ident.final.names
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] < 1.5 * oracle
