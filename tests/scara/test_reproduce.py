"""``servonet reproduce scara`` (emulator/reproduce/scara.py; issue 16; seed-machines.md 3.4, 3.6):
the SCARA ILC report on the model of the three flexible joints of master/machines/scara.toml.

Targets (issue 16): encoder error maximum down at least 10x on every axis within 8 trials, most
of it on joint 1 within the first 3; TCP straight-line error PID > feed-forward > ILC, ILC at most
0.2 mm and not below the gear error the motor encoders cannot see. The stretched-pose L against
the folded pose (3.2): refused without the 9 Hz Q. Then inputs are changed and the rows move as
the physics says.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from cli.reproduce import app
from emulator.reproduce import scara as scara_mod
from emulator.reproduce.scara import (
    BANDWIDTH_HZ,
    default_scara_config,
    joints_from_machine,
    learners,
    place_pid,
    reproduce_scara,
)
from master.config import EffectData
from master.learning import AxisLearning, ConvergenceError, LearningSettings


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    tmp = tmp_path_factory.mktemp("scara")
    out, png = tmp / "r.json", tmp / "r.png"
    res = CliRunner().invoke(app, ["scara", "--trials", "8", "--json", str(out), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    return json.loads(out.read_text()), png


@pytest.fixture(scope="module")
def rows(cli_run: tuple[dict[str, Any], Path]) -> dict[str, Any]:
    return {r["key"]: r["emulated"] for r in cli_run[0]["rows"]}


def test_cli_writes_the_issue_rows_and_the_plot(cli_run: tuple[dict[str, Any], Path]) -> None:
    doc, png = cli_run
    assert doc["machine"] == "scara"
    keys = {r["key"] for r in doc["rows"]}
    for j in (1, 2, 3):
        assert {f"pid.encoder_error_max_mrad.axis{j}", f"ilc.encoder_error_max_mrad.axis{j}",
                f"ilc.convergence_norm.axis{j}"} <= keys
    assert {"tcp_error_max_mm.pid", "tcp_error_max_mm.feedforward", "tcp_error_max_mm.ilc"} <= keys
    by_trial = next(r for r in doc["rows"] if r["key"] == "ilc.encoder_error_max_mrad_by_trial.axis1")
    assert len(by_trial["emulated"]) == 8
    published = {r["key"]: r["published"] for r in doc["rows"]}
    assert published["tcp_error_max_mm.pid"] == 0.50 and published["tcp_error_max_mm.ilc"] == 0.20
    assert png.stat().st_size > 20_000


def test_encoder_error_falls_tenfold_on_every_axis_most_of_joint_1_by_trial_3(
        rows: dict[str, Any]) -> None:
    for j in (1, 2, 3):
        pid, ilc = rows[f"pid.encoder_error_max_mrad.axis{j}"], rows[f"ilc.encoder_error_max_mrad.axis{j}"]
        assert ilc <= pid / 10.0, (j, pid, ilc)
        assert 0.0 < rows[f"ilc.convergence_norm.axis{j}"] < 1.0
    trial = rows["ilc.encoder_error_max_mrad_by_trial.axis1"]
    pid1 = rows["pid.encoder_error_max_mrad.axis1"]
    assert (pid1 - trial[2]) >= 0.9 * (pid1 - trial[-1])  # nearly converged by trial 3
    assert abs(trial[-1] - trial[-2]) <= 0.1 * trial[-1]  # flat by trial 8


def test_tcp_error_ordering_spec_and_the_gear_floor(rows: dict[str, Any]) -> None:
    pid, ff, ilc = (rows[f"tcp_error_max_mm.{k}"] for k in ("pid", "feedforward", "ilc"))
    gear = rows["tcp_error_max_mm.gear_error_only"]
    assert pid > ff > ilc, (pid, ff, ilc)
    assert ilc <= 0.2
    assert ilc >= gear > 0.02  # motor-side learning cannot remove what the motor encoders miss


def test_the_bus_rows_see_the_gear_error_the_encoders_miss(rows: dict[str, Any]) -> None:
    """The same line over the bus on the coupled arm (drives/plant/arm.py): the drives' loops and
    the master's feed-forward hold the motor encoders within a few mrad, yet the tool point
    keeps at least the gear error (3.4: ~50 um the motor encoders cannot see)."""
    bus = rows["bus.tcp_error_max_mm.drive_feedforward"]
    assert bus >= rows["tcp_error_max_mm.gear_error_only"]
    assert bus < rows["tcp_error_max_mm.pid"]  # the feed-forward does better than PID alone
    for j in (1, 2, 3):
        assert 0.0 < rows[f"bus.encoder_error_max_mrad.axis{j}"] < rows[f"pid.encoder_error_max_mrad.axis{j}"]


def test_the_stretched_l_diverges_on_the_folded_pose_without_the_9_hz_q() -> None:
    """3.2: the stretched-pose L does not converge between about 9 and 35 Hz on the other poses;
    with a 15 Hz Q the norm over the poses is above 1 and learning is refused with it."""
    joints = joints_from_machine(default_scara_config())
    pids = [place_pid(j, bw) for j, bw in zip(joints, BANDWIDTH_HZ, strict=True)]
    first = learners(joints, pids)[0]
    assert first.check() < 1.0
    wide = AxisLearning("axis1", first.model, LearningSettings(15.0, 7, 0.6),
                        check_models=first.check_models)
    with pytest.raises(ConvergenceError, match="axis1: convergence norm") as err:
        wide.check()
    assert err.value.norm > 2.0 and 9.0 < err.value.at_hz < 35.0
    # against the stretched pose alone the same Q converges
    alone = AxisLearning("axis1", first.model, LearningSettings(15.0, 7, 0.6))
    assert alone.check() < 1.0


def _with_friction(scale: float):  # type: ignore[no-untyped-def]
    cfg = default_scara_config()
    axes = list(cfg.axes)
    j1 = axes[0]
    effects = tuple(EffectData(e.name, {k: v * scale for k, v in e.params.items()}, e.index)
                    if e.name == "coulomb_friction" else e for e in j1.plant.effects)
    axes[0] = dataclasses.replace(j1, plant=dataclasses.replace(j1.plant, effects=effects))
    return dataclasses.replace(cfg, axes=tuple(axes))


def test_rows_follow_the_friction_and_the_gear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """Joint 1's Coulomb friction doubled: its PID error grows; the gear error doubled: the floor
    doubles (it is the kinematics of an error the loops never see). Off the report's 200 mm/s,
    no published figures."""
    base = reproduce_scara(trials=1, bus=False)
    heavy = reproduce_scara(_with_friction(2.0), trials=1, bus=False)
    b = {r.key: r.emulated for r in base.rows}
    h = {r.key: r.emulated for r in heavy.rows}
    assert h["pid.encoder_error_max_mrad.axis1"] > 1.3 * b["pid.encoder_error_max_mrad.axis1"]
    monkeypatch.setattr(scara_mod, "GEAR_ERROR_RAD", tuple(2 * a for a in scara_mod.GEAR_ERROR_RAD))
    doubled = reproduce_scara(trials=1, speed_mm_s=150.0, bus=False)
    d = {r.key: r for r in doubled.rows}
    assert d["tcp_error_max_mm.gear_error_only"].emulated == pytest.approx(
        2 * b["tcp_error_max_mm.gear_error_only"], rel=0.15)
    assert all(r.published is None for r in doubled.rows)
    assert math.isfinite(d["tcp_error_max_mm.pid"].emulated)


def test_bad_input_is_refused_naming_it() -> None:
    res = CliRunner().invoke(app, ["scara", "--trials", "0"])
    assert res.exit_code == 2 and "trials" in res.output
    res = CliRunner().invoke(app, ["scara", "--speed-mm-s", "-5"])
    assert res.exit_code == 2 and "speed_mm_s" in res.output
