"""The closed-loop replay: EMPS controller + effect-library plant, fixed step, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from drives.plant.effects import (
    CoulombFriction,
    ForceOffset,
    Saturation,
    TimeDelay,
    ViscousFriction,
)
from twin.datasets import EMPS_DIR, load
from twin.diagnose import controller_law
from twin.metrics import relative_errors
from twin.replay import bang_bang_reference, simulate, synthesize

DATA = EMPS_DIR
PUBLISHED = [ViscousFriction(203.5034), CoulombFriction(20.3935), ForceOffset(-3.1648)]


def test_replay_is_deterministic() -> None:
    t, qg = bang_bang_reference(2.0, 5)
    a = synthesize(t, qg, 95.0, PUBLISHED, 1)
    b = synthesize(t, qg, 95.0, PUBLISHED, 1)
    np.testing.assert_array_equal(a.qm, b.qm)
    np.testing.assert_array_equal(a.vir, b.vir)


def test_replay_voltage_is_the_emps_controller_law() -> None:
    """v = kp*kv*(qg - qm) - kv*dq_f, dq_f from qf(k) = 0.5 qm(k) + 0.5 qm(k-1)."""
    t, qg = bang_bang_reference(2.0, 6)
    exp = synthesize(t, qg, 95.0, PUBLISHED, 2, voltage_noise_v=0.0)
    law = controller_law(exp)
    np.testing.assert_allclose(exp.vir[2:], np.clip(law, -10, 10)[2:], atol=1e-9)


def test_saturation_clips_the_voltage() -> None:
    t, qg = bang_bang_reference(3.0, 7, accel_m_s2=(3.0, 4.0))
    exp = synthesize(t, qg, 95.0, [*PUBLISHED, Saturation(4.0)], 3, voltage_noise_v=0.0)
    assert np.max(np.abs(exp.vir)) == pytest.approx(4.0)


def test_time_delay_shifts_the_drive_force() -> None:
    """With a 2-sample delay the motion obeys gtau*vir(k-2.5), not gtau*vir(k).

    The zero-order hold adds half a sample to the delay: vir(k) acts over [k, k+1).
    """
    from twin.metrics import kinematics

    t, qg = bang_bang_reference(3.0, 8)
    exp = synthesize(t, qg, 95.0, [*PUBLISHED, TimeDelay(2.0)], 4, voltage_noise_v=0.0)
    _, dq, ddq = kinematics(exp.qm, exp.ts)
    model = 95.0 * ddq + 203.5034 * dq + 20.3935 * np.sign(dq) - 3.1648
    tau = exp.gtau * exp.vir
    core = slice(50, -50)
    def shifted(d: float) -> np.ndarray:
        return np.interp(np.arange(len(tau)) - d, np.arange(len(tau)), tau)

    err = {d: float(np.linalg.norm((shifted(d) - model)[core])) for d in np.arange(0, 5, 0.25)}
    assert min(err, key=lambda d: err[d]) == pytest.approx(2.5, abs=0.25)


def test_published_model_replays_emps_within_the_published_errors() -> None:
    """The published symmetric IDIM-LS model, replayed on the validation set with pulses known."""
    val = load(DATA / "DATA_EMPS_PULSES.mat")
    sim = simulate(val, 95.1089, PUBLISHED)
    err = relative_errors(val.qm, val.vir, sim.q, sim.u, val.ts)
    published = {"q": 0.0080, "v": 0.479, "a": 19.8, "u": 8.94}
    for k, v in published.items():
        assert err[k] < v, (k, err[k])
    # and without the pulses the replay misses them: the voltage error explodes
    sim0 = simulate(val, 95.1089, PUBLISHED, use_known=False)
    assert relative_errors(val.qm, val.vir, sim0.q, sim0.u, val.ts)["u"] > 3 * err["u"]


@pytest.mark.parametrize("family", ["prbs", "trapezoids"])
@pytest.mark.parametrize("delay", [0.5, 1.5])
def test_a_fractional_delay_shifts_the_hold(family: str, delay: float) -> None:
    """A transport delay of d samples moves the instant the held force changes: for the first
    frac(d) of a sample the older voltage still acts. Checked against an integration written
    apart from the twin (tests.twin.generators.ivp_plant: LSODA, each sample's hold split at
    that instant) on a mass with viscous friction under the EMPS cascade, noiseless. The blend
    of the two voltages held for the whole sample, which the replay used before, has the same
    impulse and was 0.10-1.08 % off on these runs; the shifted hold is 0.014-0.079 % off."""
    from tests.twin.generators import ivp_plant
    from tests.twin.generators.references import FAMILIES
    from tests.twin.generators.spec import Loop, Plant, Sensors
    from twin.datasets import Experiment
    from twin.fit import Model, errors

    t = np.arange(3000) * 1e-3
    qg = FAMILIES[family](t, np.random.default_rng(5), 0.1, 0.2, 4.0)
    loop = Loop(180.0, 300.0, 30.0)
    plant = Plant(40.0, {"viscous_friction": {"fv_n_s_m": 80.0},
                         "time_delay": {"delay_samples": delay}})
    qm, vir = ivp_plant.simulate(plant, loop, Sensors(0.0, 0.0), qg, seed=0)
    assert np.max(np.abs(vir)) < loop.umax_v  # the premise: a linear loop, never clipped
    exp = Experiment(t, qg, qm, vir, loop.kp_1_s, loop.kv_v_s_m, loop.gtau_n_v)
    model = Model(40.0, {"viscous_friction": ViscousFriction(80.0),
                         "time_delay": TimeDelay(delay)}, loop.umax_v)
    assert errors(model, exp)["u"] < 0.1
