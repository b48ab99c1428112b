"""The twin on the real EMPS recordings (Janot, Gautier, Brunot 2019), against the published figures.

The recordings ship with the repository in ``data/emps`` (``twin.datasets.EMPS_DIR``).
Published anchors (README of the data set): IDIM-LS M = 95.1089 kg, Fv = 203.5034 N s/m,
Fc = 20.3935 N, offset = -3.1648 N; closed-loop simulation errors on the validation set
position 0.0080 %, velocity 0.479 %, acceleration 19.8 %, force 8.94 %.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from twin.datasets import EMPS_DIR, Experiment, load
from twin.diagnose import Identification, identify
from twin.fit import replay
from twin.replay import clear_replay_cache, initial_state, simulate_batch_u, simulate_flat

DATA = EMPS_DIR
PUBLISHED_VALIDATION = {"q": 0.0080, "v": 0.479, "a": 19.8, "u": 8.94}


@pytest.fixture(scope="module")
def estimation() -> Experiment:
    return load(DATA / "DATA_EMPS.mat")


@pytest.fixture(scope="module")
def validation() -> Experiment:
    return load(DATA / "DATA_EMPS_PULSES.mat")


@pytest.fixture(scope="module")
def validated(estimation: Experiment, validation: Experiment) -> Identification:
    return identify(estimation, validation)


@pytest.fixture(scope="module")
def hidden_pulses(validation: Experiment) -> Identification:
    return identify(validation.without_known_disturbance())


def test_emps_layout_is_read(estimation: Experiment, validation: Experiment) -> None:
    assert estimation.n == validation.n == 24841
    assert estimation.ts == pytest.approx(1e-3, rel=1e-4)
    assert estimation.kp == pytest.approx(160.18) and estimation.kv == pytest.approx(243.45)
    assert estimation.gtau == pytest.approx(35.15, rel=1e-3)
    assert estimation.known_v is None
    assert validation.known_v is not None and validation.known_v.max() == 5


def test_emps_estimation_finds_coulomb_and_offset_near_idim_ls(validated: Identification) -> None:
    """From DATA_EMPS.mat alone (the estimation set), Coulomb then the offset are named."""
    found = [s.effect for s in validated.steps]
    assert found[:2] == ["coulomb_friction", "force_offset"]
    p = validated.steps[1].model.params()  # the symmetric rigid model, as published
    assert p["mass_kg"] == pytest.approx(95.1089, rel=0.02)
    assert p["viscous_friction.fv_n_s_m"] == pytest.approx(203.5034, rel=0.05)
    assert p["coulomb_friction.fc_n"] == pytest.approx(20.3935, rel=0.1)
    assert p["force_offset.offset_n"] == pytest.approx(-3.1648, rel=0.25)
    # the IDIM-LS of the same structure reproduces the published estimates closely
    idim = validated.steps[1].idim_values
    assert idim["mass_kg"] == pytest.approx(95.1089, rel=0.005)
    assert idim["viscous_friction.fv_n_s_m"] == pytest.approx(203.5034, rel=0.01)
    assert idim["coulomb_friction.fc_n"] == pytest.approx(20.3935, rel=0.02)
    assert idim["force_offset.offset_n"] == pytest.approx(-3.1648, rel=0.05)
    assert all(v > 0 for v in validated.steps[1].idim_std.values())


def test_emps_validation_beats_the_published_simulation(validated: Identification) -> None:
    """Validated on DATA_EMPS_PULSES.mat with the pulses as a known input; issue 14 item 3
    asks for force (voltage) below 4.0 % and acceleration below 6 % there."""
    v = validated.final_validation_relerr
    assert v is not None
    for key, published in PUBLISHED_VALIDATION.items():
        assert v[key] < published, (key, v[key], published)
    assert v["u"] < 4.0 and v["a"] < 6.0, v


def test_emps_dry_friction_rises_with_speed(validated: Identification) -> None:
    """The screw's dry friction is lower at low sliding speed than at speed: the Stribeck law
    with a negative excess (Fs < Fc), earned on the estimation run alone. A free
    piecewise-linear friction curve fitted by IDIM-LS on DATA_EMPS.mat shows the same: about
    17 N at 2-5 mm/s, 20-22 N at 10 mm/s, before the viscous rise."""
    step = next(s for s in validated.steps if s.effect == "stribeck_friction")
    assert step.relerr_after["u"] < 0.95 * step.relerr_before["u"]
    p = validated.final.params()
    assert "stribeck_friction" in validated.final.names
    assert p["stribeck_friction.dfs_n"] < 0
    fs = p["coulomb_friction.fc_n"] + p["stribeck_friction.dfs_n"]
    assert 0 < fs < p["coulomb_friction.fc_n"]
    assert 1e-3 < p["stribeck_friction.vs_m_s"] < 0.1


def test_emps_replay_starts_in_the_recorded_motion(validated: Identification,
                                                   estimation: Experiment) -> None:
    """DATA_EMPS.mat starts in motion, accelerating: the replay's initial state comes from the
    record (a quadratic through its first samples), so its first voltage is the recorded
    one. With the mean velocity of the first samples the replay began 0.57 V off and rang for
    40 ms. Cross-check without the quadratic: the controller law (README: v = kp*kv*(qg - qm)
    - kv*dq_f) inverted at k = 1 gives the reading before the record, hence the velocity."""
    sim = replay(validated.final, estimation)
    assert abs(estimation.vir[0] - sim.u[0]) < 0.05
    e = estimation
    b = e.kv / (2 * e.ts)
    qm_before = e.qm[1] - (e.kp * e.kv * (e.qg[1] - e.qm[1]) - e.vir[1]) / b
    v_law = (e.qm[1] - qm_before) / (2 * e.ts)
    _, v0, _, _ = initial_state(e)
    assert v0 == pytest.approx(v_law, rel=0.03)
    assert v_law < 0.85 * (e.qm[4] - e.qm[0]) / (4 * e.ts)  # the mean speed is well above it


def test_emps_replays_kept_are_the_replays(validated: Identification,
                                           estimation: Experiment) -> None:
    """A replay asked for again comes from memory: the same arrays, read-only, the batch's
    rows the single replays; a record with another reference is another replay."""
    p = validated.final.flat()
    clear_replay_cache()
    a = simulate_flat(estimation, p)
    b = simulate_flat(estimation, p)
    np.testing.assert_array_equal(a.u, b.u)
    assert not b.u.flags.writeable
    p2 = p.copy()
    p2[0] *= 1.01
    batch = simulate_batch_u(estimation, np.array([p2, p]))
    np.testing.assert_array_equal(batch[1], a.u)
    np.testing.assert_array_equal(batch[0], simulate_flat(estimation, p2).u)
    moved = replace(estimation, qg=estimation.qg + 1e-4)
    assert not np.allclose(simulate_flat(moved, p).u, a.u)


def test_emps_asymmetric_friction_is_reported(validated: Identification) -> None:
    """The authors report asymmetric friction (screw fatigue): Fv+ < Fv-."""
    assert "asymmetric_friction" in validated.final.names
    assert validated.final.params()["asymmetric_friction.dfv_n_s_m"] < 0


def test_emps_hidden_pulses_are_named_external_force(hidden_pulses: Identification) -> None:
    """pulses_N removed: 5 V for 0.5 s every second, on the drive output (about 176 N)."""
    assert "external_force" in [s.effect for s in hidden_pulses.steps]
    p = hidden_pulses.final.params()
    assert p["external_force.period_s"] == pytest.approx(1.0, rel=0.02)
    assert p["external_force.width_s"] == pytest.approx(0.5, rel=0.05)
    assert p["external_force.amplitude_n"] == pytest.approx(5.0 * 35.15, rel=0.1)
    assert p["external_force.at_drive"] == 1.0


@pytest.fixture(scope="module")
def pulses_unknown(estimation: Experiment, validation: Experiment) -> Identification:
    """What a user does: fit on the normal run, check on the pulse run without ``pulses_N``."""
    return identify(estimation, validation.without_known_disturbance())


def test_emps_validation_only_pulses_are_a_finding_not_a_cause(
        validated: Identification, pulses_unknown: Identification) -> None:
    """Issue 14: the pulses only the validation run has are reported as a validation finding
    (external force, ~176 N for 0.5 s every 1 s, injected at the drive) and the estimation
    model is the one the run with the pulses known gives: nothing bent to absorb them."""
    findings = {f.effect: f for f in pulses_unknown.validation_findings}
    assert set(findings) == {"external_force"}
    p = findings["external_force"].params
    assert p["external_force.amplitude_n"] == pytest.approx(5.0 * 35.15, rel=0.03)
    assert p["external_force.width_s"] == pytest.approx(0.5, abs=0.002)
    assert p["external_force.period_s"] == pytest.approx(1.0, abs=0.001)
    assert p["external_force.at_drive"] == 1.0
    f = findings["external_force"]
    assert f.validation_relerr_with["u"] < 0.3 * f.validation_relerr_without["u"]
    assert pulses_unknown.final.names == validated.final.names
    assert not {"external_force", "cogging", "backlash", "resonance"} & set(pulses_unknown.final.names)
    for key, value in validated.final.params().items():
        assert pulses_unknown.final.params()[key] == pytest.approx(value, rel=0.01, abs=1e-3), key


def test_emps_cogging_does_not_carry_over(validated: Identification) -> None:
    """The estimation run shows a force periodic in position (one motor revolution, 2.5 mm),
    but with another phase on the validation run: the backward check takes it out."""
    assert "cogging" in [s.effect for s in validated.steps]
    assert "validation run" in dict(validated.removed)["cogging"]
    assert "cogging" not in validated.final.names
