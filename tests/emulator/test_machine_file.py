"""The hardware of a machine file against the drive: loops, motor, plant effects, and the
feed-forward's model completed from the plant where the file leaves it out."""

from __future__ import annotations

import math
import tomllib
from typing import Any

import pytest

from drives.axis_sim import LoopConfig
from drives.plant.effects import Cogging, CoulombFriction, ViscousFriction
from drives.plant.motor import RotaryMotor
from emulator.machine_file import (
    default_machine,
    drive_loops,
    drive_motor,
    emulated,
    moving_mass_kg,
    parse_machine,
    plant_effects,
)
from master.config import ConfigError, default_config, default_config_path, parse_config, replace_in
from master.load_model import Cogging as CoggingModel


def _data() -> dict[str, Any]:
    with default_config_path().open("rb") as fh:
        return tomllib.load(fh)


def test_the_shipped_gantry_builds_the_drives_objects() -> None:
    cfg = default_machine()
    x1 = cfg.axis("X1")
    motor = drive_motor(x1)
    assert isinstance(motor, RotaryMotor)
    assert motor.lead_m == pytest.approx(0.010)  # from the scaling's feed 0x6092
    assert motor.gear_ratio == 1.0
    effects = plant_effects(x1)
    assert [type(e) for e in effects] == [CoulombFriction, ViscousFriction, Cogging]
    assert effects[2] == Cogging(amplitude_n=1.5, period_m=0.0025, phase_rad=0.0)
    loops = drive_loops(cfg.axis("Y"), cfg.cycle_s)
    assert isinstance(loops, LoopConfig)
    assert (loops.position_bandwidth_hz, loops.velocity_bandwidth_hz) == (25.0, 120.0)
    assert loops.current_rate_hz == 16_000.0  # left out of the file: the drive's default
    assert loops.position_kp_1_s is None  # designed by the drive from the bandwidth


def test_a_model_left_out_is_the_plants_truth() -> None:
    """Perfect identification: the moving mass (load + reflected rotor, J (2 pi / lead)^2) and
    the plant's load forces, every parameter as the plant has it, in the master's terms."""
    x1 = default_machine().axis("X1")
    ff = x1.feedforward
    reflected = 0.25e-4 * (2 * math.pi / 0.010) ** 2
    assert ff.mass_kg == pytest.approx(22.5 + reflected)
    assert ff.mass_kg == moving_mass_kg(x1)
    assert ff.effects is not None
    assert [(m.name, m.params()) for m in ff.effects] == [
        (e.name, e.params()) for e in plant_effects(x1)]
    assert isinstance(ff.effects[2], CoggingModel)  # the master's own object, not the plant's


def test_a_model_in_the_file_is_kept() -> None:
    data = replace_in(_data(), "axes.X1.feedforward.mass_kg", 30.0)
    data = replace_in(data, "axes.X1.feedforward.effects", {"cogging": {"amplitude_n": 2.0}})
    ff = parse_machine(data).axis("X1").feedforward
    assert ff.mass_kg == 30.0
    assert ff.effects is not None and [m.params() for m in ff.effects] == [
        {"amplitude_n": 2.0, "period_m": 0.01, "phase_rad": 0.0}]


def test_emulated_is_idempotent() -> None:
    once = emulated(default_config())
    assert emulated(once) == once


BAD_HARDWARE = [
    ("axes.X1.loops.position_bandwidth_hz", 200.0, r"^axes\.X1\.loops\.position_bandwidth_hz: 200 Hz must be below velocity_bandwidth_hz"),
    ("axes.X1.loops.velocity_rate_hz", 3000.0, r"^axes\.X1\.loops\.velocity_rate_hz: 3000 Hz does not divide current_rate_hz"),
    ("axes.X1.loops.position_rate_hz", 500.0, r"^axes\.X1\.loops\.position_rate_hz: 500 Hz is slower than the bus cycle"),
    ("axes.X1.loops.current_bandwidth_hz", 9000.0, r"^axes\.X1\.loops\.current_bandwidth_hz: 9000 Hz is not below half the loop rate"),
    ("axes.X1.loops.position_kp_1_s", -1.0, r"^axes\.X1\.loops\.position_kp_1_s: -1 must be positive"),
    ("axes.X1.loops.position_bandwith_hz", 20.0, r"^axes\.X1\.loops\.position_bandwith_hz: unknown key \(did you mean position_bandwidth_hz\?\)"),
    ("axes.X1.motor.resistance_ohm", -1.0, r"^axes\.X1\.motor\.resistance_ohm: RotaryMotor\.resistance_ohm must be positive"),
    ("axes.X1.motor.torque_constant", 0.6, r"^axes\.X1\.motor\.torque_constant: unknown key \(did you mean torque_constant_nm_a\?\)"),
    ("axes.X1.plant.effects.colomb_friction", {"fc_n": 1.0}, r"^axes\.X1\.plant\.effects\.colomb_friction: unknown effect \(did you mean coulomb_friction\?\)"),
    ("axes.X1.plant.effects.coulomb_friction", {"fc": 1.0}, r"^axes\.X1\.plant\.effects\.coulomb_friction\.fc: unknown key \(did you mean fc_n\?\)"),
    ("axes.X1.plant.effects.coulomb_friction", {"fc_n": -1.0}, r"^axes\.X1\.plant\.effects\.coulomb_friction\.fc_n: -1 must not be negative"),
    ("axes.X1.plant.effects.cogging", {"amplitude_n": -1.0, "period_m": 0.0}, r"^axes\.X1\.plant\.effects\.cogging\.period_m: 0 must be positive"),
    ("axes.X1.plant.effects.cogging", [{"amplitude_n": 1.0}, {"amplitude_n": 2.0}], r"^axes\.X1\.plant\.effects\.cogging: the drive plant models one cogging harmonic"),
    ("axes.X1.plant.effects.resonance", [{"frequency_hz": 9.0}], r"^axes\.X1\.plant\.effects\.resonance: only cogging may list several harmonics"),
    ("axes.X1.plant.effects.backlash", {"load_mass_fraction": 1.0}, r"^axes\.X1\.plant\.effects\.backlash\.load_mass_fraction: 1 is outside the open interval 0\.\.1"),
]


@pytest.mark.parametrize(("key", "value", "message"), BAD_HARDWARE,
                         ids=[c[0] + "=" + repr(c[1])[:20] for c in BAD_HARDWARE])
def test_bad_hardware_is_refused_at_load_naming_its_key(key: str, value: Any, message: str) -> None:
    data = replace_in(_data(), key, value)
    parse_config(data, "test.toml")  # the master's schema takes it as data
    with pytest.raises(ConfigError, match=message) as info:
        parse_machine(data, "test.toml")
    assert info.value.source == "test.toml" and "(in test.toml)" in str(info.value)


def test_a_linear_motor_takes_its_own_parameters() -> None:
    data = replace_in(_data(), "axes.Y.motor", {"kind": "linear", "forcer_mass_kg": 3.0})
    cfg = parse_machine(data)
    y = cfg.axis("Y")
    assert drive_motor(y).reflected_mass_kg == 3.0
    assert y.feedforward.mass_kg == 5.0 + 3.0
    with pytest.raises(ConfigError, match=r"^axes\.Y\.motor\.rotor_inertia_kg_m2: unknown key"):
        parse_machine(replace_in(data, "axes.Y.motor.rotor_inertia_kg_m2", 1e-5))
