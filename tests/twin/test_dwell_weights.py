"""The dwells of an estimation run weigh less in the twin's fit (twin.diagnose.dwell_weights).

Where the reference stands still and the axis rests, what the replay does hangs on the friction
law at rest (a sticking axis, or the creep of a smooth law, or pre-sliding), which none of the
twin's effects models: there the voltage error is weighed DWELL_WEIGHT. A stop shorter than
DWELL_MIN_S (a reversal) and every moving sample keep their full weight; a record without a
dwell is left as it is (the EMPS runs, whose figures do not move)."""

from __future__ import annotations

import numpy as np

from twin import diagnose as D
from twin.datasets import EMPS_DIR, Experiment, load

TS = 1e-3


def _record(qg: np.ndarray) -> Experiment:
    t = np.arange(len(qg)) * TS
    rng = np.random.default_rng(5)
    qm = qg + 1e-7 * rng.standard_normal(len(qg))
    return Experiment(t=t, qg=qg, qm=qm, vir=np.zeros(len(qg)), kp=100.0, kv=10.0, gtau=30.0)


def _ramp(q0: float, q1: float, n: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return q0 + (q1 - q0) * (3 * s**2 - 2 * s**3)


def test_dwells_weigh_less_and_short_stops_do_not() -> None:
    move = 400
    qg = np.concatenate([_ramp(0.0, 0.1, move), np.full(300, 0.1),  # a dwell of 0.3 s
                         _ramp(0.1, 0.0, move), np.full(20, 0.0),  # a stop of 20 ms
                         _ramp(0.0, 0.1, move), np.full(200, 0.1)])
    w = D.dwell_weights(_record(qg))
    assert w is not None
    first_dwell = slice(move + 10, move + 290)
    assert np.all(w[first_dwell] == D.DWELL_WEIGHT)
    short_stop = slice(2 * move + 300, 2 * move + 320)
    assert np.all(w[short_stop] == 1.0)
    assert np.all(w[move // 4: 3 * move // 4] == 1.0)  # mid-move
    assert np.all(w[-150:] == D.DWELL_WEIGHT)
    assert 0.25 < float(np.mean(w < 1.0)) < 0.4


def test_a_record_that_never_rests_has_no_weights() -> None:
    t = np.arange(5000) * TS
    assert D.dwell_weights(_record(0.05 * np.sin(2 * np.pi * 0.7 * t))) is None


def test_the_emps_runs_have_no_dwell() -> None:
    for name in ("DATA_EMPS.mat", "DATA_EMPS_PULSES.mat"):
        assert D.dwell_weights(load(EMPS_DIR / name)) is None


def test_the_measurement_floor_is_weighed_as_the_errors_are() -> None:
    """The floor the selection stops at (``noise_floor_u``, ``NOISE_STOP``) is the error the
    measurement alone causes, in the metric of the errors it is compared with: on records with
    dwells, the weighted one. On generated null cases (the Euler generator: its friction law
    is the twin's own, so the true model's error is the measurement's), the true model does
    not beat the weighted floor; the unweighted floor lay above the true model's error (3.29
    against 2.78 %, 0.51 against 0.45 %, ...), so that a selection within NOISE_STOP of it had
    stopped short of the truth (tuning seed stribeck_friction#1000014: stopped at 4.82 % on an
    unweighted floor of 4.49 %, the true model at 4.01 %)."""
    from dataclasses import replace

    from tests.twin.generators.cases import SEED_BLOCKS, draw, record
    from tests.twin.generators.truth import true_model
    from twin.fit import errors

    above = 0
    checked = 0
    for i in range(20):
        case = draw("null", SEED_BLOCKS["tests"] + i)
        if case.generator != "euler" or case.references[0] != "trapezoids":
            continue
        est, _ = record(case)
        w = D.dwell_weights(est)
        if w is None:
            continue
        weighted = replace(est, weight=w)
        truth = errors(true_model(case), weighted)["u"]
        assert D.noise_floor_u(weighted, case.loop.umax_v) <= 1.02 * truth
        above += D.noise_floor_u(est, case.loop.umax_v) > 1.02 * truth
        checked += 1
    assert checked >= 4
    assert above >= 2  # what the unweighted floor did on the same records
