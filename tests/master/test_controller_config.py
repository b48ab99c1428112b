"""The ``[axes.X.controller]`` table (master/controllers/config.py): what the fin's machine file
gives the master, and bad values refused naming their key."""

from __future__ import annotations

import copy
import re
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from master.config import ConfigError, parse_config, replace_in
from master.controllers.config import BUS_DELAY_CYCLES, design

FIN = Path(str(resources.files("master.machines").joinpath("fin_actuator.toml")))


def _fin() -> dict[str, Any]:
    with FIN.open("rb") as fh:
        return tomllib.load(fh)


def _without(data: dict[str, Any], dotted: str) -> dict[str, Any]:
    out = copy.deepcopy(data)
    *parents, last = dotted.split(".")
    node = out
    for k in parents:
        node = node[k]
    del node[last]
    return out


def test_fin_machine_file_gives_the_master_its_loop() -> None:
    """cst, the I-PD on the motor-derived angle in degrees, both encoders by PDO (0x6064 in
    TPDO1, 0x60E4:1 in TPDO2), the target torque 0x6071 in RPDO1."""
    cfg = parse_config(_fin(), str(FIN))
    axis = cfg.axis("FIN")
    c = axis.controller
    assert axis.mode == "cst" and c is not None
    assert (c.law, c.unit, c.joint_ratio, c.feedback) == ("state_feedback", "deg", 78.0, "motor")
    assert c.rate_limit_per_s == 300.0 and c.current_limit_a == 12.0
    assert (c.motor_constant, c.rated_current_a, c.linear_motor) == (0.1, 5.0, False)
    assert axis.pdo.rpdo[0].entries == ((0x6040, 0, 16), (0x6071, 0, 16))
    tpdo = [e for m in axis.pdo.tpdo for e in m.entries]
    assert (0x6064, 0, 32) in tpdo and (0x60E4, 1, 32) in tpdo
    # 360 deg / (1024 counts x 78): the fin's motor-derived resolution
    assert c.units_per_count(1024, 1024 / 0.003) == pytest.approx(360 / 1024 / 78)
    d = design(c, cfg.cycle_s)
    assert d.delay_cycles == BUS_DELAY_CYCLES == 1
    assert d.state_feedback.k1 == pytest.approx(7.3488, abs=5e-5)
    assert (d.pid.kp, d.pid.ki, d.pid.kd) == (7.3547, 601.7472, 0.0321)  # the thesis's, as given
    assert 0.0 < d.derivative_filter_s < 1e-4


def test_pid_gains_left_out_are_placed_from_the_poles() -> None:
    data = _fin()
    del data["axes"]["FIN"]["controller"]["pid"]
    c = parse_config(data).axis("FIN").controller
    assert c is not None and c.pid.gains is None
    d = design(c, 0.001)
    assert d.pid.kp == pytest.approx(d.state_feedback.k1)  # same poles, same polynomial


def test_model_given_as_transfer_function() -> None:
    data = _fin()
    data["axes"]["FIN"]["controller"]["model"] = {"gain_per_s_a": 281.6, "time_constant_s": 0.02092}
    c = parse_config(data).axis("FIN").controller
    assert c is not None
    assert c.model.gain_per_s_a == pytest.approx(281.6)
    assert design(c, 0.001).state_feedback.k1 == pytest.approx(7.3547, abs=5e-5)


C = "axes.FIN.controller"
BAD = [
    (f"{C}.law", "lqr", r"^axes\.FIN\.controller\.law: 'lqr' is not one of 'state_feedback', 'pid'"),
    (f"{C}.unit", "mm", r"^axes\.FIN\.controller\.unit: 'mm' is not one of"),
    (f"{C}.joint_ratio", -78.0, r"^axes\.FIN\.controller\.joint_ratio: -78 must be positive"),
    (f"{C}.poles_1_s", [[-150.0, 150.0], [-150.0, 140.0], [-180.0, 0.0]],
     r"^axes\.FIN\.controller\.poles_1_s: complex poles must come in conjugate pairs"),
    (f"{C}.poles_1_s", [[-150.0, 150.0], [-150.0, -150.0]], r"^axes\.FIN\.controller\.poles_1_s: 3 poles"),
    (f"{C}.poles_1_s", [-150.0, -160.0, -170.0], r"^axes\.FIN\.controller\.poles_1_s: expected \[\[re, im\]"),
    (f"{C}.feedbak", "motor", r"^axes\.FIN\.controller\.feedbak: unknown key \(did you mean feedback\?\)"),
    (f"{C}.model.damping_nm_s_per_unit", 0.0, r"^axes\.FIN\.controller\.model\.damping_nm_s_per_unit: 0 must be positive"),
    (f"{C}.model.gain_per_s_a", 281.6, r"^axes\.FIN\.controller\.model\.gain_per_s_a: give the model either"),
    (f"{C}.pid.kd_a_s_per_unit", "x", r"^axes\.FIN\.controller\.pid\.kd_a_s_per_unit: expected a number"),
    (f"{C}.identification.register_bits", 40, r"^axes\.FIN\.controller\.identification\.register_bits: 40 is outside 2\.\.24"),
    ("axes.FIN.mode", "csp", r"^axes\.FIN\.(pdo\.rpdo|controller): "),
    ("axes.FIN.pdo.tpdo", [["statusword", "position_actual_value"]],
     r"^axes\.FIN\.controller\.backlash_compensation: needs the load position: map "
     r"additional_position_actual_value \(0x60E4:1\)"),
]


@pytest.mark.parametrize(("key", "value", "message"), BAD, ids=[b[0] + "=" + repr(b[1])[:16] for b in BAD])
def test_bad_controller_value_is_refused_naming_its_key(key: str, value: Any, message: str) -> None:
    data = replace_in(_fin(), key, value)
    if key == "axes.FIN.pdo.tpdo":
        data = replace_in(data, f"{C}.backlash_compensation", True)
    with pytest.raises(ConfigError, match=message):
        parse_config(data)


def test_missing_pieces_are_named() -> None:
    with pytest.raises(ConfigError, match=r"^axes\.FIN\.controller\.model: missing"):
        parse_config(_without(_fin(), f"{C}.model"))
    with pytest.raises(ConfigError, match=r"^axes\.FIN\.controller: missing: mode \"cst\""):
        parse_config(_without(_fin(), C))
    with pytest.raises(ConfigError, match=r"^axes\.FIN\.motor\.torque_constant_nm_a: missing"):
        parse_config(_without(_fin(), "axes.FIN.motor.torque_constant_nm_a"))
    with pytest.raises(ConfigError, match=re.escape("axes.FIN.controller.pid.ki_a_per_unit_s: missing")):
        parse_config(_without(_fin(), f"{C}.pid.ki_a_per_unit_s"))
