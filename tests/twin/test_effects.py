"""The effect library: each effect's law, its regressors, its flat export and the registry."""

from __future__ import annotations

import numpy as np
import pytest

from drives.plant import effects as fx


def test_stribeck_at_zero_speed_is_static_friction() -> None:
    fc, fs, vs, delta, fv = 20.0, 35.0, 0.01, 2.0, 200.0
    assert fx.stribeck_force(1e-9, fc, fs, vs, delta, fv) == pytest.approx(fs, rel=1e-6)
    assert fx.stribeck_force(-1e-9, fc, fs, vs, delta, fv) == pytest.approx(-fs, rel=1e-6)


def test_stribeck_at_high_speed_tends_to_coulomb_plus_viscous() -> None:
    fc, fs, vs, delta, fv = 20.0, 35.0, 0.01, 2.0, 200.0
    v = 0.5
    assert fx.stribeck_force(v, fc, fs, vs, delta, fv) == pytest.approx(fc + fv * v, rel=1e-9)


def test_stribeck_object_matches_scalar_law() -> None:
    e = fx.StribeckFriction(dfs_n=15.0, vs_m_s=0.01, delta=2.0)
    v = np.linspace(-0.1, 0.1, 41)
    vec = e.force(np.zeros_like(v), v, np.zeros_like(v))
    scal = [fx.stribeck_force(x, 0.0, 15.0, 0.01, 2.0, 0.0) for x in v]
    np.testing.assert_allclose(vec, scal, rtol=1e-12, atol=1e-12)


def test_coulomb_resists_motion() -> None:
    e = fx.CoulombFriction(fc_n=20.0)
    f = e.force(np.zeros(3), np.array([-0.1, 0.0, 0.1]), np.zeros(3))
    np.testing.assert_array_equal(f, [-20.0, 0.0, 20.0])


def test_cogging_is_periodic_in_position() -> None:
    e = fx.Cogging(amplitude_n=3.0, period_m=0.0025, phase_rad=0.3)
    q = np.linspace(0.0, 0.01, 4001)
    z = np.zeros_like(q)
    np.testing.assert_allclose(e.force(q, z, z), e.force(q + 0.0025, z, z), atol=1e-9)
    assert np.ptp(e.force(q, z, z)) == pytest.approx(6.0, rel=1e-3)


def test_pulse_train_period_width_count() -> None:
    e = fx.ExternalForce(amplitude_n=100.0, onset_s=0.3445, width_s=0.5, period_s=1.0, count=3.0)
    t = np.arange(0, 5, 0.001)
    tpl = e.template(t)
    assert tpl[(t > 0.35) & (t < 0.84)].all()
    assert not tpl[(t > 0.85) & (t < 1.34)].any()
    assert tpl[(t > 2.35) & (t < 2.84)].all()
    assert not tpl[t > 3.0].any()  # three pulses only
    scal = np.array([fx.pulse_train(x, 0.3445, 0.5, 1.0, 3.0) for x in t])
    np.testing.assert_array_equal(tpl, scal)


@pytest.mark.parametrize(
    "effect",
    [
        fx.CoulombFriction(fc_n=20.0),
        fx.ViscousFriction(fv_n_s_m=200.0),
        fx.ForceOffset(offset_n=-3.0),
        fx.AsymmetricFriction(dfc_n=1.5, dfv_n_s_m=-37.0),
        fx.StribeckFriction(dfs_n=12.0, vs_m_s=0.02),
        fx.PositionSpring(k_n_m=400.0, q0_m=0.1),
    ],
)
def test_regressors_reproduce_the_force(effect: fx.Effect) -> None:
    rng = np.random.default_rng(0)
    q, dq, ddq = rng.uniform(0, 0.2, 200), rng.normal(0, 0.2, 200), rng.normal(0, 2, 200)
    t = np.arange(200) * 1e-3
    cols = effect.regressors(q, dq, ddq, t)
    assert set(cols) == set(effect.linear_params)
    rebuilt = sum(getattr(effect, k) * c for k, c in cols.items())
    np.testing.assert_allclose(rebuilt, effect.force(q, dq, t), rtol=1e-12, atol=1e-12)


def test_cogging_regressors_reproduce_the_force() -> None:
    e = fx.Cogging(amplitude_n=2.0, period_m=0.015, phase_rad=0.7)
    q = np.linspace(0, 0.2, 500)
    z = np.zeros_like(q)
    cols = e.regressors(q, z, z, z)
    a = 2.0 * np.cos(0.7)  # A sin(x + p) = A cos p sin x + A sin p cos x
    b = 2.0 * np.sin(0.7)
    np.testing.assert_allclose(a * cols["a_sin_n"] + b * cols["a_cos_n"], e.force(q, z, z), atol=1e-12)
    e2 = fx.Cogging(period_m=0.015)
    e2.set_linear(a, b)
    assert e2.amplitude_n == pytest.approx(2.0)
    assert e2.phase_rad == pytest.approx(0.7)


