"""Feed-forward: each term equals its formula, and switching a term off removes exactly it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from emulator.machine_file import default_machine
from fieldbus.cia402.scaling import ScalingFactors
from master.config import FeedForwardConfig
from master.feedforward import FeedForward, FeedForwardTerms, smooth_sign_weight
from master.load_model import (
    Cogging,
    CoulombFriction,
    ForceOffset,
    PositionSpring,
    StribeckFriction,
    ViscousFriction,
)

M, FV, FC, V_EPS = 22.5, 30.0, 12.0, 0.001
COGS = (Cogging(1.5, 0.0025, 0.3), Cogging(0.4, 0.00125, -1.0))


def _config(**kw: object) -> FeedForwardConfig:
    effects = (CoulombFriction(FC), ViscousFriction(FV), *COGS, ForceOffset(-3.0),
               PositionSpring(50.0, 0.2))
    return dataclasses.replace(FeedForwardConfig(mass_kg=M, friction_v_eps_m_s=V_EPS,
                                                 effects=effects), **kw)


X, V, A = 0.1234, 0.25, -3.0


def test_acceleration_term_is_mass_times_acceleration() -> None:
    f = FeedForward(_config(), terms=FeedForwardTerms.only("acceleration")).forces(X, V, A)
    assert f.acceleration_n == pytest.approx(M * A)
    assert f.total_n == pytest.approx(M * A)


def test_velocity_term_is_damping_times_velocity() -> None:
    """The book's (K1/K2) x_d' in SI: D v_d, D the viscous coefficient of the model."""
    ff = FeedForward(_config(), terms=FeedForwardTerms.only("velocity"))
    assert ff.damping_n_s_m == FV
    assert ff.force_n(X, V, A) == pytest.approx(FV * V)


def test_friction_term_is_coulomb_with_a_tanh_sign() -> None:
    ff = FeedForward(_config(), terms=FeedForwardTerms.only("friction"))
    for v in (-0.3, -2e-3, -1e-4, 0.0, 5e-4, 0.01, 0.3):
        assert ff.force_n(X, v, A) == pytest.approx(FC * math.tanh(v / V_EPS), abs=1e-12)
    assert ff.force_n(X, 0.0, A) == 0.0  # no force at rest
    assert abs(ff.force_n(X, 3 * V_EPS, 0.0) - FC) < 0.005 * FC


def test_friction_term_uses_the_models_force() -> None:
    """Any dry-friction term of the master's model (master/load_model.py), smoothed by tanh(|v|/v_eps)."""
    strib = StribeckFriction(dfs_n=4.0, vs_m_s=0.01, delta=2.0)
    ff = FeedForward(_config(effects=(CoulombFriction(FC), strib)),
                     terms=FeedForwardTerms.only("friction"))
    v = 0.005
    expected = (FC + 4.0 * math.exp(-((v / 0.01) ** 2))) * math.tanh(v / V_EPS)
    assert ff.force_n(X, v, 0.0) == pytest.approx(expected)


def test_cogging_term_sums_the_harmonics_at_the_desired_position() -> None:
    ff = FeedForward(_config(), terms=FeedForwardTerms.only("cogging"))
    expected = sum(c.amplitude_n * math.sin(2 * math.pi * X / c.period_m + c.phase_rad) for c in COGS)
    assert ff.force_n(X, V, A) == pytest.approx(expected)


def test_load_term_is_offset_plus_spring() -> None:
    ff = FeedForward(_config(), terms=FeedForwardTerms.only("load"))
    assert ff.force_n(X, V, A) == pytest.approx(-3.0 + 50.0 * (X - 0.2))


@pytest.mark.parametrize("term", ["velocity", "acceleration", "friction", "cogging", "load"])
def test_switching_a_term_off_removes_exactly_it(term: str) -> None:
    full = FeedForward(_config())
    without = FeedForward(_config(), terms=dataclasses.replace(FeedForwardTerms(), **{term: False}))
    alone = FeedForward(_config(), terms=FeedForwardTerms.only(term))
    for x, v, a in ((X, V, A), (0.31, -0.4, 5.0), (0.0, 0.0, 0.0)):
        assert full.force_n(x, v, a) - without.force_n(x, v, a) == pytest.approx(
            alone.force_n(x, v, a), abs=1e-12)
        assert getattr(without.forces(x, v, a), f"{term}_n") == 0.0


def test_gains_scale_their_term_only() -> None:
    base = FeedForward(_config())
    scaled = FeedForward(_config(acceleration_gain=0.5, friction_gain=0.0))
    f0, f1 = base.forces(X, V, A), scaled.forces(X, V, A)
    assert f1.acceleration_n == pytest.approx(0.5 * f0.acceleration_n)
    assert f1.friction_n == 0.0
    assert (f1.velocity_n, f1.cogging_n, f1.load_n) == (f0.velocity_n, f0.cogging_n, f0.load_n)


