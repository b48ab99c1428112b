"""``servonet demo`` runs the default gantry machine and reports its figures of merit."""

from __future__ import annotations

import json
from pathlib import Path

import can
from typer.testing import CliRunner

from master.cli import app


def test_demo_writes_the_figures_and_the_trace(tmp_path: Path) -> None:
    out, log = tmp_path / "figures.json", tmp_path / "demo.log"
    result = CliRunner().invoke(app, ["demo", "--quiet", "--json", str(out), "--trace", str(log)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    for key in ("following_error_rms_m", "following_error_peak_m"):
        assert set(figures[key]) == {"X1", "X2", "Y"}
    for key in ("inter_axis_offset_peak_m", "inter_axis_offset_rms_m", "homed", "cycles", "overruns"):
        assert key in figures
    assert figures["homed"] is True and figures["overruns"] == 0 and figures["cycles"] > 1000
    # feed-forward on: the following error stays far inside the 1 mm window
    assert max(figures["following_error_peak_m"].values()) < 100e-6
    assert figures["inter_axis_offset_peak_m"] < 10e-6
    frames = list(can.CanutilsLogReader(str(log)))
    assert len(frames) > 10_000
    assert {f.arbitration_id for f in frames} >= {0x000, 0x080, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203}
