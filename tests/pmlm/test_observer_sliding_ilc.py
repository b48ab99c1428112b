"""The disturbance observer, the adaptive robust (sliding) law and the D-type learning update
(master/controllers/{disturbance_observer,sliding,ilc}.py; the book 2.114-2.115, 2.125-2.137,
2.151-2.153; seed-machines.md 1.2 items 4-6), on the book's stage model."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from emulator.reproduce.pmlm import (
    Stage,
    composite_for,
    cosine_trial,
    loop_poles,
    move,
    run_composite,
    run_sliding,
    sliding_gains_for,
    stage_from_machine,
)
from master.controllers.disturbance_observer import DisturbanceObserver, QFilter
from master.controllers.ilc import DTypeIlc
from master.controllers.sliding import SlidingGains


def _linear_stage(load_v: float = 0.0, at_s: float = math.inf):  # type: ignore[no-untyped-def]
    st = stage_from_machine()
    return replace(st, fc=0.0, fs=0.0, ar1=0.0, ar2=0.0, counts_per_unit=0.0).with_load(load_v, at_s)


def test_observer_estimates_a_load_step_at_the_q_filters_speed() -> None:
    """On the nominal plant (2.119) under a constant command, d_hat is ~0 until the load steps,
    then -load within Q's settling; a 50 Hz Q settles about 2.5x slower than a 150 Hz one."""
    st = _linear_stage(0.1, 0.1)
    kp, tp = 1 / (st.a + st.fv), st.b / (st.a + st.fv)
    settle = {}
    for hz in (50.0, 150.0):
        stage = Stage(st)
        dob = DisturbanceObserver(kp, tp, QFilter(hz), 1e-3)
        dob.reset(0.0)
        pos, est = 0.0, []
        for _ in range(300):
            est.append(dob.step(pos, 0.2))
            pos = stage.step(0.2)
        e = np.array(est)
        # the nominal plant: no disturbance, once the transient of the command's own step has
        # passed (Tustin's observer against the zero-order-hold plant: a fifth of the step at
        # 150 Hz, for about 5 ms)
        assert np.max(np.abs(e[:100])) < 0.25 * 0.2
        assert np.max(np.abs(e[60:100])) < 1e-3
        assert e[-1] == pytest.approx(-0.1, rel=1e-4)
        settle[hz] = int(np.nonzero(np.abs(e[100:] + 0.1) > 0.002)[0][-1])
    assert 1.8 < settle[50.0] / settle[150.0] < 4.0


def test_observer_q_filter_is_the_books_second_order() -> None:
    """F(s) = f2 / (s^2 + f1 s + f2) (2.115): f1 = 2 zeta wq, f2 = wq^2, unit DC gain."""
    q = QFilter(100.0, 0.5)
    assert q.f2 == pytest.approx((2 * math.pi * 100) ** 2)
    assert q.f1 == pytest.approx(2 * math.pi * 100)
    w, h = signal.freqs([q.f2], [1, q.f1, q.f2], [1e-3, 2 * math.pi * 100])
    assert abs(h[0]) == pytest.approx(1.0) and abs(h[1]) == pytest.approx(1.0)  # zeta 0.5: |F| = 1
    with pytest.raises(ValueError, match="frequency_hz"):
        QFilter(0.0)


def test_observer_takes_the_load_step_out_of_the_error() -> None:
    """The composite PD + observer against the composite PID, same poles, the load step only
    (no friction or ripple): the observer cuts the peak error by more than half."""
    st = _linear_stage(0.03, 5.0)
    ref = move(2.5e5, 8.0, 6.0)
    pid = run_composite(st, ref, composite_for(st, loop_poles()))
    dob_ctl = composite_for(st, loop_poles(), observer=QFilter(150.0))
    dob = run_composite(st, ref, replace(dob_ctl, gains=replace(dob_ctl.gains, ki=0.0)))
    assert dob.max_error_um < 0.5 * pid.max_error_um


def test_sliding_estimates_converge_to_the_stage() -> None:
    """(2.131-2.137): on the stage's friction and ripple, the estimates of fc, Ar1 and Ar2
    approach the machine file's (the amplitude's fall with speed biases the ripple's)."""
    st = stage_from_machine()
    ref = move(2.5e5, 8.0, 9.0)
    gains = sliding_gains_for(st, 40.0, boundary_layer=500.0, k_robust=0.0,
                              rates={"fc": 1e-4, "ar1": 1e-4, "ar2": 1e-4})
    _, est = run_sliding(st, ref, gains, {"a": st.a + st.fv, "b": st.b})
    assert est["fc"] == pytest.approx(st.fc, rel=0.05)
    true_amp = math.hypot(st.ar1, st.ar2)
    assert 0.4 * true_amp < math.hypot(est["ar1"], est["ar2"]) < 1.1 * true_amp
    assert math.atan2(est["ar1"], est["ar2"]) == pytest.approx(math.atan2(st.ar1, st.ar2), abs=0.4)
    with pytest.raises(ValueError, match="unknown"):
        SlidingGains(1.0, 1.0, 1.0, 0.0, 1.0, rates={"mass": 1.0})


def test_learning_contracts_on_the_loop_and_the_gain_matters() -> None:
    """The D-type update with the feedback's gains: the maximum error falls over trials, and a
    smaller gamma learns more slowly (the factor 1 - gamma T)."""
    st = stage_from_machine()
    trial = cosine_trial(2e4, 2.0)
    ctl = composite_for(st, loop_poles())
    after = {}
    for gamma in (0.2, 0.5):
        ilc = DTypeIlc(ctl.gains.kp, ctl.gains.kd, 1e-3, gamma, 50.0, ki=ctl.gains.ki)
        uf = np.zeros(len(trial.t_s))
        errs = []
        for _ in range(8):
            r = run_composite(st, trial, ctl, uf)
            errs.append(r.max_error_um)
            uf = ilc.update(uf, r.error)
        after[gamma] = errs[-1]
        assert errs[-1] < 0.7 * errs[0]
    assert after[0.5] < after[0.2]


def test_learning_update_uses_the_next_sample() -> None:
    """The command at t moves the error from t + 1 on: a unit error at sample 3 changes the
    feed-forward at sample 2 (kp and the difference) and sample 3 (minus the difference)."""
    ilc = DTypeIlc(kp=2.0, kd=0.01, period_s=0.01, gamma=1.0)
    e = np.zeros(6)
    e[3] = 1.0
    uf = ilc.update(np.zeros(6), e)
    np.testing.assert_allclose(uf, [0.0, 0.0, 2.0 + 1.0, -1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="gamma"):
        DTypeIlc(1.0, 1.0, 1e-3, gamma=2.0)
    with pytest.raises(ValueError, match="equal"):
        ilc.update(np.zeros(5), e)
