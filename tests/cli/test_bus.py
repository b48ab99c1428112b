"""`servonet bus` sub-app: frame-bits and capacity (tested on the sub-app directly)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from cli.bus import app

runner = CliRunner()


def test_frame_bits_json() -> None:
    """0x181 37 02 10 27: 82 bits on the bus incl. 3 intermission bits, 3 stuff bits (see test_bits)."""
    result = runner.invoke(app, ["frame-bits", "0x181", "37021027", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert (out["bits"], out["stuff_bits"]) == (82, 3)
    assert out["bits_without_intermission"] == 79


def test_frame_bits_dlc0_and_extended() -> None:
    sync = json.loads(runner.invoke(app, ["frame-bits", "0x80", "-", "--json"]).output)
    assert (sync["bits"], sync["stuff_bits"]) == (51, 4)
    ext = json.loads(runner.invoke(app, ["frame-bits", "0x1FFFFFFF", "-", "--extended", "--json"]).output)
    assert (ext["bits"], ext["stuff_bits"]) == (74, 7)


def test_frame_bits_text() -> None:
    result = runner.invoke(app, ["frame-bits", "0x181", "37021027"])
    assert result.exit_code == 0
    assert "82 bits" in result.output and "3 stuff bits" in result.output


def test_frame_bits_bad_input_names_it() -> None:
    result = runner.invoke(app, ["frame-bits", "0x800", "-"])
    assert result.exit_code != 0 and "0x800" in result.output
    result = runner.invoke(app, ["frame-bits", "0x181", "zz"])
    assert result.exit_code != 0 and "zz" in result.output


def test_capacity_table() -> None:
    """At 1 Mbit/s and 1 kHz, one axis (SYNC + 4 x 8-byte PDO) fits, two do not; EtherCAT-like fits 64."""
    rows = json.loads(runner.invoke(app, ["capacity", "--json"]).output)
    assert [r["axes"] for r in rows] == [1, 2, 4, 8, 16, 32, 64]
    by_axes = {r["axes"]: r for r in rows}
    assert by_axes[1]["can_1m_cycle_worst_s"] == 595e-6  # 55 + 4 x 135 bits
    assert by_axes[1]["can_1m_cycle_worst_s"] < 1e-3 < by_axes[2]["can_1m_cycle_worst_s"]
    assert by_axes[1]["can_500k_cycle_worst_s"] > 1e-3
    assert by_axes[64]["ethercat_cycle_s"] < 1e-3
    assert by_axes[1]["ethercat_bytes"] == 84  # 8 + 14 + 46 (2 + 10 + 32 + 2) + 4 + 12
    text = runner.invoke(app, ["capacity"]).output
    assert "axes" in text and "!" in text
