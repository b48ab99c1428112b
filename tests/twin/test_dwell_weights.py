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
