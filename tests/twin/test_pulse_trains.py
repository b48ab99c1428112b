"""A pulse train on the load: found when it is long, when it drives the loop into the voltage
limit, when dry friction leaves bursts of its own beside it, and timed by the replay.

Issue 14 asks for pulse trains "whose timing must carry over to another recording". On 40 more
tuning-range seeds of the generators (1000020-1000059), the twin named 85 % of the external
forces; the misses were of four kinds, each checked here:

- a train of 40 % duty and 5x the dry friction biases the IDIM-LS fit of the other forces, and
  the base level of the force residual spreads so wide that the two levels look like one
  (:func:`twin.diagnose._load_force_residual` now fits the tentative split as a column too);
- a train that saturates the drive loses the replay, and the inverse-dynamics path did not look
  for it (:func:`twin.diagnose._identify_inverse`);
- bursts of dry friction at starts and reversals beside the train, or a pulse cut in two by a
  rest, and the train was not recognised, or began a period late
  (:func:`twin.diagnose._fragmented_train`);
- a pulse clipped by the voltage limit made a regular train irregular
  (:func:`twin.diagnose._regular_train`).

The generated cases are the tests block's, with the train set here (sizes and timings that no
tuning seed has); the generators integrate the plant independently of the twin's replay.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drives.plant.effects import ExternalForce
from tests.twin.generators.cases import SEED_BLOCKS, Case, draw, record
from tests.twin.generators.truth import oracle_u, true_model
from twin import diagnose as D
from twin.datasets import Experiment
from twin.fit import errors

TS = 1e-3


def with_train(case: Case, amp_per_fc: float, duty: float, period_s: float,
               onset_s: float) -> Case:
    """The case with a load-side train of ``amp_per_fc`` times its Coulomb level, on the Euler
    generator (LSODA fails on some of the sharper trains)."""
    eff = dict(case.plant.effects)
    fc = eff["coulomb_friction"]["fc_n"]
    eff["external_force"] = {"amplitude_n": -amp_per_fc * fc, "onset_s": onset_s,
                             "width_s": duty * period_s, "period_s": period_s, "count": 0.0,
                             "at_drive": 0.0}
    return replace(case, plant=replace(case.plant, effects=eff), generator="euler")


def detect_on_baseline(case: Case) -> tuple[D.Candidate | None, Experiment]:
    """The external-force detector on the estimation run's baseline, as the selection asks it."""
    est, _ = record(case)
    est, _ = D.calibrate_known(est, case.loop.umax_v)
    w = D.dwell_weights(est)
    if w is not None:
        est = replace(est, weight=w)
    model = D.baseline_model(est, case.loop.umax_v, True)
    return D.detect_external(model, D.residuals(model, est, True), est), est


@pytest.mark.parametrize("k", range(4))
def test_a_long_strong_train_is_found_with_its_timing(k: int) -> None:
    case = with_train(draw("external_force", SEED_BLOCKS["tests"] + 40 + k), 6.0, 0.4, 0.85, 0.42)
    cand, _ = detect_on_baseline(case)
    assert cand is not None
    e = cand.effect
    assert isinstance(e, ExternalForce)
    assert abs(e.onset_s - 0.42) < 2 * TS
    assert abs(e.width_s - 0.34) < 2 * TS
    assert abs(e.period_s - 0.85) < TS
    true_amp = case.plant.effects["external_force"]["amplitude_n"]
    assert abs(e.amplitude_n - true_amp) < 0.15 * abs(true_amp)


@pytest.mark.parametrize("k", range(4))
def test_no_train_is_proposed_where_there_is_none(k: int) -> None:
    # the tentative split of a one-level residual explains no more than the other columns did
    cand, _ = detect_on_baseline(draw("null", SEED_BLOCKS["tests"] + k))
    assert cand is None


def test_a_train_that_saturates_the_loop_is_named_on_the_inverse_dynamics() -> None:
    # trapezoids: the drive is at its voltage limit on a third of the estimation samples
    case = with_train(draw("external_force", SEED_BLOCKS["tests"] + 42), 6.0, 0.4, 0.85, 0.42)
    est, val = record(case)
    ident = D.identify(est, val, umax_v=case.loop.umax_v)
    assert ident.criterion == "inverse_dynamics"  # the replay was lost: the premise
    assert "external_force" in ident.final.effects
    assert ident.final_validation_relerr is not None
    assert ident.baseline_validation_relerr is not None
    # the train explains the record: from the baseline's tens of % to a few times the truth's
    assert ident.final_validation_relerr["u"] < 0.1 * ident.baseline_validation_relerr["u"]
    assert ident.final_validation_relerr["u"] < 5.0 * oracle_u(case, est, val)


