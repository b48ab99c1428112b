"""``servonet tune relay`` (cli/tune.py; issue 17 method 1): the book's two-channel relay
experiments over the CAN bus on simulated time, the relay in the master on the torque
set-point (0x6071), the positions by PDO (0x6064), on the default gantry's Y axis alone."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from cli.tune import app
from emulator.machine_file import default_machine, moving_mass_kg, plant_effects

GANTRY = Path(str(resources.files("master.machines").joinpath("default_gantry.toml")))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("tune") / "r.json"
    res = CliRunner().invoke(app, ["relay", "--config", str(GANTRY), "--axis", "Y",
                                   "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "mass_kg" in res.output
    doc: dict[str, Any] = json.loads(out.read_text())
    return doc


def test_relay_over_the_bus_finds_the_y_axis(tuned: dict[str, Any]) -> None:
    """Issue 17: mass, Coulomb and viscous friction within 20 % of the machine file's (the
    moving mass is the slider's 5 kg and the motor's 4.7 kg reflected through the screw)."""
    y = default_machine().axis("Y")
    effects = {e.name: e.params() for e in plant_effects(y)}
    assert tuned["mass_kg"] == pytest.approx(moving_mass_kg(y), rel=0.2)
    assert tuned["coulomb_n"] == pytest.approx(effects["coulomb_friction"]["fc_n"], rel=0.2)
    assert tuned["viscous_n_s_m"] == pytest.approx(effects["viscous_friction"]["fv_n_s_m"], rel=0.2)


def test_json_has_the_model_in_command_units_and_the_gains(tuned: dict[str, Any]) -> None:
    """tp_s, kp, f1, f2 in A (the cst command), consistent with the mechanics: f1 times the
    force per ampere is coulomb_n; Tp = b Kp; the gains are a PID and the friction feed-forward."""
    for key in ("tp_s", "kp", "f1", "f2", "gains"):
        assert key in tuned
    assert tuned["f1"] * tuned["force_per_a_n"] == pytest.approx(tuned["coulomb_n"])
    assert tuned["tp_s"] == pytest.approx(tuned["b_a_s2_m"] * tuned["kp"])
    g = tuned["gains"]
    assert g["kp_a_per_m"] > 0 and g["ki_a_per_m_s"] > 0 and g["kd_a_s_per_m"] > 0
    assert g["friction_feedforward"]["coulomb_a"] == tuned["f1"]
    # two limit cycles, the second (lower h2) faster and smaller
    c1, c2 = tuned["cycles"]
    assert c2["omega_rad_s"] > c1["omega_rad_s"] and c2["amplitude_m"] < c1["amplitude_m"]


def test_bad_axis_and_heights_are_refused_naming_them() -> None:
    res = CliRunner().invoke(app, ["relay", "--config", str(GANTRY), "--axis", "Z"])
    assert res.exit_code == 2 and "axes" in res.output and "'Z'" in res.output
    res = CliRunner().invoke(app, ["relay", "--config", str(GANTRY), "--axis", "Y",
                                   "--heights", "0.1,0.2"])
    assert res.exit_code == 2 and "--heights" in res.output
