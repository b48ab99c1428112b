"""drives/plant/up_axis.py: the Z slide, the base on its isolation, the X slide on its guide
(seed-machines.md 4.1, 4.2 (3)-(4), 4.5): quasi-static guide deflection m_x a / k_g, cancelled
by Q_ff = -z''_set P; momentum: the motors' force reacts on the base; the machine file's keys
checked by name."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from drives.plant.up_axis import S_B, S_QA, S_QZ, S_Y, UpAxisMechanics, discretise
from emulator.machine_file import parse_machine
from emulator.reproduce.up_axis import up_axis
from master.config import ConfigError

FILE = Path(str(resources.files("master.machines").joinpath("up_axis.toml")))


def _steady_acceleration(ff: bool) -> tuple[float, float]:
    """qz and qa after 0.2 s of a constant 1 m/s^2 relative acceleration, forced on Z as the
    force that makes it (the base held still by a huge mass: the guide alone)."""
    # no air-film shear: the force then keeps the acceleration constant
    p = dataclasses.replace(up_axis().params.with_base(mass_kg=1e9), z_viscous_n_s_m=0.0)
    mech = UpAxisMechanics(p, 62.5e-6)
    a = 1.0
    force = p.moving_mass_kg * a
    q_z, q_a = (-a * p.guide.p_zz_kg, -a * p.guide.p_za_kg_m) if ff else (0.0, 0.0)
    for _ in range(round(0.2 / 62.5e-6)):
        mech.step(force, q_z, q_a)
    return mech.qz_m, mech.qa_rad


def test_guide_deflects_by_m_over_k_without_feed_forward() -> None:
    g = up_axis().params.guide
    qz, qa = _steady_acceleration(ff=False)
    k_g = g.slide_mass_kg * (2 * math.pi * g.frequency_hz) ** 2
    assert qz == pytest.approx(g.slide_mass_kg * 1.0 / k_g, rel=0.02)
    k_a = g.roll_inertia_kg_m2 * (2 * math.pi * g.roll_frequency_hz) ** 2
    assert qa == pytest.approx(g.p_za_kg_m / k_a, rel=0.02)


def test_feed_forward_with_the_slide_mass_cancels_it() -> None:
    qz0, qa0 = _steady_acceleration(ff=False)
    qz, qa = _steady_acceleration(ff=True)
    assert abs(qz) < 1e-3 * abs(qz0)
    assert abs(qa) < 1e-3 * abs(qa0)


def test_motor_reaction_pushes_the_base() -> None:
    """A force on Z pushes the base the other way; the machine's momentum is the external
    impulse's (none: it stays zero; the isolation made soft so that it adds none in 2.5 ms)."""
    p = up_axis().params.with_base(frequency_hz=1e-3, damping_ratio=0.0)
    mech = UpAxisMechanics(p, 62.5e-6)
    for _ in range(40):
        mech.step(100.0)
    x = mech.x
    v_y, v_b, v_qz = x[4 + S_Y], x[4 + S_B], x[4 + S_QZ]
    v_z = v_y + v_b
    momentum = p.base.mass_kg * v_b + p.z_mass_kg * v_z + p.guide.slide_mass_kg * (v_z - v_qz)
    assert v_b < 0.0 < v_y
    assert abs(momentum) < 1e-6 * p.moving_mass_kg * abs(v_z)
    assert x[S_QA] != 0.0


def test_exact_discretisation_does_not_depend_on_the_step() -> None:
    p = up_axis().params
    a, b = p.state_space()
    ad1, bd1 = discretise(a, b, 62.5e-6)
    ad2, bd2 = discretise(a, b, 31.25e-6)
    assert np.allclose(ad2 @ ad2, ad1, atol=1e-12)
    assert np.allclose(ad2 @ bd2 + bd2, bd1, atol=1e-15)


def _file_with(edit: str, old: str) -> dict[str, object]:
    text = FILE.read_text()
    assert old in text
    return tomllib.loads(text.replace(old, edit))


def test_machine_file_names_a_bad_guide_key() -> None:
    data = _file_with("magnetic_guide = { slide_mas_kg = 46.0,", "magnetic_guide = { slide_mass_kg = 46.0,")
    with pytest.raises(ConfigError, match=r"axes\.Z\.plant\.effects\.magnetic_guide\.slide_mas_kg"):
        parse_machine(data, "bad.toml")


def test_machine_file_names_a_bad_base_value() -> None:
    data = _file_with("damping_ratio = -0.03 }", "damping_ratio = 0.03 }")
    with pytest.raises(ConfigError, match=r"machine_base\.damping_ratio"):
        parse_machine(data, "bad.toml")


def test_machine_file_needs_both_parts() -> None:
    text = FILE.read_text()
    data = tomllib.loads("\n".join(ln for ln in text.splitlines()
                                   if not ln.startswith("machine_base")))
    with pytest.raises(ConfigError, match=r"axes\.Z\.plant\.effects\.machine_base"):
        parse_machine(data, "bad.toml")


def test_16_khz_cycle_only_on_ethercat() -> None:
    """EtherCAT's DC cycle is in ns (0x1C32:02): 62.5 us is accepted there; CANopen's 0x1006 holds
    whole microseconds and the CAN bus is not that fast: refused, naming cycle_s."""
    data = tomllib.loads(FILE.read_text())
    assert parse_machine(data, "up.toml").cycle_s == pytest.approx(62.5e-6)
    data["bus"] = {"kind": "can", "interface": "virtual", "channel": "servonet", "bitrate": 1_000_000}
    with pytest.raises(ConfigError, match="cycle_s"):
        parse_machine(data, "up_can.toml")
    data = tomllib.loads(FILE.read_text())
    data["cycle_s"] = 62.5e-6 + 1e-10
    with pytest.raises(ConfigError, match="cycle_s.*nanoseconds"):
        parse_machine(data, "up_frac.toml")