def test_registry_round_trip_covers_the_vocabulary() -> None:
    vocabulary = {
        "coulomb_friction", "viscous_friction", "stribeck_friction", "asymmetric_friction",
        "backlash", "cogging", "resonance", "position_spring", "force_offset", "time_delay",
        "external_force", "saturation", "quantisation",
    }
    assert vocabulary <= set(fx.EFFECTS)
    for name, cls in fx.EFFECTS.items():
        e = cls()
        d = e.to_dict()
        assert d["name"] == name
        back = fx.effect_from_dict(d["name"], d["params"])
        assert back == e


def test_effect_from_dict_names_the_bad_key() -> None:
    with pytest.raises(KeyError, match="backlash"):
        fx.effect_from_dict("backlash", {"gap_mm": 1.0})
    with pytest.raises(KeyError, match="cogs"):
        fx.effect_from_dict("cogs", {})


def test_flat_export_puts_each_parameter_in_its_slot() -> None:
    p = fx.model_to_flat(
        95.0,
        [fx.ViscousFriction(200.0), fx.CoulombFriction(20.0), fx.ForceOffset(-3.0),
         fx.Resonance(45.0, 0.05, 0.4), fx.TimeDelay(2.0), fx.Saturation(6.0)],
    )
    assert p.shape == (fx.N_FLAT,)
    assert p[fx.P_MASS] == 95.0 and p[fx.P_FV] == 200.0 and p[fx.P_FC] == 20.0
    assert p[fx.P_OFFSET] == -3.0 and p[fx.P_RES_FREQ] == 45.0 and p[fx.P_DELAY] == 2.0
    assert p[fx.P_UMAX] == 6.0


def test_rigid_substep_sticks_below_breakaway_and_slides_above() -> None:
    p = fx.model_to_flat(95.0, [fx.ViscousFriction(200.0), fx.CoulombFriction(20.0)])
    state = np.zeros(5)
    for _ in range(1000):
        fx.plant_substep(state, 19.0, 0.0, 1e-4, p)
    assert state[0] == 0.0 and state[1] == 0.0
    for _ in range(60000):  # 12 time constants M/Fv
        fx.plant_substep(state, 60.0, 0.0, 1e-4, p)
    # steady sliding: Fv v = F - Fc
    assert state[1] == pytest.approx((60.0 - 20.0) / 200.0, rel=1e-3)


def test_rigid_substep_is_exact_for_viscous_motion() -> None:
    p = fx.model_to_flat(10.0, [fx.ViscousFriction(20.0)])
    coarse, fine = np.zeros(5), np.zeros(5)
    coarse[1] = fine[1] = 0.3
    fx.plant_substep(coarse, 5.0, 0.0, 0.01, p)
    for _ in range(1000):
        fx.plant_substep(fine, 5.0, 0.0, 1e-5, p)
    assert coarse[0] == pytest.approx(fine[0], rel=1e-9)
    assert coarse[1] == pytest.approx(fine[1], rel=1e-9)


def test_lugre_slides_on_its_stribeck_curve_and_sticks_elastically() -> None:
    """LuGre: at constant speed the bristle force tends to g(v); below breakaway it presslides."""
    # bristle damping near critical for the 95 kg body (sigma1 ~ 2 sqrt(sigma0 M))
    lugre = fx.LuGreFriction(sigma0_n_m=1e6, sigma1_n_s_m=2e4, fc_n=20.0, fs_n=30.0,
                             vs_m_s=0.01)
    p = fx.model_to_flat(95.0, [fx.ViscousFriction(200.0), lugre])
    state = np.zeros(5)
    for _ in range(20000):  # 2 s under 15 N < Fs: pre-sliding only, micrometres
        fx.plant_substep(state, 15.0, 0.0, 1e-4, p)
    assert 0.0 < state[0] < 1e-4
    for _ in range(80000):  # 8 s under 80 N: steady sliding, Fv v + g(v) = 80
        fx.plant_substep(state, 80.0, 0.0, 1e-4, p)
    v = state[1]
    g = float(lugre.force(np.zeros(1), np.array([v]), np.zeros(1))[0])
    assert 200.0 * v + g == pytest.approx(80.0, rel=1e-3)
