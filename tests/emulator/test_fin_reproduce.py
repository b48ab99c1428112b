"""The fin actuator thesis reproduced on the emulated machine (issue 15; seed-machines.md 2.4-2.6):
drive, CAN bus and master on simulated time, the master's loop in CiA 402 cst (0x6071), both
encoders by PDO (0x6064, 0x60E4:1).

The targets are checked on the rows the reproduction computes; then, with an input changed
(the step, the spring rate, the backlash width, the damping), the results move as the physics
says: the static lost motion of the transmission is solved here independently (virtual work
through the linkage, the coupling's stiffness from its free-free mode), the identified model
scales as B does.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.optimize import brentq
from typer.testing import CliRunner

from cli.reproduce import app
from drives.plant.effects import Backlash, Linkage, Resonance, linkage_travel
from emulator.machine_file import moving_mass_kg, plant_effects
from emulator.reproduce.fin import (
    PUBLISHED,
    STEP_INDEPENDENT,
    WINDOWED,
    controlled_axis,
    default_fin_config,
    fin_rows,
    identify_axis,
    run_step,
)
from emulator.reproduce.rows import rows_json
from master.config import EffectData, MachineConfig

FIN_COUNT_DEG = 360 / 1024
MOTOR_COUNT_DEG = 360 / 1024 / 78


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    """``servonet reproduce fin --json --plot`` at the thesis's 12 deg, the loaded runs 1.2 s
    long (steady after 0.2 s; the thesis's 4 s only lengthen the steady state)."""
    tmp = tmp_path_factory.mktemp("fin")
    out, png = tmp / "r.json", tmp / "r.png"
    res = CliRunner().invoke(app, ["fin", "--json", str(out), "--plot", str(png),
                                   "--loaded-window-s", "1.2"])
    assert res.exit_code == 0, res.output
    assert "state_feedback.k1" in res.output  # the printed table
    return json.loads(out.read_text()), png


@pytest.fixture(scope="module")
def fin(cli_run: tuple[dict[str, Any], Path]) -> dict[str, float]:
    return {r["key"]: r["emulated"] for r in cli_run[0]["rows"]}


def test_cli_writes_the_rows_and_the_plot(cli_run: tuple[dict[str, Any], Path]) -> None:
    doc, png = cli_run
    assert doc["machine"] == "fin_actuator"
    assert [r["key"] for r in doc["rows"]] == list(PUBLISHED)
    for r in doc["rows"]:
        assert {"key", "published", "emulated", "unit"} <= set(r)
        assert isinstance(r["emulated"], float)
        assert r["published"] == PUBLISHED[r["key"]][0] or (
            r["key"] in WINDOWED and r["published"] is None)  # the loaded runs are not 0-4 s
    assert png.stat().st_size > 10_000


def test_identified_plant_is_the_thesis_plant(fin: dict[str, float]) -> None:
    """(3.11) 281.6 / (0.02092 s^2 + s) deg/A, found by a PRBS over the bus and a fit."""
    assert fin["identification.gain_deg_s_a"] == pytest.approx(281.6, rel=0.02)
    assert fin["identification.time_constant_s"] == pytest.approx(0.02092, rel=0.04)
    assert fin["identification.delay_cycles"] == 1  # sent after SYNC k, acts from SYNC k+1
    assert fin["identification.vaf_pct"] > 99.0


def test_gains_are_computed_from_the_poles(fin: dict[str, float]) -> None:
    assert fin["state_feedback.k1"] == pytest.approx(7.3488, abs=5e-5)
    assert fin["state_feedback.k2"] == pytest.approx(0.0321, abs=5e-5)
    assert fin["state_feedback.h"] == pytest.approx(81.8187, abs=1e-3)
    assert 0.0 < fin["pid.derivative_filter_s"] < 1e-4


def test_step_targets_of_table_5_1(fin: dict[str, float]) -> None:
    """State feedback < 1 % overshoot, PID 5-12 %; PID peak current >= 4x; both settle (1 %)
    within 0.08 s."""
    assert fin["state_feedback.overshoot_pct"] < 1.0
    assert 5.0 <= fin["pid.overshoot_pct"] <= 12.0
    assert fin["pid.peak_current_a"] >= 4.0 * fin["state_feedback.peak_current_a"]
    assert fin["pid.peak_current_a"] <= 12.0 + 0.05  # the current limit
    assert fin["pid.settling_s"] < 0.08 and fin["state_feedback.settling_s"] < 0.08
    assert fin["pid.rms_current_a"] > fin["state_feedback.rms_current_a"]


def test_backlash_and_loaded_targets(fin: dict[str, float]) -> None:
    """Fig 5.8: motor-derived 12.04, fin 11.27 deg at 12 deg under 5 N m/deg; the loaded error
    visible without compensation, below one fin count with it (the fin encoder hunts between
    the counts around the reference, reading only whole counts)."""
    assert fin["backlash.motor_side_deg"] == pytest.approx(12.04, abs=0.05)
    assert fin["backlash.fin_side_deg"] == pytest.approx(11.27, abs=0.05)
    assert fin["loaded.uncompensated.steady_state_error_deg"] > 0.5
    assert abs(fin["loaded.compensated.steady_state_error_deg"]) < FIN_COUNT_DEG
    # 60 N m through a ratio of about 76 at 12 deg, 0.1 N m/A: near 7.9 A held
    assert 7.0 < fin["loaded.compensated.rms_current_a"] < 8.5


def test_off_the_thesis_the_step_dependent_rows_have_no_published_figure() -> None:
    """``--step-deg 6`` (or another spring): published null but for the design and the model."""
    emulated = {k: 1.0 for k in PUBLISHED}
    for kw in ({"step_deg": 6.0, "spring_nm_deg": 5.0}, {"step_deg": 12.0, "spring_nm_deg": 2.5}):
        rows = {r.key: r for r in fin_rows(emulated, loaded_window_s=4.0, **kw)}
        for key, (published, _, _) in PUBLISHED.items():
            kept = key.startswith(STEP_INDEPENDENT)
            assert rows[key].published == (published if kept else None), key
        assert rows["state_feedback.k1"].published == 7.3488
        assert rows["backlash.fin_side_deg"].published is None
    thesis = {r.key: r for r in fin_rows(emulated, step_deg=12.0, spring_nm_deg=5.0,
                                         loaded_window_s=4.0)}
    assert thesis["loaded.compensated.rms_current_a"].published == 5.0903
    assert rows_json("fin_actuator", list(thesis.values()))["rows"][0]["key"] == "identification.gain_deg_s_a"


# --- the physics moves the results ----------------------------------------------------------
def _with_effect(config: MachineConfig, name: str, **params: float) -> MachineConfig:
    axis = controlled_axis(config)
    effects = tuple(EffectData(e.name, {**e.params, **params}, e.index) if e.name == name else e
                    for e in axis.plant.effects)
    new_axis = dataclasses.replace(axis, plant=dataclasses.replace(axis.plant, effects=effects))
    return dataclasses.replace(config, axes=(new_axis,))


def _static_fin_deg(config: MachineConfig, motor_deg: float, spring_nm_deg: float) -> float:
    """The fin's angle where the motor-derived angle is held at ``motor_deg`` against the
    spring, from statics: the coupling stretched by the half gap and F/k, F the spring's
    torque through the arm's slope (rho F = k_s q)."""
    axis = controlled_axis(config)
    fx = plant_effects(axis)
    link = next(e for e in fx if isinstance(e, Linkage))
    res = next(e for e in fx if isinstance(e, Resonance))
    gap = next((e.gap_m for e in fx if isinstance(e, Backlash)), 0.0)
    m = moving_mass_kg(axis)
    k = (2 * math.pi * res.frequency_hz) ** 2 * m * res.load_mass_fraction * (1 - res.load_mass_fraction)
    k_s = spring_nm_deg * (180 / math.pi) / link.arm_m**2
    q_motor = math.radians(motor_deg) * link.arm_m

    def lost(q: float) -> float:
        x, rho = linkage_travel(q, link.arm_m, link.pivot_distance_m)
        return x + 0.5 * gap + k_s * q / rho / k - q_motor

    return math.degrees(brentq(lost, 0.0, q_motor) / link.arm_m)


@pytest.mark.parametrize(("step_deg", "spring_nm_deg", "gap_deg"), [
    (12.0, 5.0, 0.5),  # the thesis's case
    (6.0, 5.0, 0.5),  # half the step: half the spring torque
    (12.0, 2.5, 0.5),  # half the spring rate
    (12.0, 5.0, 1.5),  # three times the backlash
])
def test_fin_side_reading_follows_the_statics(step_deg: float, spring_nm_deg: float,
                                              gap_deg: float) -> None:
    config = default_fin_config()
    arm = next(e for e in plant_effects(controlled_axis(config)) if isinstance(e, Linkage)).arm_m
    config = _with_effect(config, "backlash", gap_m=math.radians(gap_deg) * arm)
    run = run_step(config, step_deg, 0.35, spring_nm_deg=spring_nm_deg)
    assert run.at(0.35, run.motor_deg) == pytest.approx(step_deg, abs=MOTOR_COUNT_DEG)
    # the loop holds the motor-derived angle on the step, hunting between the two motor counts
    # around it (so the motor stays within 1.5 counts of it); the fin sits where statics put it
    # for that motor position (the hunt's own motion, a few 1e-4 deg, aside)
    assert run.motor_truth_deg == pytest.approx(step_deg, abs=1.5 * MOTOR_COUNT_DEG)
    assert run.fin_truth_deg == pytest.approx(
        _static_fin_deg(config, run.motor_truth_deg, spring_nm_deg), abs=2e-3)
    expected = _static_fin_deg(config, step_deg, spring_nm_deg)
    reading = run.at(0.35, run.fin_deg)
    assert abs(reading - expected) <= 0.5 * FIN_COUNT_DEG + 0.01  # the encoder's nearest count
    # 0x60E4:1 carries whole fin counts (78 motor counts each)
    np.testing.assert_allclose(run.fin_deg / FIN_COUNT_DEG, np.round(run.fin_deg / FIN_COUNT_DEG),
                               atol=1e-9)
    # the lost motion: the half gap plus a deflection that grows with the spring's torque
    assert step_deg - expected > 0.5 * gap_deg


def test_identified_model_scales_with_the_damping(fin: dict[str, float]) -> None:
    """Half again the viscous friction (both sides): the gain N K_t / B and the time constant
    J / B both fall by 1.5 from what the thesis's plant identifies as."""
    heavy = default_fin_config()
    for name in ("viscous_friction", "motor_viscous_friction"):
        effect = controlled_axis(heavy).plant.effect(name)
        assert effect is not None
        heavy = _with_effect(heavy, name, fv_n_s_m=1.5 * effect.params["fv_n_s_m"])
    b, _ = identify_axis(heavy)
    assert fin["identification.gain_deg_s_a"] / b.gain_per_s_a == pytest.approx(1.5, rel=0.03)
    assert fin["identification.time_constant_s"] / b.time_constant_s == pytest.approx(1.5, rel=0.05)


def test_cli_refuses_a_bad_machine_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[axes.A]\nnode_id = 1\nmode = "cst"\n')
    res = CliRunner().invoke(app, ["fin", "--config", str(bad)])
    assert res.exit_code == 2
    assert "axes.A" in res.output
