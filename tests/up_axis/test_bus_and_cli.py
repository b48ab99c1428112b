"""The ultra-precision axis over the EtherCAT-like bus at 16 kHz, and ``servonet reproduce up-axis``
(seed-machines.md 4.1: position and velocity loops at 16 kHz in the master, current set-points
over EtherCAT, the drive's current loop only; 4.2: the guide's feed-forward computed in the same
task as Z's, "no extra delay is needed" since the EtherCAT delays match).

The 5000 mm/min, 50 m/s^3 line with FF+IS on the bench (Z and the guide's qz channel GZ in CST
behind their ESCs at 62.5 us, the coupled mechanics as their load) gives the model's qz: the
guide's feed-forward crossed the bus in step with Z's set-point, else the slide would deflect by
m_x a / k_g in the acceleration zone."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.reproduce import app
from emulator.machine_file import parse_machine
from emulator.reproduce.up_axis import bus_agrees, bus_line, model_line, surface_profile, up_axis

FILE = Path(__file__).resolve().parents[2] / "master" / "machines" / "up_axis.toml"


def test_bus_line_with_guide_feed_forward_agrees_with_the_model() -> None:
    m = up_axis()
    v = 5000 / 6e4
    run = bus_line(m, v, 50.0, "ff_is")
    model = model_line(m, v, 50.0, "ff_is")
    acc_zone = slice(0, model.setpoint.accel_end)
    a_peak = float(np.max(np.abs(model.setpoint.acceleration_m_s2)))
    quasi_static = a_peak / (2 * math.pi * m.params.guide.frequency_hz) ** 2
    bus_peak = float(np.max(np.abs(run.line.qz_m[acc_zone])))
    assert bus_peak < 0.05 * quasi_static
    assert bus_peak == pytest.approx(float(np.max(np.abs(model.qz_m[acc_zone]))), rel=0.1)
    assert bus_agrees(surface_profile(run.line).p2p_m, surface_profile(model).p2p_m)
    assert surface_profile(run.line).p2p_m < 100e-9
    # the line went where the set-point did, over the bus
    assert run.line.y_m[-1] == pytest.approx(run.line.setpoint.position_m[-1], abs=1e-7)


def test_guide_feed_forward_needs_the_guide_axis() -> None:
    data = tomllib.loads(FILE.read_text())
    del data["axes"]["GZ"]
    m = up_axis(parse_machine(data, "up_axis without GZ"))
    with pytest.raises(ValueError, match="GZ"):
        bus_line(m, 5000 / 6e4, 50.0, "ff_is")


def test_cli_has_up_axis() -> None:
    res = CliRunner().invoke(app, ["up-axis", "--help"])
    assert res.exit_code == 0
    assert "--no-bus" in res.output


def test_cli_bad_machine_file_names_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(FILE.read_text().replace("frequency_hz = 9.2, damping_ratio",
                                            "frequency_hz = -9.2, damping_ratio"))
    out = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["up-axis", "--no-bus", "--config", str(bad), "--json", str(out)])
    assert res.exit_code == 2
    assert "machine_base.frequency_hz" in res.output
    assert not out.exists()


def test_the_json_says_the_bus_as_a_string() -> None:
    """The rows hold numbers; the bus the machine file runs on is a top-level key of the JSON
    ("ethercat", from its [bus] kind)."""
    from emulator.reproduce.rows import rows_json
    from emulator.reproduce.up_axis import reproduce_up_axis

    result = reproduce_up_axis(speeds_mm_min=(5000.0,), jerks_m_s3=(50.0,), bus=False)
    doc = rows_json("up_axis", result.rows, (), result.facts)
    assert doc["bus"] == "ethercat"
    assert {r["key"] for r in doc["rows"]} >= {"mode_hz", "cycle_hz", "shaper.delay_ms",
                                               "p2p_nm.5000.50.none", "p2p_nm.5000.50.ff_is"}