def test_the_replay_retimes_a_train_placed_late() -> None:
    """Bursts seen through rests can place a train 5 ms late and cut its pulses short; the
    replay scans (:func:`twin.diagnose._refine_pulse_timing`) take it back to the sample."""
    case = with_train(draw("external_force", SEED_BLOCKS["tests"] + 41), 3.0, 0.3, 0.7, 0.5)
    est, _ = record(case)
    truth = true_model(case)
    off = truth.copy()
    e = off.effects["external_force"]
    assert isinstance(e, ExternalForce)
    e.onset_s += 0.005
    e.width_s -= 0.003
    e.period_s -= 0.0004
    back = D._refine_pulse_timing(off, est, True)
    b = back.effects["external_force"]
    assert isinstance(b, ExternalForce)
    assert abs(b.onset_s - 0.5) < TS
    assert abs(b.onset_s + b.width_s - 0.71) < TS
    assert abs(b.period_s - 0.7) < TS / 5
    assert errors(back, est)["u"] < 0.5 * errors(off, est)["u"]


def _bursts(pieces: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    onsets = np.array([a for a, _ in pieces])
    widths = np.array([w for _, w in pieces])
    return onsets, widths, np.ones(len(pieces), bool)


# a train of onset 0.3 s, period 0.7 s, width 0.2 s over 5 s, seen through rests: the second
# pulse begins late, the fifth is cut in two
TRAIN = [(0.3, 0.2), (1.05, 0.15), (1.7, 0.2), (2.4, 0.2), (3.1, 0.08), (3.22, 0.08), (3.8, 0.2),
         (4.5, 0.2)]


def test_a_train_seen_through_rests_is_one_train() -> None:
    got = D._fragmented_train(*_bursts(TRAIN), TS)
    assert got is not None
    onset, period, width, last, on = got
    assert abs(onset - 0.3) < 0.005 and abs(period - 0.7) < 0.002 and abs(width - 0.2) < 0.005
    assert last == 6 and on.all()


def test_friction_bursts_beside_a_train_are_left_out() -> None:
    friction = [(0.62, 0.05), (2.75, 0.1)]  # starts from rest, off the train's beat
    got = D._fragmented_train(*_bursts(sorted(TRAIN + friction)), TS)
    assert got is not None
    onset, period, _, _, on = got
    assert abs(onset - 0.3) < 0.005 and abs(period - 0.7) < 0.002
    assert on.sum() == len(TRAIN)


def test_bursts_mostly_off_the_beat_are_no_train() -> None:
    # (off every whole fraction of the beat too: bursts on half the period would make a train
    # of that period, with its every other pulse lost)
    friction = [(0.55, 0.15), (1.45, 0.15), (2.85, 0.15), (4.05, 0.1)]
    assert D._fragmented_train(*_bursts(sorted(TRAIN + friction)), TS) is None


def test_three_whole_pulses_do_not_outvote_a_burst_off_the_beat() -> None:
    # with fewer than four whole pulses on the beat, every piece must lie inside one
    few = [(0.3, 0.2), (1.0, 0.2), (1.7, 0.2), (2.05, 0.05)]
    assert D._fragmented_train(*_bursts(few), TS) is None


def test_a_first_pulse_cut_in_two_starts_the_train() -> None:
    # the whole bursts are the later ones; the train still begins at the first pulse
    cut = [(0.3, 0.09), (0.42, 0.08), (1.0, 0.2), (1.7, 0.2), (2.4, 0.2)]
    got = D._fragmented_train(*_bursts(cut), TS)
    assert got is not None
    assert abs(got[0] - 0.3) < 0.005 and got[3] == 3


def test_a_clipped_pulse_keeps_the_train_regular() -> None:
    onsets, widths, full = _bursts([(0.9005, 0.124), (2.4085, 0.184), (3.9155, 0.184)])
    regular, whole, width = D._regular_train(onsets, widths, full, TS)
    assert regular and abs(width - 0.184) < 1e-9
    assert whole.tolist() == [False, True, True]


def test_widths_that_do_not_agree_are_no_train() -> None:
    # one other whole burst is not enough to call the odd one clipped
    onsets, widths, full = _bursts([(0.9, 0.1), (2.4, 0.184)])
    assert not D._regular_train(onsets, widths, full, TS)[0]
    onsets, widths, full = _bursts([(0.9, 0.1), (2.4, 0.18), (3.9, 0.3)])
    assert not D._regular_train(onsets, widths, full, TS)[0]