def test_config_switches_become_the_terms() -> None:
    ff = FeedForward(_config(cogging=False, load=False))
    assert ff.terms == FeedForwardTerms(True, True, True, False, False)
    assert FeedForward(_config(), terms=FeedForwardTerms.none()).force_n(X, V, A) == 0.0


def test_vectorised_over_a_sampled_move() -> None:
    ff = FeedForward(_config())
    x = np.linspace(0.0, 0.1, 7)
    v = np.linspace(-0.2, 0.2, 7)
    a = np.full(7, 2.0)
    total = ff.force_n(x, v, a)
    assert total.shape == (7,)
    for k in range(7):
        assert total[k] == pytest.approx(ff.force_n(float(x[k]), float(v[k]), float(a[k])))


def test_drive_offsets_0x60b1_counts_and_0x60b2_per_mille() -> None:
    """0x60B1 velocity offset in counts/s, 0x60B2 torque offset in per mille of 0x6076."""
    axis = default_machine().axis("X1")
    ff = FeedForward(axis)
    scaling = axis.scaling.factors()
    off = ff.drive_offsets(0.1, 0.3, 2.0)
    assert off.velocity_offset == round(0.3 * 1e6)
    force = ff.force_n(0.1, 0.3, 2.0)
    # torque = F lead / (2 pi), per mille of the rated torque 0x6076 (mN m)
    rated_nm = axis.scaling.rated_torque_mnm * 1e-3
    per_mille = force * 0.010 / (2 * math.pi) / rated_nm * 1000
    assert off.torque_offset == round(per_mille) == scaling.force_to_per_mille(force)
    ff.terms = dataclasses.replace(ff.terms, velocity=False)
    assert ff.drive_offsets(0.1, 0.3, 2.0).velocity_offset == 0


def test_torque_offset_is_limited_to_integer16() -> None:
    ff = FeedForward(_config(), scaling=ScalingFactors(rated_torque_mnm=1))
    assert ff.drive_offsets(0.0, 0.0, 1e4).torque_offset == 2**15 - 1


def test_command_in_volts_is_force_over_drive_gain() -> None:
    ff = FeedForward(_config())
    assert ff.command_v(X, V, A, gtau_n_v=35.0) == pytest.approx(ff.force_n(X, V, A) / 35.0)


def test_a_model_left_out_of_the_file_is_refused_not_guessed() -> None:
    """master.config keeps "not in the file" as None; only the emulator knows the plant."""
    with pytest.raises(ValueError, match="mass_kg not set"):
        FeedForward(FeedForwardConfig(effects=()))
    with pytest.raises(ValueError, match="effects not set"):
        FeedForward(FeedForwardConfig(mass_kg=M))


def test_smooth_sign_is_odd_bounded_and_zero_at_rest() -> None:
    v = np.linspace(-0.01, 0.01, 101)
    w = smooth_sign_weight(v, V_EPS) * np.sign(v)
    np.testing.assert_allclose(w, -w[::-1])
    assert np.all(np.abs(w) <= 1.0) and w[50] == 0.0


def test_one_instant_in_floats_is_bit_identical_to_the_array_path() -> None:
    """The cycle asks for one instant in floats (``FeedForward._forces_at``, no arrays): every
    term must equal the array path's bit for bit, signed zeros and the ripple's fall included,
    or the RPDO's torque offset would differ by a count now and then."""
    from master.load_model import AsymmetricFriction

    effects = (CoulombFriction(FC), ViscousFriction(FV), *COGS, Cogging(0.7, 0.01, 0.2, 0.05),
               StribeckFriction(4.0, 0.01), AsymmetricFriction(1.5, 2.0), ForceOffset(-3.0),
               PositionSpring(50.0, 0.2))
    ff = FeedForward(dataclasses.replace(_config(), effects=effects))
    rng = np.random.default_rng(7)
    values = [*rng.normal(0.0, 0.3, 600), 0.0, -0.0, 1e-12, -1e-12, 5.0]
    compared = 0
    for x, v, a in zip(values, values[::-1], values[3:] + values[:3], strict=True):
        one = dataclasses.astuple(ff.forces(float(x), float(v), float(a)))
        arrays = dataclasses.astuple(ff.forces(np.asarray(x), np.asarray(v), np.asarray(a)))
        for f, g in zip(one, arrays, strict=True):
            assert type(f) is float
            assert f == g and math.copysign(1.0, f) == math.copysign(1.0, float(g)), (x, v, a)
            compared += 1
        # the total the RPDO's torque offset is made from: summed without the record, the same
        total = ff.force_n(float(x), float(v), float(a))
        reference = ff.forces(np.asarray(x), np.asarray(v), np.asarray(a)).total_n
        assert type(total) is float and total == reference
        assert math.copysign(1.0, total) == math.copysign(1.0, float(reference)), (x, v, a)
    assert compared == 5 * len(values)
