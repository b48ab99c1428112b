"""Hidden-effect tests: synthetic EMPS-like measurements with one effect hidden, the twin names it.

Each "measurement" is an EMPS-like closed loop (kp = 160.18 1/s, kv = 243.45 V/(m/s),
gtau = 35.15 N/V, 1 kHz) following bang-bang acceleration moves, with Coulomb + viscous
friction and an offset, a quantised encoder (2e7 counts/m), noise on the recorded voltage
(0.02 V rms), and the hidden effect. The plant is simulated at 20 sub-steps per sample, the twin
replays at its own coarser step and does not see the true parameters or seeds.

The twin must name the hidden effect, estimate its key parameter within 25 % (10 % for periods
and frequencies) and reach a validation voltage error within 2x of the true model's on the
same data (the true model replayed by the twin, i.e. the noise floor of the comparison).
"""

from __future__ import annotations

import pytest

from drives.plant.effects import (
    AsymmetricFriction,
    Backlash,
    Cogging,
    CoulombFriction,
    Effect,
    ExternalForce,
    ForceOffset,
    PositionSpring,
    Resonance,
    Saturation,
    StribeckFriction,
    TimeDelay,
    ViscousFriction,
)
from twin.datasets import Experiment
from twin.diagnose import identify
from twin.fit import Model, errors
from twin.replay import bang_bang_reference, synthesize

MASS_KG = 95.0
DURATION_S = 4.0
BASE_NAMES = {"viscous_friction", "coulomb_friction", "force_offset"}


def base() -> list[Effect]:
    return [ViscousFriction(200.0), CoulombFriction(20.0), ForceOffset(-3.0)]


# (hidden effects, key parameter "<effect>.<field>" -> (true value, relative tolerance), seeds)
CASES: dict[str, tuple[list[Effect], dict[str, tuple[float, float]], tuple[int, int]]] = {
    "coulomb_friction": ([CoulombFriction(32.0)], {"coulomb_friction.fc_n": (32.0, 0.25)}, (11, 12)),
    "asymmetric_friction": (
        [AsymmetricFriction(0.0, 45.0)], {"asymmetric_friction.dfv_n_s_m": (45.0, 0.25)}, (11, 12)),
    "stribeck_friction": (
        [StribeckFriction(15.0, 0.01, 2.0)], {"stribeck_friction.dfs_n": (15.0, 0.25)}, (11, 12)),
    "cogging": ([Cogging(6.0, 0.015, 0.4)], {"cogging.period_m": (0.015, 0.10),
                                             "cogging.amplitude_n": (6.0, 0.25)}, (11, 12)),
    "resonance": ([Resonance(45.0, 0.05, 0.4)], {"resonance.frequency_hz": (45.0, 0.10)}, (11, 12)),
    "backlash": ([Backlash(2e-4, 0.5, 150.0)], {"backlash.gap_m": (2e-4, 0.25)}, (11, 12)),
    "time_delay": ([TimeDelay(2.0)], {"time_delay.delay_samples": (2.0, 0.25)}, (11, 12)),
    "position_spring": (
        [PositionSpring(400.0, 0.0)], {"position_spring.k_n_m": (400.0, 0.25)}, (11, 12)),
    "force_offset": ([ForceOffset(12.0)], {"force_offset.offset_n": (12.0, 0.25)}, (11, 12)),
    # onset between two samples: a pulse edge exactly on a sample instant is ill-posed
    "external_force": (
        [ExternalForce(100.0, 0.3004, 0.25, 1.0, 0.0, 1.0)],
        {"external_force.amplitude_n": (100.0, 0.25), "external_force.period_s": (1.0, 0.10),
         "external_force.width_s": (0.25, 0.25)}, (11, 12)),
    # this estimation run reaches the voltage limit, so clipping is observable in it
    "saturation": ([Saturation(7.5)], {"saturation.umax_v": (7.5, 0.25)}, (15, 16)),
}


def measure(hidden: list[Effect], seeds: tuple[int, int]) -> tuple[Experiment, Experiment, Model]:
    effs = {e.name: e for e in base()}
    for e in hidden:
        effs[e.name] = e
    umax = effs.pop("saturation").umax_v if "saturation" in effs else 10.0  # type: ignore[attr-defined]
    runs = []
    for seed in seeds:
        t, qg = bang_bang_reference(DURATION_S, seed)
        runs.append(synthesize(t, qg, MASS_KG, list(effs.values()), seed + 100, umax_v=umax))
    return runs[0], runs[1], Model(MASS_KG, effs, umax)


@pytest.mark.parametrize("name", sorted(CASES))
def test_twin_names_the_hidden_effect(name: str) -> None:
    hidden, keys, seeds = CASES[name]
    est, val, true = measure(hidden, seeds)
    ident = identify(est, val)
    found = [s.effect for s in ident.steps]
    assert name in found, f"hidden {name} not named; steps {found}, rejected {ident.rejected}"
    params = ident.final.params()
    for key, (value, tol) in keys.items():
        assert params[key] == pytest.approx(value, rel=tol), (key, params[key], value)
    true_err = errors(true, val)["u"]
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] <= 2.0 * true_err


def test_no_false_positive_on_the_base_plant() -> None:
    """Coulomb + viscous + offset only: nothing beyond those base friction terms is named."""
    est, val, true = measure([], (11, 12))
    ident = identify(est, val)
    assert set(ident.final.names) <= BASE_NAMES
    assert {"coulomb_friction", "force_offset"} <= set(ident.final.names)
    p = ident.final.params()
    assert p["mass_kg"] == pytest.approx(MASS_KG, rel=0.02)
    assert p["coulomb_friction.fc_n"] == pytest.approx(20.0, rel=0.1)
    assert ident.final_validation_relerr is not None
    assert ident.final_validation_relerr["u"] <= 1.2 * errors(true, val)["u"]
