"""``servonet learn`` (cli/learn.py; issue 16): repetitions of a machine's motion with iterative
learning control over the bus, on the shipped default gantry (master/machines/default_gantry.toml,
homed by its own methods) with the master's csp set-point lead off.

Target (issue 16): the peak following error of X1 falls at least 5x within 6 trials. Then the
saved tables are loaded by a later run, and bad settings are refused naming the number or key.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from cli.app import app
from master.config import default_config_path


def lagging_gantry(tmp: Path) -> Path:
    """The default gantry without the master's csp set-point lead (``[axes.*.feedforward]
    timing = false``): its model-based feed-forward then leaves the drive's one-period velocity
    lag, a repeatable following error of some 30 um at every acceleration, for learning to
    take away (with the lead, the error is at the encoder's count and there is nothing left)."""
    text = default_config_path().read_text()
    for axis in ("X1", "X2", "Y"):
        text = text.replace(f"[axes.{axis}.feedforward]\n", f"[axes.{axis}.feedforward]\ntiming = false\n")
    path = tmp / "default_gantry.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def gantry_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    tmp = tmp_path_factory.mktemp("learn")
    out, png, table = tmp / "r.json", tmp / "r.png", tmp / "ff.json"
    res = CliRunner().invoke(app, ["learn", "--config", str(lagging_gantry(tmp)), "--trials", "6",
                                   "--json", str(out), "--plot", str(png), "--save-table", str(table)])
    assert res.exit_code == 0, res.output
    assert "names no motion" in res.output  # the file has none: the command says which it ran
    return json.loads(out.read_text()), tmp


def test_x1_peak_error_falls_fivefold_within_six_trials(gantry_run: tuple[dict[str, Any], Path]) -> None:
    doc, tmp = gantry_run
    assert doc["machine"] == "default_gantry" and doc["trials"] == 6
    peaks = doc["following_error_peak_um_by_trial"]
    assert set(peaks) == {"X1", "X2", "Y"}
    x1 = peaks["X1"]
    assert len(x1) == 6 and x1[0] > 10.0  # the feed-forward alone leaves tens of um
    assert min(x1) <= x1[0] / 5.0, x1
    for axis, norm in doc["convergence_norm"].items():
        assert 0.0 <= norm < 1.0, (axis, norm)
    # the tables acted as the model says (trial-to-trial response within 0.5..1.5 of it)
    for axis, gains in doc["response_gain_by_trial"].items():
        assert 0.5 < gains[0] < 1.5, (axis, gains)
    assert doc["stopped"] == []
    assert (tmp / "r.png").stat().st_size > 10_000


def test_a_later_run_loads_the_saved_tables(gantry_run: tuple[dict[str, Any], Path]) -> None:
    doc, tmp = gantry_run
    out = tmp / "again.json"
    res = CliRunner().invoke(app, ["learn", "--config", str(tmp / "default_gantry.toml"), "--trials", "1",
                                   "--load-table", str(tmp / "ff.json"), "--json", str(out)])
    assert res.exit_code == 0, res.output
    first = json.loads(out.read_text())["following_error_peak_um_by_trial"]["X1"][0]
    learned = doc["following_error_peak_um_by_trial"]["X1"]
    # the loaded table's first trial is as good as learning's last, not as the unlearned first
    assert first <= 2.0 * min(learned) + 2.0 and first < learned[0] / 3.0


def test_bad_settings_are_refused() -> None:
    """A setting whose norm is above 1 is refused with the number (6.11); the cst fin, once
    refused here, learns (tests/learning/test_machines.py)."""
    runner = CliRunner()
    res = runner.invoke(app, ["learn", "--trials", "2", "--learning-factor", "2.5"])
    assert res.exit_code == 2
    assert "convergence norm" in res.output and "1.500" in res.output
    res = runner.invoke(app, ["learn", "--trials", "0"])
    assert res.exit_code == 2 and "--trials" in res.output
