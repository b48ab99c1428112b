"""Iterative learning control in the master (master/learning.py; issue 16; the SCARA report's
off-line ILC, seed-machines.md 3.2: F(k+1) = Q(F(k) + L E(k)) (6.9), E(k+1) = Q(1 - L PS) E(k)
(6.10), convergence ||Q(1 - L PS)||_inf < 1 (6.11), L the ZPETC inverse (Tomizuka 1987)).

The law is checked on the sampled model (the rate the norm bounds, the refusal above 1), and
over the bus: a table entry goes out with the set-point of its cycle and moves the error as the
axis's model says.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from emulator.bench import Bench, make_bench
from emulator.machine_file import default_machine, parse_machine
from master.config import default_config_path, replace_in
from master.learning import (
    AxisLearning,
    ConvergenceError,
    LearningSettings,
    Motion,
    Move,
    ProcessSensitivity,
    QFilter,
    Zpetc,
    default_motion,
    load_tables,
    response_gain,
    run_trial,
    save_tables,
    wait_repetition_phase,
)


def _x1_model() -> ProcessSensitivity:
    cfg = default_machine()
    return ProcessSensitivity.from_axis(cfg.axes[0], cfg.cycle_s)


def test_zpetc_inverse_has_no_phase_error_and_unit_gain_in_the_band() -> None:
    """ZPETC: L PS = |B_u(e^jw)|^2 / B_u(1)^2, real and non-negative; near 1 where the mirrored
    zeros do not act (Tomizuka's zero-phase property)."""
    ps = _x1_model()
    lf = Zpetc.of(ps)
    assert len(lf.b_unacceptable) > 1  # the gantry axis's sampled PS has a zero outside the circle
    f = np.linspace(0.5, 499.0, 400)
    lps = lf.frequency_response(f) * ps.frequency_response(f)
    assert np.max(np.abs(lps.imag)) < 1e-6
    assert np.all(lps.real > 0.0) and np.all(lps.real <= 1.0 + 1e-9)
    assert np.all(np.abs(lps[f < 100.0] - 1.0) < 0.1)
    # and offline, L applied to the model's own response gives the force back (in the band)
    force = np.sin(2 * np.pi * 5.0 * np.arange(2000) * 1e-3) * np.hanning(2000) * 50.0
    recovered = lf.apply(ps.response(force))
    assert np.max(np.abs(recovered - force)[100:-100]) < 0.02 * 50.0


def test_q_filter_is_zero_phase() -> None:
    """filtfilt: the squared magnitude and no delay (a 5 Hz sine through a 40 Hz Q stays put)."""
    q = QFilter(40.0, 3, 1e-3)
    t = np.arange(3000) * 1e-3
    x = np.sin(2 * np.pi * 5.0 * t)
    y = q.apply(x)
    core = slice(500, 2500)
    assert np.max(np.abs(y[core] - x[core])) < 1e-3
    assert q.magnitude(np.array([40.0]))[0] == pytest.approx(0.5, rel=1e-3)  # |H|^2 at the corner


def test_the_error_falls_trial_by_trial_at_most_at_the_rate_of_the_norm() -> None:
    """On the sampled model with a repeating disturbance: ||E(k+1)|| <= norm ||E(k)|| in the band
    Q passes, down to the floor (1 - Q) leaves (6.15)."""
    ps = _x1_model()
    settings = LearningSettings(q_cutoff_hz=60.0, q_order=3, learning_factor=0.5)
    lr = AxisLearning("X1", ps, settings)
    norm = lr.check()
    assert 0.4 < norm < 0.6  # |1 - 0.5| where L PS = 1, Q = 1
    t = np.arange(2500) * 1e-3
    # a smooth disturbance (a friction-like force through the loop), well inside the Q band
    d = ps.response(30.0 * np.tanh(np.sin(2 * np.pi * 0.8 * t) / 0.05) * np.hanning(len(t)))
    force = np.zeros(len(t))
    norms = []
    for _ in range(8):
        e = d - ps.response(force)
        norms.append(float(np.linalg.norm(e)))
        force = lr.update(force, e)
    assert norms[-1] < norms[0] / 20.0
    for a, b in zip(norms[:4], norms[1:5], strict=True):
        assert b <= (norm + 0.05) * a


def test_a_setting_above_one_is_refused_with_its_norm() -> None:
    """(6.11): learning factor 2.5 makes |1 - 2.5 L PS| = 1.5 where L PS = 1: refused, the number
    in the message. An axis with two cycles more transport delay than its model (L PS =
    e^(-2jwT)) is refused with the nearly unfiltered Q, and accepted once Q cuts below where the
    delay's phase turns 1 - L PS past 1 (30 Hz, third order)."""
    ps = _x1_model()
    lr = AxisLearning("X1", ps, LearningSettings(400.0, 2, 2.5))
    with pytest.raises(ConvergenceError, match=r"X1: convergence norm max\|Q\(1 - L PS\)\| = 1\.5"):
        lr.check()
    late = ProcessSensitivity(np.r_[0.0, 0.0, ps.num], np.r_[ps.den, 0.0, 0.0], ps.period_s)
    lr = AxisLearning("X1", ps, LearningSettings(400.0, 2, 1.0), check_models=[ps, late])
    with pytest.raises(ConvergenceError) as err:
        lr.check()
    assert err.value.norm > 1.2 and err.value.at_hz > 60.0
    lr = AxisLearning("X1", ps, LearningSettings(30.0, 3, 1.0), check_models=[ps, late])
    assert lr.check() < 1.0


def test_tables_are_saved_and_loaded_for_their_machine_only(tmp_path: Path) -> None:
    path = tmp_path / "ff.json"
    tables = {"X1": np.linspace(-3.0, 4.0, 50), "Y": np.zeros(50)}
    save_tables(path, tables, machine="default_gantry", cycle_s=0.001, trials=6)
    back = load_tables(path, machine="default_gantry", cycle_s=0.001)
    assert np.array_equal(back["X1"], tables["X1"]) and set(back) == {"X1", "Y"}
    with pytest.raises(ValueError, match="machine 'default_gantry', not 'scara'"):
        load_tables(path, machine="scara")
    with pytest.raises(ValueError, match="cycle_s"):
        load_tables(path, cycle_s=0.002)
    with pytest.raises(ValueError, match="not found"):
        load_tables(tmp_path / "none.json")


def _homed_bench() -> Bench:
    data = tomllib.loads(default_config_path().read_text())
    for a in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{a}.homing.method", 37)
    bench = make_bench(parse_machine(data, "test"))
    bench.bring_up()
    return bench


def test_a_table_played_over_the_bus_moves_the_error_in_step_and_as_the_model_says() -> None:
    """A force pulse at entry i0 of X1's table (0x60B2 in the RPDO of the move's i0-th cycle):
    the error changes only from sample i0 + 1 on (in step with the set-point, never before) and
    by what the machine file's model predicts (response gain near 1)."""
    bench = _homed_bench()
    m = bench.master
    x0 = m.axes["X1"].position_m
    motion = Motion((Move({"X1": x0 + 0.1}, 0.2), Move({"X1": x0}, 0.2)), 0.2)
    i0 = 300  # inside the constant-velocity part: friction is smooth there
    pulse = np.zeros(3000)
    pulse[i0:i0 + 10] = 150.0

    async def trials() -> tuple[object, object]:
        await wait_repetition_phase(m)
        a = await run_trial(m, motion, {})
        n = len(a.errors_m["X1"])
        await m.wait_for_cycles(300)
        await wait_repetition_phase(m)
        b = await run_trial(m, motion, {"X1": pulse[:n]}, n)
        return a, b

    a, b = bench.run(trials())
    de = b.errors_m["X1"] - a.errors_m["X1"]  # type: ignore[attr-defined]
    # trial to trial the record repeats to a count or two (the first trial starts from homing)
    assert np.max(np.abs(de[:i0 + 1])) <= 3e-6  # nothing before the pulse's cycle
    assert np.max(np.abs(de[i0 + 1:i0 + 60])) > 20e-6
    gain = response_gain(_x1_model(), a, b, "X1")  # type: ignore[arg-type]
    assert math.isfinite(gain) and 0.7 < gain < 1.3, gain
    # in step: the model's response fits the measured change best without a shift
    predicted = -_x1_model().response(pulse[:len(de)])
    fit = {lag: float(np.dot(np.roll(predicted, lag), de)) for lag in range(-3, 4)}
    assert max(fit, key=lambda lag: fit[lag]) == 0, fit


def test_default_motion_moves_each_independent_axis_out_and_back() -> None:
    """A file without a motion: 40 % of each axis's travel towards its roomier end and back;
    the gantry's second carriage is left to the scheme."""
    bench = make_bench()
    motion = default_motion(bench.master)
    out, back = (dict(m.targets_m) for m in motion.moves)
    assert set(out) == {"X1", "Y"}  # X2 follows X1 (the [gantry] scheme)
    assert out["X1"] == pytest.approx(0.32) and out["Y"] == pytest.approx(0.2)
    assert back == {"X1": 0.0, "Y": 0.0}
    assert motion.moves[0].v_max == pytest.approx(0.25)  # half of X1's 0.5 m/s
