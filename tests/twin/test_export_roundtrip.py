"""Issue 14, item 5: the fitted model runs in the emulator, and re-emulated it matches the trace.

The loop, all on simulated time: a machine whose X1 hides a cable-chain spring (300 N/m), worn
guides (Coulomb friction 20 N where the machine file says 12 N) and another motor's cogging
(6 N every 5 mm, two per screw turn, where the file has 1.5 N every 2.5 mm) is recorded twice by the
emulator's bus trace (an estimation and a validation session, other strokes and speeds);
``servonet twin fit`` reads the estimation trace with the *nominal* machine file the user has,
validates on the other trace and exports the fitted plant into that file; the validation
session is run again on the exported machine and its trace compared with the recorded one.

The noise floor. The emulator has no noise source a file can seed, but its drive force carries
the chatter of the encoder's quantisation through the velocity loop, deterministic and
sensitive to the sub-count path. So the floor is the same validation session re-emulated on
the *true* machine with 3 g more on X1 (1e-4 of its moving mass, below anything the trace can
resolve): what re-running the recording with another seed would give. The twin's model must
land within 2x of it, and the nominal machine, re-emulated alike, must not (the check can fail).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.app import app
from emulator.machine_file import load_machine
from tests.twin.trace_session import VALIDATION_MOVES, record, write_machine
from twin.metrics import relerr
from twin.trace import load_trace

TRUE_EFFECTS = {
    "coulomb_friction": {"fc_n": 20.0},
    "viscous_friction": {"fv_n_s_m": 30.0},
    "cogging": {"amplitude_n": 6.0, "period_m": 0.005, "phase_rad": 0.7},
    "position_spring": {"k_n_m": 300.0},
}
LOAD_MASS_KG = 22.5
#: the motor's rotor reflected through the 10 mm screw: 0.25e-4 kg m^2 x (2 pi / 0.01 m)^2
MOTOR_MASS_KG = 0.25e-4 * (2 * 3.141592653589793 / 0.01) ** 2
IMPERCEPTIBLE_KG = 1e-4 * (LOAD_MASS_KG + MOTOR_MASS_KG)


def _u(recorded: Path, emulated: Path, machine: Path) -> float:
    """Relative error (%) of the re-emulated torque actual against the recorded one, over the
    csp run (the same session: the same cycles)."""
    config = load_machine(machine)
    a = load_trace(recorded, config, "X1")
    b = load_trace(emulated, config, "X1")
    assert a.n == b.n
    return relerr(a.vir, b.vir)


@pytest.fixture(scope="module")
def loop(tmp_path_factory: pytest.TempPathFactory, nominal_machine: Path,
         nominal_validation_trace: Path) -> dict[str, object]:
    d = tmp_path_factory.mktemp("roundtrip")
    true = write_machine(d / "true.toml", TRUE_EFFECTS, LOAD_MASS_KG)
    nominal = nominal_machine
    est = record(true, d / "est.log")
    val = record(true, d / "val.log", VALIDATION_MOVES)
    res = CliRunner().invoke(app, [
        "twin", "fit", str(est), "--config", str(nominal), "--axis", "X1", "--validate", str(val),
        "--json", str(d / "R.json"), "--export", str(d / "twin.toml"), "--quiet"])
    assert res.exit_code == 0, res.output
    report = json.loads((d / "R.json").read_text())
    reemulated = record(d / "twin.toml", d / "val_twin.log", VALIDATION_MOVES)
    floor_machine = write_machine(d / "true_3g.toml", TRUE_EFFECTS, LOAD_MASS_KG + IMPERCEPTIBLE_KG)
    floor_trace = record(floor_machine, d / "val_floor.log", VALIDATION_MOVES)
    u = {"u_twin": _u(val, reemulated, nominal), "u_floor": _u(val, floor_trace, nominal),
         "u_nominal": _u(val, nominal_validation_trace, nominal)}
    print("validation u, %: " + ", ".join(f"{k[2:]} {v:.3g}" for k, v in u.items())
          + f"; fitted {report['final']['params']}")
    return {"report": report, "export": d / "twin.toml", "nominal": nominal, **u}


def _final(report: dict) -> dict[str, dict[str, float]]:
    return {e["name"]: e["params"] for e in report["final"]["model"]["effects"]}


def test_the_hidden_effects_are_named_with_their_parameters(loop: dict) -> None:
    final = _final(loop["report"])
    assert final["position_spring"]["k_n_m"] == pytest.approx(300.0, rel=0.25)
    assert final["coulomb_friction"]["fc_n"] == pytest.approx(20.0, rel=0.25)
    assert final["cogging"]["amplitude_n"] == pytest.approx(6.0, rel=0.25)
    assert final["cogging"]["period_m"] == pytest.approx(0.005, rel=0.02)
    assert set(final) == set(TRUE_EFFECTS)  # every cause named, none the machine lacks
    # the spring rests where the plant's does: the homing shift of 0x6064 was taken out
    assert abs(final["position_spring"].get("q0_m", 0.0)) < 0.01
    moving_kg = loop["report"]["final"]["model"]["mass_kg"]
    assert moving_kg == pytest.approx(LOAD_MASS_KG + MOTOR_MASS_KG, rel=0.1)


def test_the_export_is_the_config_with_the_axis_plant_replaced(loop: dict) -> None:
    exported = load_machine(loop["export"])  # what `servonet demo --config` loads
    nominal = load_machine(loop["nominal"])
    a, b = exported.axes[0], nominal.axes[0]
    assert {e.name for e in a.plant.effects} == set(_final(loop["report"]))
    assert a.plant.mass_kg == pytest.approx(loop["report"]["final"]["model"]["mass_kg"] - MOTOR_MASS_KG)
    for field in ("node_id", "mode", "scaling", "limits", "motor", "homing", "pdo", "feedforward"):
        if field == "feedforward":  # completed from each file's own plant by the emulator
            assert a.feedforward.velocity == b.feedforward.velocity
            continue
        assert getattr(a, field) == getattr(b, field), field
    # the controller is the recorded drive's, whatever mass was fitted
    from emulator.build import drive_axis_config

    assert drive_axis_config(a, exported.cycle_s).gains() == drive_axis_config(b, nominal.cycle_s).gains()


def test_the_reemulated_trace_matches_the_recording(loop: dict) -> None:
    u_twin, u_floor, u_nominal = loop["u_twin"], loop["u_floor"], loop["u_nominal"]
    assert u_floor > 1.0  # the chatter is there: the floor is not a trivial zero
    assert u_twin <= 2.0 * u_floor, (u_twin, u_floor)
    assert u_nominal > 2.0 * u_floor, (u_nominal, u_floor)
