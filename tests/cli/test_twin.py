"""`servonet twin fit` through typer's CliRunner: the report's JSON shape."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from cli.twin import app
from drives.plant.effects import CoulombFriction, ForceOffset, ViscousFriction
from twin.datasets import save_csv
from twin.replay import bang_bang_reference, synthesize

RELERR_KEYS = {"q", "v", "a", "u"}
STEP_KEYS = {"effect", "evidence", "score", "params", "relerr_before", "relerr_after",
             "validation_relerr_before", "validation_relerr_after"}
MODEL_KEYS = {"effects", "params", "relerr", "validation_relerr"}


def _write(tmp: Path, seed: int) -> Path:
    t, qg = bang_bang_reference(3.0, seed)
    exp = synthesize(t, qg, 95.0, [ViscousFriction(200.0), CoulombFriction(20.0),
                                   ForceOffset(-3.0)], seed + 100)
    path = tmp / f"run{seed}.csv"
    save_csv(exp, path)
    return path


def test_fit_writes_the_report_shape(tmp_path: Path) -> None:
    est, val = _write(tmp_path, 1), _write(tmp_path, 2)
    report, png = tmp_path / "r.json", tmp_path / "r.png"
    res = CliRunner().invoke(app, ["fit", str(est), "--validate", str(val), "--json", str(report),
                                   "--plot", str(png), "--umax", "10"])
    assert res.exit_code == 0, res.output
    doc = json.loads(report.read_text())
    assert {"baseline", "steps", "final"} <= set(doc)
    for block in (doc["baseline"], doc["final"]):
        assert MODEL_KEYS <= set(block)
        assert set(block["relerr"]) == RELERR_KEYS
        assert set(block["validation_relerr"]) == RELERR_KEYS
        assert isinstance(block["effects"], list) and isinstance(block["params"], dict)
    assert doc["baseline"]["effects"] == ["viscous_friction"]
    assert [s["effect"] for s in doc["steps"]] == ["coulomb_friction", "force_offset"]
    for step in doc["steps"]:
        assert STEP_KEYS <= set(step)
        assert isinstance(step["evidence"], str) and isinstance(step["score"], float)
        for k in ("relerr_before", "relerr_after", "validation_relerr_before",
                  "validation_relerr_after"):
            assert set(step[k]) == RELERR_KEYS
    assert doc["final"]["relerr"]["u"] < doc["baseline"]["relerr"]["u"]
    assert png.stat().st_size > 10_000
    assert "coulomb_friction" in res.output


def test_fit_names_the_missing_file(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["fit", str(tmp_path / "nope.mat"), "--json",
                                   str(tmp_path / "r.json")])
    assert res.exit_code == 2
    assert "nope.mat" in res.output


def test_ignore_known_disturbance_makes_the_twin_find_the_pulses(tmp_path: Path) -> None:
    """pulses_N in the file is a known input; --ignore-known-disturbance drops it."""
    import numpy as np

    t, qg = bang_bang_reference(3.0, 9)
    pulses = np.where(((t - 0.3004) % 1.0 < 0.25) & (t > 0.3004), 3.0, 0.0)
    exp = synthesize(t, qg, 95.0, [ViscousFriction(200.0), CoulombFriction(20.0),
                                   ForceOffset(-3.0)], 109, known_v=pulses)
    path = tmp_path / "pulses.csv"
    save_csv(exp, path)
    known, hidden = tmp_path / "known.json", tmp_path / "hidden.json"
    runner = CliRunner()
    assert runner.invoke(app, ["fit", str(path), "--json", str(known), "--quiet"]).exit_code == 0
    res = runner.invoke(app, ["fit", str(path), "--json", str(hidden), "--quiet",
                              "--ignore-known-disturbance"])
    assert res.exit_code == 0, res.output
    assert "external_force" not in json.loads(known.read_text())["final"]["effects"]
    doc = json.loads(hidden.read_text())
    assert "external_force" in doc["final"]["effects"]
    p = doc["final"]["params"]
    assert abs(p["external_force.amplitude_n"] - 3.0 * exp.gtau) < 0.1 * 3.0 * exp.gtau
    assert abs(p["external_force.period_s"] - 1.0) < 0.01
    assert doc["meta"]["known_disturbance_used"] is False
