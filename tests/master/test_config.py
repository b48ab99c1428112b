"""The machine configuration: the shipped gantry loads, and every bad value names its key.

The hardware tables (loops, motor, plant) are data here; their meaning is checked against the
drive by ``emulator.machine_file`` (tests/emulator/test_machine_file.py).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from master.config import (
    ConfigError,
    MachineConfig,
    default_config,
    default_config_path,
    load_config,
    parse_config,
    replace_in,
)

DELETE = object()


def _default_data() -> dict[str, Any]:
    with default_config_path().open("rb") as fh:
        return tomllib.load(fh)


def _with(dotted: str, value: Any) -> dict[str, Any]:
    data = replace_in(_default_data(), dotted, value)
    if value is DELETE:
        node = data
        *parents, last = dotted.split(".")
        for k in parents:
            node = node[k]
        del node[last]
    return data


def test_default_gantry_loads() -> None:
    cfg = default_config()
    assert isinstance(cfg, MachineConfig)
    assert cfg.name == "default_gantry"
    assert cfg.cycle_s == 0.001
    assert (cfg.bus.kind, cfg.bus.interface, cfg.bus.bitrate) == ("can", "virtual", 1_000_000)
    assert cfg.axis_names == ("X1", "X2", "Y")
    assert [a.node_id for a in cfg.axes] == [1, 2, 3]
    assert all(a.mode == "csp" for a in cfg.axes)
    assert cfg.axis("X1").counts_per_m == pytest.approx(1e6)  # 1 um per count
    assert cfg.axis("X1").index_period_m == pytest.approx(0.010)  # one mark per motor revolution
    assert cfg.axis_by_node(3).name == "Y"


def test_default_gantry_mechanics_homing_and_feedforward() -> None:
    cfg = default_config()
    g = cfg.gantry
    assert g is not None
    assert (g.axes, g.slider_axis, g.sync) == (("X1", "X2"), "Y", "coordinated")
    assert (g.m1_kg, g.m2_kg, g.beam_mass_kg, g.slider_mass_kg, g.beam_length_m) == (
        15.0, 15.0, 10.0, 5.0, 0.6)
    x1 = cfg.axis("X1")
    assert x1.homing.method == 3 and x1.homing.index_pulse
    assert cfg.axis("Y").homing.method == 1 and cfg.axis("Y").homing.negative_limit_m is not None
    ff = x1.feedforward
    assert ff.velocity and ff.acceleration and ff.friction and ff.cogging
    # the file leaves the model out: not in the file, so None (the emulator fills it)
    assert ff.mass_kg is None and ff.effects is None
    # the hardware as data: the motor's data sheet, the plant's effects by name
    assert x1.motor.kind == "rotary" and x1.motor.params["rotor_inertia_kg_m2"] == 0.25e-4
    assert [(e.name, dict(e.params)) for e in x1.plant.effects] == [
        ("coulomb_friction", {"fc_n": 12.0}), ("viscous_friction", {"fv_n_s_m": 30.0}),
        ("cogging", {"amplitude_n": 1.5, "period_m": 0.0025, "phase_rad": 0.0})]
    assert cfg.axis("Y").loops["position_bandwidth_hz"] == 25.0
    assert [p.length_bytes for p in x1.pdo.rpdo] == [8]
    assert [p.length_bytes for p in x1.pdo.tpdo] == [8]


def test_home_switch_window_follows_the_method() -> None:
    """Methods 3/4: a positive home switch, active from its edge up (CiA 402-2 homing)."""
    cfg = default_config()
    assert cfg.axis("X1").homing.home_switch_window_m() == (0.008, 0.810)
    assert cfg.axis("Y").homing.home_switch_window_m() is None  # method 1 uses the limit switch
    neg = parse_config(_with("axes.X1.homing.method", 5)).axis("X1").homing
    assert neg.home_switch_window_m() == (-0.010, 0.008)


def test_ethercat_bus_and_defaults_for_omitted_sections() -> None:
    cfg = parse_config({"bus": {"kind": "ethercat"}, "axes": {"A": {"node_id": 5}}}, "mini")
    assert cfg.bus.kind == "ethercat" and cfg.bus.bitrate == 100_000_000
    assert cfg.gantry is None and not cfg.mqtt.enabled
    assert cfg.axis("A").homing.method == 37


def test_feedforward_model_may_list_cogging_harmonics() -> None:
    harmonics = [{"amplitude_n": 1.0, "period_m": 0.0025}, {"amplitude_n": 0.3, "period_m": 0.00125}]
    cfg = parse_config(_with("axes.X1.feedforward.effects", {"cogging": harmonics}))
    cogs = cfg.axis("X1").feedforward.effects
    assert cogs is not None and [c.params()["period_m"] for c in cogs] == [0.0025, 0.00125]


def test_hardware_tables_are_kept_as_data_for_the_emulator() -> None:
    """A plant effect the master has never heard of is data to it (the emulator refuses it)."""
    cfg = parse_config(_with("axes.X1.plant.effects.colomb_friction", {"fc_n": 1.0}))
    assert "colomb_friction" in [e.name for e in cfg.axis("X1").plant.effects]
    cfg = parse_config(_with("axes.X1.loops.position_bandwith_hz", 20.0))
    assert cfg.axis("X1").loops["position_bandwith_hz"] == 20.0


BAD_CASES = [
    # (dotted key, value, expected message fragment)
    ("axes.X1.node_id", 0, r"^axes\.X1\.node_id: 0 is outside 1\.\.127"),
    ("axes.X1.node_id", 128, r"^axes\.X1\.node_id: 128 is outside 1\.\.127"),
    ("axes.X1.node_id", "1", r"^axes\.X1\.node_id: expected an integer, got a string"),
    ("axes.X2.node_id", 1, r"^axes\.X2\.node_id: 1 is already used by axes\.X1"),
    ("axes", DELETE, r"^axes: missing"),
    ("axes.X1.mode", "pv", r"^axes\.X1\.mode: 'pv' is not one of 'csp', 'csv', 'cst'"),
    ("axes.X1.mode", "cst", r"^axes\.X1\.pdo\.rpdo: mode cst needs target_torque \(0x6071\) mapped"),
    ("bus.kind", "profibus", r"^bus\.kind: 'profibus' is not one of 'can', 'ethercat'"),
    ("bus.bitrate", 1_234_567, r"^bus\.bitrate: 1234567 bit/s is not a CAN bit rate"),
    ("bus.interface", "virtul", r"^bus\.interface: 'virtul' is not a python-can interface \(did you mean 'virtual'\?\)"),
    ("cycle_s", 0.0012345, r"^cycle_s: .*whole number of microseconds"),
    ("cycle", 0.001, r"^cycle: unknown key \(did you mean cycle_s\?\)"),
    ("axes.X1.limits.position_max_m", -0.1, r"^axes\.X1\.limits\.position_max_m: -0\.1 must be above position_min_m"),
    ("axes.X1.limits.velocity_m_s", -0.5, r"^axes\.X1\.limits\.velocity_m_s: -0\.5 must be positive"),
    ("axes.X1.limits.jerk_m_s3", True, r"^axes\.X1\.limits\.jerk_m_s3: expected a number, got a boolean"),
    ("axes.X1.limits.velocty_m_s", 0.5, r"^axes\.X1\.limits\.velocty_m_s: unknown key \(did you mean velocity_m_s\?\)"),
    ("axes.X1.motor.kind", "stepper", r"^axes\.X1\.motor\.kind: 'stepper' is not one of 'rotary', 'linear'"),
    ("axes.X1.motor.lead_m", 0.005, r"^axes\.X1\.motor\.lead_m: set by the scaling"),
    ("axes.X1.plant.mass_kg", 0.0, r"^axes\.X1\.plant\.mass_kg: 0 must be positive"),
    ("axes.X1.feedforward.effects", {"resonance": {"frequency_hz": 9.2}}, r"^axes\.X1\.feedforward\.effects\.resonance: resonance is not a load force"),
    ("axes.X1.feedforward.effects", {"colomb_friction": {"fc_n": 1.0}}, r"^axes\.X1\.feedforward\.effects\.colomb_friction: .*\(did you mean coulomb_friction\?\)"),
    ("axes.X1.feedforward.effects", {"coulomb_friction": {"fc": 1.0}}, r"^axes\.X1\.feedforward\.effects\.coulomb_friction\.fc: unknown key \(did you mean fc_n\?\)"),
    ("axes.X1.feedforward.effects", {"cogging": {"period_m": 0.0}}, r"^axes\.X1\.feedforward\.effects\.cogging\.period_m: 0 must be positive"),
    ("axes.X1.feedforward.effects", {"viscous_friction": [{"fv_n_s_m": 1.0}]}, r"^axes\.X1\.feedforward\.effects\.viscous_friction: only cogging may list several harmonics"),
    ("axes.X1.plant.effects.cogging", 3.0, r"^axes\.X1\.plant\.effects\.cogging: expected a table of parameters, got a number"),
    ("axes.X1.motor.rotor_inertia_kg_m2", "big", r"^axes\.X1\.motor\.rotor_inertia_kg_m2: expected a number, got a string"),
    ("axes.X1.feedforward.velocity", "yes", r"^axes\.X1\.feedforward\.velocity: expected true or false"),
    ("axes.X1.homing.method", 15, r"^axes\.X1\.homing\.method: 15 is not a supported 0x6098 homing method"),
    ("axes.X1.homing.home_switch_m", DELETE, r"^axes\.X1\.homing\.home_switch_m: missing: homing method 3 uses the home switch"),
    ("axes.X1.homing.speed_zero_m_s", 0.05, r"^axes\.X1\.homing\.speed_zero_m_s: 0\.05 m/s is above speed_switch_m_s"),
    ("axes.X1.homing.index_pulse", False, r"^axes\.X1\.homing\.index_pulse: false, but homing method 3 homes on the index pulse"),
    ("axes.X1.pdo.rpdo", [["controlword", "target_positon"]], r"^axes\.X1\.pdo\.rpdo\[0\]\[1\]: 'target_positon' is not a mappable CiA 402 object \(did you mean target_position\?\)"),
    ("axes.X1.pdo.rpdo", [["controlword", "target_position", "velocity_offset"]], r"^axes\.X1\.pdo\.rpdo\[0\]: maps 80 bits"),
    ("axes.X1.pdo.rpdo", [["controlword", "target_velocity"]], r"^axes\.X1\.pdo\.rpdo: mode csp needs target_position \(0x607A\)"),
    ("axes.X1.shaping.kind", "zvdd", r"^axes\.X1\.shaping\.kind: 'zvdd' is not one of .*\(did you mean 'zvd'\?\)"),
    ("gantry.axes", ["X1", "X3"], r"^gantry\.axes\[1\]: 'X3' is not an axis"),
    ("gantry.slider_axis", "X2", r"^gantry\.slider_axis: 'X2' is one of the gantry axes"),
    ("gantry.sync", "master-slave", r"^gantry\.sync: 'master-slave' is not one of .*\(did you mean 'master_slave'\?\)"),
    ("gantry.beam_length_m", 0.4, r"^gantry\.beam_length_m: 0\.4 m is shorter than the travel of Y"),
    ("mqtt.port", 70000, r"^mqtt\.port: 70000 is outside 1\.\.65535"),
    ("mqtt.certfile", "client.crt", r"^mqtt\.keyfile: missing: a client certificate needs both"),
    ("mqtt.insecure", True, r"^mqtt\.insecure: true without TLS"),
    ("mqtt.rate_hz", 0, r"^mqtt\.rate_hz: 0 must be positive"),
    ("name", "gantry/1", r"^name: 'gantry/1' must be a non-empty word"),
    ("mqtt.keepalive_s", 1.5, r"^mqtt\.keepalive_s: expected an integer, got a number"),
    ("trace.formats", ["candump", "pcapng"], r"^trace\.formats\[1\]: 'pcapng' is not one of"),
]


@pytest.mark.parametrize(("key", "value", "message"), BAD_CASES, ids=[c[0] + "=" + repr(c[1])[:20] for c in BAD_CASES])
def test_bad_value_is_refused_naming_its_key(key: str, value: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        parse_config(_with(key, value), "test.toml")
    assert info.value.source == "test.toml"
    assert "(in test.toml)" in str(info.value)


def test_misspelt_required_key_is_reported_as_the_misspelling() -> None:
    """A required node_id written nod_id: the message blames the key that is there."""
    data = _default_data()
    data["axes"]["X1"]["nod_id"] = data["axes"]["X1"].pop("node_id")
    with pytest.raises(ConfigError, match=r"^axes\.X1\.nod_id: unknown key \(did you mean node_id\?\)"):
        parse_config(data)


def test_load_config_refuses_invalid_toml_and_missing_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "absent.toml")


def test_load_config_from_a_written_file(tmp_path: Path) -> None:
    f = tmp_path / "one_axis.toml"
    f.write_text('name = "bench"\ncycle_s = 0.002\n[axes.Z]\nnode_id = 9\nmode = "csv"\n'
                 '[axes.Z.pdo]\nrpdo = [["controlword", "target_velocity"]]\n')
    cfg = load_config(f)
    assert (cfg.name, cfg.cycle_s, cfg.axis("Z").node_id, cfg.axis("Z").mode) == (
        "bench", 0.002, 9, "csv")
    assert cfg.source == str(f)
