"""``[axes.X.learning]``: per-axis learning settings in the machine file, and the convergence
norm checked at the other load masses the motion meets (issue 16; seed-machines.md 3.2: the L
built on the stretched arm diverges on the folded one between 9 and 35 Hz unless Q cuts at 9 Hz).
"""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from cli.app import app
from emulator.machine_file import load_machine, parse_machine
from master.config import ConfigError
from master.learning import (
    AxisLearning,
    ConvergenceError,
    LearningSettings,
    ProcessSensitivity,
    settings_for,
    with_load_mass,
)

SCARA = Path(str(resources.files("master.machines").joinpath("scara.toml")))
#: joint 1 fully folded: Ia - 2 Ib (scara.toml's header: Ia 1.9283, Ib 0.6737 kg m^2)
FOLDED_KG_M2 = 1.9283 - 2 * 0.6737


def _scara_data() -> dict[str, Any]:
    with SCARA.open("rb") as fh:
        return tomllib.load(fh)


def test_the_scara_file_gives_joint_1_its_settings_and_the_folded_pose() -> None:
    j1 = load_machine(SCARA).axes[0]
    assert j1.learning.check_load_mass_kg == (pytest.approx(FOLDED_KG_M2, abs=1e-3),)
    assert j1.learning.learning_factor == 0.5
    s = settings_for(j1)  # the file's factor, the learning's defaults for Q
    assert (s.q_cutoff_hz, s.q_order, s.learning_factor) == (400.0, 2, 0.5)
    s = settings_for(j1, q_cutoff_hz=9.0, q_order=7)  # the command's options win (the report's Q)
    assert (s.q_cutoff_hz, s.q_order, s.learning_factor) == (9.0, 7, 0.5)


def test_another_load_mass_keeps_the_gear_and_the_motor() -> None:
    """A two-mass joint at another pose: k and the motor side stay, the free-free mode moves as
    sqrt(k / mu) and the anti-resonance as sqrt(k / J_load)."""
    j1 = load_machine(SCARA).axes[0]
    folded = with_load_mass(j1, FOLDED_KG_M2)

    def parts(axis: Any) -> tuple[float, float, float]:
        res = axis.plant.effect("resonance").params
        moving = axis.feedforward.mass_kg
        jl = res["load_mass_fraction"] * moving
        jm = moving - jl
        k = (2 * math.pi * res["frequency_hz"]) ** 2 * jm * jl / moving
        return k, jm, jl

    k0, jm0, jl0 = parts(j1)
    k1, jm1, jl1 = parts(folded)
    assert jl0 == pytest.approx(3.2758, rel=1e-3) and jl1 == pytest.approx(FOLDED_KG_M2)
    assert k1 == pytest.approx(k0) and jm1 == pytest.approx(jm0)
    # the anti-resonance (motor clamped) climbs with the lighter load: 12 Hz stretched
    anti = [math.sqrt(k / jl) / (2 * math.pi) for k, jl in ((k0, jl0), (k1, jl1))]
    assert anti[0] == pytest.approx(12.0, rel=0.02)
    assert anti[1] == pytest.approx(anti[0] * math.sqrt(jl0 / jl1))


def test_the_norm_is_the_worst_over_the_poses_and_refuses_the_full_factor() -> None:
    """With a 400 Hz Q and a learning factor of 1 the stretched-pose L is fine on the stretched
    arm and diverges on the folded one, near joint 1's mode (3.2); a factor of 0.5 converges
    on both."""
    config = load_machine(SCARA)
    j1 = config.axes[0]
    stretched = ProcessSensitivity.from_axis(j1, config.cycle_s)
    folded = ProcessSensitivity.from_axis(with_load_mass(j1, FOLDED_KG_M2), config.cycle_s)
    alone = AxisLearning("J1", stretched, LearningSettings(400.0, 2, 1.0))
    assert alone.convergence_norm()[0] < 1.0
    both = AxisLearning("J1", stretched, LearningSettings(400.0, 2, 1.0), check_models=[stretched, folded])
    norm, at_hz = both.convergence_norm()
    assert norm > 1.5 and 5.0 < at_hz < 30.0
    with pytest.raises(ConvergenceError, match="J1"):
        both.check()
    half = AxisLearning("J1", stretched, LearningSettings(400.0, 2, 0.5), check_models=[stretched, folded])
    assert half.check() < 1.0


def test_the_command_refuses_the_full_factor_on_the_scara() -> None:
    """The file's factor of 0.5 converges on both poses; a factor of 1 with the same wide Q
    diverges on the folded arm and is refused before the machine moves, naming joint 1."""
    res = CliRunner().invoke(app, ["learn", "--config", str(SCARA), "--trials", "1",
                                   "--learning-factor", "1"])
    assert res.exit_code == 2
    assert "J1" in res.output and "convergence norm" in res.output


@pytest.mark.parametrize(("key", "value", "message"), [
    ("q_cutoff_hz", 600.0, "Nyquist"),
    ("q_order", 0, "q_order"),
    ("learning_factor", -1.0, "positive"),
    ("check_load_mass_kg", [0.5, -1.0], "check_load_mass_kg[1]"),
    ("check_load_mass_kg", 0.5, "list"),
    ("q_cutof_hz", 9.0, "q_cutof_hz"),
])
def test_bad_learning_keys_are_refused_naming_the_key(key: str, value: Any, message: str) -> None:
    data = copy.deepcopy(_scara_data())
    data["axes"]["J1"]["learning"] = {key: value}
    with pytest.raises(ConfigError) as err:
        parse_machine(data, str(SCARA))
    assert "axes.J1.learning" in str(err.value) and message in str(err.value)
