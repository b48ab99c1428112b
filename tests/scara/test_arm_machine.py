"""The SCARA's arm: its machine-file keys (emulator/machine_file.py ``machine_arm``) and its mechanics'
closed forms (drives/plant/arm.py; issue 16, "the machine"; seed-machines.md 3.1, 3.5).

- ``arm_link``, ``column``, ``gear_error`` in ``[axes.X.plant.effects]``: bad values are refused
  at load with an error naming the key, as every other hardware key (issue 16: "Bad input gets
  a clear error naming the key");
- the compiled mass matrix is the planar two-link arm's textbook one, ``M00 = Ia + 2 Ib cos
  theta2`` (the file header's joint-1 load inertia), derived here by hand;
- without damping or friction the coupled arm keeps its energy (the centripetal/Coriolis terms
  are right: a wrong sign or factor pumps or drains energy at every step).
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drives.axis_sim import AxisCommand, LoopMode
from drives.machine_sim import ArmSim
from drives.node import DriveNode
from drives.plant import arm as A
from drives.plant import kernel as K
from emulator.build import build_drives
from emulator.machine_file import parse_machine
from emulator.scara_bus import scara_config
from master.config import ConfigError, replace_in


def _arm(drives: dict[str, DriveNode]) -> ArmSim:
    link = drives["J1"].machine
    assert link is not None and isinstance(link.sim, ArmSim)
    return link.sim



def _data() -> dict[str, Any]:
    path = Path(str(resources.files("master.machines").joinpath("scara.toml")))
    with path.open("rb") as fh:
        return tomllib.load(fh)


def _effects(axis: str = "J1") -> dict[str, Any]:
    return dict(_data()["axes"][axis]["plant"]["effects"])


@pytest.mark.parametrize(("key", "value", "message"), [
    ("axes.J1.plant.effects.arm_link", {**_effects()["arm_link"], "lenght_m": 0.3},
     r"^axes\.J1\.plant\.effects\.arm_link\.lenght_m: unknown key \(did you mean length_m\?\)"),
    ("axes.J1.plant.effects.arm_link", {"length_m": 0.35, "mass_kg": 8.0, "inertia_kg_m2": 0.08},
     r"^axes\.J1\.plant\.effects\.arm_link\.centre_of_mass_m: missing"),
    ("axes.J2.plant.effects.arm_link", {**_effects("J2")["arm_link"], "mass_kg": -5.0},
     r"^axes\.J2\.plant\.effects\.arm_link\.mass_kg: -5 must not be negative"),
    ("axes.J1.plant.effects.column", {**_effects()["column"], "frequency_hz": 0.0},
     r"^axes\.J1\.plant\.effects\.column\.frequency_hz: 0 must be positive"),
    ("axes.J2.plant.effects.column", {"frequency_hz": 15.0, "mass_kg": 60.0},
     r"^axes\.J2\.plant\.effects\.column: the column carries the arm's first joint \(axes\.J1\)"),
    ("axes.J1.plant.effects.gear_error", {**_effects()["gear_error"], "cycles_per_motor_turn": 0.0},
     r"^axes\.J1\.plant\.effects\.gear_error\.cycles_per_motor_turn: 0 must be positive"),
    ("axes.J1.plant.effects.gear_eror", {"amplitude_m": 1e-5},
     r"^axes\.J1\.plant\.effects\.gear_eror: unknown effect \(did you mean gear_error\?\)"),
])
def test_bad_arm_keys_are_refused_naming_the_key(key: str, value: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_machine(replace_in(_data(), key, value), "scara.toml")


def test_arm_parts_need_an_arm_joint_with_its_compliance() -> None:
    data = _data()
    del data["axes"]["J3"]["plant"]["effects"]["arm_link"]
    data["axes"]["J3"]["plant"]["effects"]["gear_error"] = {"amplitude_m": 1e-5}
    with pytest.raises(ConfigError, match=r"^axes\.J3\.plant\.effects\.gear_error: only on an arm joint"):
        parse_machine(data, "scara.toml")
    data = _data()
    del data["axes"]["J2"]["plant"]["effects"]["resonance"]
    with pytest.raises(ConfigError, match=r"^axes\.J2\.plant\.effects\.arm_link: needs the joint's compliance"):
        parse_machine(data, "scara.toml")


def test_the_arm_is_built_from_the_file_and_removed_with_its_keys() -> None:
    drives = build_drives(scara_config(), start_positions_m={"J1": 0.0, "J2": 0.0, "J3": 0.0})
    link = drives["J1"].machine
    assert link is not None and link.members == [drives["J1"], drives["J2"], drives["J3"]]
    data = _data()
    for axis in data["axes"].values():
        for name in ("arm_link", "column", "gear_error"):
            axis["plant"]["effects"].pop(name, None)
    plain = build_drives(parse_machine(data, "scara.toml"))
    assert all(d.machine is None for d in plain.values())  # three fixed plants, as before


def _pa() -> np.ndarray:
    drives = build_drives(scara_config(), start_positions_m={"J1": 0.0, "J2": 0.0, "J3": 0.0})
    return _arm(drives).params_flat


def test_mass_matrix_is_the_two_link_arms() -> None:
    # by hand: link 1 and 2 uniform rods (m1, m2, L), the end-effector m3 with roll inertia I3 at
    # the tip; Ia = I1 + m1 s1^2 + I2 + m2 (L1^2 + s2^2) + m3 (L1^2 + L2^2) + I3,
    # Ib = (m2 s2 + m3 L2) L1, M01 = I2 + m2 s2^2 + m3 L2^2 + I3 + Ib cos(theta2)
    pa = _pa()
    m1, m2, m3, ln, i3 = 8.0, 5.0, 3.0, 0.35, 0.05
    i1, i2 = m1 * ln ** 2 / 12, m2 * ln ** 2 / 12
    s = ln / 2
    ia = i1 + m1 * s ** 2 + i2 + m2 * (ln ** 2 + s ** 2) + m3 * 2 * ln ** 2 + i3
    ib = (m2 * s + m3 * ln) * ln
    m22 = i2 + m2 * s ** 2 + m3 * ln ** 2 + i3
    for theta2 in (0.0, 0.7, math.pi / 2, math.radians(162.0)):
        m = A.mass_matrix(pa, np.array([0.4, theta2, -0.3]))
        assert m[0, 0] == pytest.approx(ia + 2 * ib * math.cos(theta2), rel=1e-5)
        assert m[0, 1] == pytest.approx(m22 + ib * math.cos(theta2), rel=1e-5, abs=1e-6)
        assert m[1, 1] == pytest.approx(m22, rel=1e-5)
        assert m[2, 2] == pytest.approx(i3)
        # the column top carries the whole arm in translation
        assert m[3, 3] == pytest.approx(60.0 + m1 + m2 + m3)
    assert ia + 2 * ib == pytest.approx(3.2758, rel=1e-4)  # the file's stretched J1 load


def test_the_free_arm_keeps_its_energy() -> None:
    # every joint given a speed, drives off, no friction, no damping: kinetic energy of the
    # motors, the links and the column, plus the gears' and the column's springs, stays
    data = _data()
    for axis in data["axes"].values():
        eff = axis["plant"]["effects"]
        for name in ("coulomb_friction", "stribeck_friction", "viscous_friction"):
            eff.pop(name, None)
        eff["resonance"] = {**eff["resonance"], "damping_ratio": 0.0}
    data["axes"]["J1"]["plant"]["effects"]["column"]["damping_ratio"] = 0.0
    cfg = parse_machine(data, "scara.toml")
    drives = build_drives(cfg, start_positions_m={"J1": 0.2, "J2": 1.0, "J3": 0.0})
    arm = _arm(drives)
    for i, (member, v) in enumerate(zip(arm.members, (1.0, -2.0, 3.0), strict=True)):
        member.reset([0.2, 1.0, 0.0][i], v)
    pa = arm.params_flat

    def energy() -> float:
        t = arm.truth()
        q = np.r_[t.joints_rad, t.column_m]
        x = arm._xa
        v = x[A.S_V:A.S_V + len(q)]
        e = 0.5 * v @ A.mass_matrix(pa, q) @ v
        e += 0.5 * pa[A.A_KC] * (t.column_m[0] ** 2 + t.column_m[1] ** 2)
        for i in range(3):
            o = A.A_LINKS + A.LINK_STRIDE * i
            vm = arm._x[i * K.N_STATE + K.X_VM]
            amp, kap, ph = pa[o + A.L_GE_AMP], pa[o + A.L_GE_KAPPA], pa[o + A.L_GE_PHASE]
            delta = t.motors_rad[i] - amp * math.sin(kap * t.motors_rad[i] + ph) - t.joints_rad[i]
            e += 0.5 * pa[o + A.L_JM] * vm ** 2 + 0.5 * pa[o + A.L_K] * delta ** 2
        return float(e)

    e0 = energy()
    off = [AxisCommand(mode=LoopMode.DISABLED) for _ in range(3)]
    seen = []
    for _ in range(500):  # 0.5 s, thousands of the stiffest mode's periods... some tens
        arm.advance(0.001, off)
        seen.append(energy())
    assert e0 > 1.0
    assert max(abs(e - e0) for e in seen) < 0.01 * e0
