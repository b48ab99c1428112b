"""``servonet reproduce pmlm`` (emulator/reproduce/pmlm.py; issue 17; seed-machines.md 1.4, 1.6):
the book's linear-motor stage, master/machines/pmlm.toml, on its sampled model at 1 ms.

The targets are checked on the rows the command writes; then, with an input changed (the load
step, the machine file's friction and ripple, the relay simulation's true plant), the rows move
as the physics says.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from cli.reproduce import app
from emulator.machine_file import parse_machine
from emulator.reproduce.pmlm import (
    MACHINE_FILE,
    default_pmlm_config,
    reproduce_pmlm,
    stage_from_machine,
    stage_physics,
)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    tmp = tmp_path_factory.mktemp("pmlm")
    out, png = tmp / "r.json", tmp / "r.png"
    res = CliRunner().invoke(app, ["pmlm", "--json", str(out), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    assert "relay.sim.tp_s" in res.output
    return json.loads(out.read_text()), png


@pytest.fixture(scope="module")
def rows(cli_run: tuple[dict[str, Any], Path]) -> dict[str, dict[str, Any]]:
    return {r["key"]: r for r in cli_run[0]["rows"]}


def test_machine_file_is_the_observers_nominal_model() -> None:
    """pmlm.toml's motor and plant give Pn = 6.91e7 / (s (s + 136.5)) um/V (2.119): Kp =
    5.062e5 um/(V s), Tp = 7.326 ms (its header: the choice of this identification over the
    relay experiment's Tp = 0.073 s); 1 um encoder, 500 mm."""
    config = default_pmlm_config()
    axis = config.axis("X")
    phys, electrical, viscous = stage_physics(axis)
    assert phys.kp_m_s_v * 1e6 == pytest.approx(6.91e7 / 136.5, rel=1e-3)
    assert phys.tp_s == pytest.approx(1 / 136.5, rel=1e-3)
    assert electrical == pytest.approx(20 * 20 / 1.5) and viscous == 6.0
    assert axis.scaling.counts_per_m == 1e6
    assert axis.limits.position_max_m - axis.limits.position_min_m == 0.5
    assert config.cycle_s == 0.001
    assert MACHINE_FILE == "pmlm.toml"


def test_cli_writes_rows_with_true_values_and_the_plot(cli_run: tuple[dict[str, Any], Path],
                                                       rows: dict[str, dict[str, Any]]) -> None:
    doc, png = cli_run
    assert doc["machine"] == "pmlm"
    for key in ("relay.sim.tp_s", "relay.sim.f1", "relay.sim.f2", "dob.tracking_error_max_um",
                "no_dob.tracking_error_max_um", "sliding.tracking_error_max_um",
                "pid.tracking_error_max_um", "ilc.tracking_error_max_um_at_iteration_50"):
        assert {"key", "published", "emulated", "unit"} <= set(rows[key]), key
    assert [rows[k]["published"] for k in ("relay.sim.tp_s", "relay.sim.f1", "relay.sim.f2")] == [
        0.265, 0.5104, 0.0065]
    assert [rows[k]["true"] for k in ("relay.sim.tp_s", "relay.sim.f1", "relay.sim.f2")] == [
        0.2685, 0.5, 0.01]
    assert rows["pid.tracking_error_max_um"]["published"] == 15.0
    assert rows["ilc.tracking_error_max_um_at_iteration_50"]["published"] == 15.0
    assert len(rows["ilc.tracking_error_max_um_by_iteration"]["emulated"]) == 50
    assert png.stat().st_size > 20_000


def test_relay_targets(rows: dict[str, dict[str, Any]]) -> None:
    """Tp and f1 within 3 % of the true values, f2 within 0.01; on the stage itself the relay
    finds the machine file's Tp and Coulomb level (its Stribeck excess reads as a little more)."""
    for key, rel in (("relay.sim.tp_s", 0.03), ("relay.sim.f1", 0.03)):
        assert rows[key]["emulated"] == pytest.approx(rows[key]["true"], rel=rel)
    assert abs(rows["relay.sim.f2"]["emulated"] - rows["relay.sim.f2"]["true"]) <= 0.01
    assert rows["relay.stage.tp_s"]["emulated"] == pytest.approx(rows["relay.stage.tp_s"]["true"],
                                                                 rel=0.03)
    assert rows["relay.stage.f1_v"]["emulated"] == pytest.approx(rows["relay.stage.f1_v"]["true"],
                                                                 rel=0.05)


def test_observer_sliding_learning_targets(cli_run: tuple[dict[str, Any], Path],
                                           rows: dict[str, dict[str, Any]]) -> None:
    """1.6: the observer below 7 um and clearly better than without it under the same load step;
    sliding below the PID in the book's ratio (8 : 15) or better; learning falls and is at or
    below 15 um by the 50th iteration."""
    e = {k: r["emulated"] for k, r in rows.items()}
    assert e["dob.tracking_error_max_um"] < 7.0
    assert e["no_dob.tracking_error_max_um"] > 1.5 * e["dob.tracking_error_max_um"]
    assert e["sliding.tracking_error_max_um"] < 8.0 / 15.0 * e["pid.tracking_error_max_um"]
    assert rows["sliding.fc_hat_v"]["emulated"] == pytest.approx(rows["sliding.fc_hat_v"]["true"],
                                                                 rel=0.05)
    by_iteration = rows["ilc.tracking_error_max_um_by_iteration"]["emulated"]
    assert e["ilc.tracking_error_max_um_at_iteration_50"] <= 15.0
    assert by_iteration[-1] < 0.25 * by_iteration[0]
    assert max(by_iteration[25:]) < min(by_iteration[:5])


def _with_effects(data_changes: dict[str, Any]) -> Any:
    import tomllib
    from importlib import resources

    path = Path(str(resources.files("master.machines").joinpath(MACHINE_FILE)))
    with path.open("rb") as fh:
        data = tomllib.load(fh)
    data["axes"]["X"]["plant"]["effects"].update(data_changes)
    return parse_machine(data, str(path))


def test_the_rows_follow_the_load_and_the_friction() -> None:
    """A load step twice as large: without the observer the peak error grows with it (about
    linearly, the PID's stiffness), with it much less. Half the Coulomb friction: the relay finds
    half, the PID's breakaway error at the return falls, and the learning starts lower."""
    base = reproduce_pmlm(ilc_trials=2)
    heavy = reproduce_pmlm(load_step_n=8.0, ilc_trials=2)
    b = {r.key: r.emulated for r in base.rows}
    h = {r.key: r.emulated for r in heavy.rows}
    grow_no_dob = h["no_dob.tracking_error_max_um"] - b["no_dob.tracking_error_max_um"]
    grow_dob = h["dob.tracking_error_max_um"] - b["dob.tracking_error_max_um"]
    assert grow_no_dob > 5.0
    assert grow_dob < 0.6 * grow_no_dob
    light = reproduce_pmlm(_with_effects({"coulomb_friction": {"fc_n": 16.4}}), ilc_trials=2)
    lt = {r.key: r.emulated for r in light.rows}
    assert lt["relay.stage.f1_v"] == pytest.approx(16.4 / stage_physics(
        default_pmlm_config().axis("X"))[0].k2_n_v, rel=0.08)
    assert lt["pid.tracking_error_max_um"] < 0.8 * b["pid.tracking_error_max_um"]
    assert lt["ilc.tracking_error_max_um_at_iteration_1"] < b["ilc.tracking_error_max_um_at_iteration_1"]
    assert [r.published for r in light.rows if r.key.startswith("ilc.")] == [None, None]


def test_relay_rows_follow_the_true_plant() -> None:
    """Another true plant for the book's simulation: the rows follow it and lose the book's
    published figures (they are for 0.2685, 0.5, 0.01 only)."""
    r = reproduce_pmlm(ilc_trials=1, relay_true=(10.0, 0.15, 0.3, 0.02))
    rows = {x.key: x for x in r.rows}
    assert rows["relay.sim.tp_s"].emulated == pytest.approx(0.15, rel=0.03)
    # the describing function neglects the harmonics: a few % (the book's own case: 2 %)
    assert rows["relay.sim.f1"].emulated == pytest.approx(0.3, rel=0.05)
    assert abs(rows["relay.sim.f2"].emulated - 0.02) <= 0.01
    assert all(rows[k].published is None for k in ("relay.sim.tp_s", "relay.sim.f1", "relay.sim.f2"))


def test_stage_model_reads_the_machine_file() -> None:
    """Forces over K2, positions in um: the file's 32.85 N Coulomb is 0.238 V (the book's relay
    Coulomb level), the 4 N ripple 0.029 V; a linear motor is required."""
    st = stage_from_machine()
    assert st.fc == pytest.approx(0.238, rel=1e-3)
    assert math.hypot(st.ar1, st.ar2) == pytest.approx(4.0 / 138.031, rel=1e-3)
    assert st.counts_per_unit == 1.0
    import tomllib
    from importlib import resources

    path = Path(str(resources.files("master.machines").joinpath(MACHINE_FILE)))
    with path.open("rb") as fh:
        data = tomllib.load(fh)
    data["axes"]["X"]["motor"] = {"kind": "rotary", "torque_constant_nm_a": 0.5,
                                  "back_emf_v_s_rad": 0.5, "continuous_current_a": 3.0}
    with pytest.raises(ValueError, match="axes.X.motor.kind"):
        stage_from_machine(parse_machine(data, str(path)))


def test_cli_refuses_bad_input_naming_it() -> None:
    res = CliRunner().invoke(app, ["pmlm", "--ilc-trials", "0"])
    assert res.exit_code == 2
    assert "ilc_trials" in res.output
