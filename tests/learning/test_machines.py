"""``servonet learn`` beyond the gantry (issue 16: "It works on every shipped machine, not only
the SCARA"): the fin actuator, whose loop the master closes itself in cyclic synchronous torque
(CiA 402-2 clause 16, master/machines/fin_actuator.toml), and the pmlm linear-motor stage,
whose table once did nothing; and the same figures from every process.

- cst (fin): L from the master's own loop (the I-PD of the file's controller table on its
  identified model, thesis 3.12 and 4.58-4.66, with the bus's one-cycle delay,
  master.controllers.config.BUS_DELAY_CYCLES), the table added to the loop's current of the
  cycle it belongs to; the error falls over trials and the norm is reported.
- pmlm: the learned table moves the error as the model says (response gain near 1), and a
  machine file whose factor group is not the drive's (CiA 402-2 0x608F, 0x6092, 0x6076; the
  pmlm file's old 60 000 mN m over a 1 mm feed) is refused, naming the key and the factor,
  before any trial.
- A simulated-time run is a function of its inputs: two processes with different
  PYTHONHASHSEED (str hashing, set and dict-of-set orders) print the same figures.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.app import app
from cli.learn import prepared_data
from emulator.bench import Bench, make_bench
from emulator.machine_file import parse_machine
from master.learning import (
    Motion,
    Move,
    ProcessSensitivity,
    loop_lag_s,
    response_gain,
    run_trial,
    wait_repetition_phase,
)

ROOT = Path(__file__).resolve().parents[2]
MACHINES = ROOT / "master" / "machines"


def _learn(tmp: Path, machine: Path, trials: int, *extra: str) -> dict[str, Any]:
    out = tmp / f"{machine.stem}.json"
    res = CliRunner().invoke(app, ["learn", "--config", str(machine), "--trials", str(trials),
                                   "--json", str(out), *extra])
    assert res.exit_code == 0, res.output
    doc: dict[str, Any] = json.loads(out.read_text())
    return doc


def _bench(machine: str) -> Bench:
    data, _ = prepared_data(tomllib.loads((MACHINES / f"{machine}.toml").read_text()))
    bench = make_bench(parse_machine(data, machine))
    for ax in bench.master.axes.values():
        ax.loop_follows_setpoint = True
    bench.bring_up()
    return bench


# --- cst: the fin actuator ---------------------------------------------------------------------
def test_fin_cst_loop_learns_the_error_away_and_reports_the_norm(tmp_path: Path) -> None:
    """The fin's I-PD lags its set-point by (k1/ki) x velocity (its reference enters through the
    integral alone): some 500 um of nut travel on the default motion. The table, added to the
    loop's current, takes it away within three trials; the norm is the master loop's."""
    doc = _learn(tmp_path, MACHINES / "fin_actuator.toml", 3)
    peaks = doc["following_error_peak_um_by_trial"]["FIN"]
    assert peaks[0] > 300.0  # the I-PD's ramp lag, unlearned
    assert peaks[-1] < peaks[0] / 10.0, peaks
    assert all(b < a for a, b in zip(peaks, peaks[1:], strict=False)), peaks
    rms = doc["following_error_rms_um_by_trial"]["FIN"]
    assert rms[-1] < rms[0] / 20.0, rms
    assert 0.0 < doc["convergence_norm"]["FIN"] < 1.0
    # the first table acted as the model of the master's loop says
    assert 0.8 < doc["response_gain_by_trial"]["FIN"][0] < 1.2, doc["response_gain_by_trial"]
    assert doc["stopped"] == []
    assert any("0x6071" in n for n in doc["notes"])


def test_fin_with_the_thesis_pid_learns_as_its_model_says(tmp_path: Path) -> None:
    """The same fin with the thesis's PID (4.75-4.85, law = "pid", Tustin with the derivative
    filter): the model of L is that loop's (the PID on the error does not lag a ramp, so the
    default motion runs at half the velocity limit) and the first table acts as it says."""
    text, n = re.subn(r'^law = "state_feedback".*$', 'law = "pid"',
                      (MACHINES / "fin_actuator.toml").read_text(), flags=re.M)
    assert n == 1
    path = tmp_path / "fin_pid.toml"
    path.write_text(text)
    doc = _learn(tmp_path, path, 2)
    assert "half the lowest velocity limit (0.125 m/s)" in doc["motion"]
    assert 0.8 < doc["response_gain_by_trial"]["FIN"][0] < 1.2, doc["response_gain_by_trial"]
    rms = doc["following_error_rms_um_by_trial"]["FIN"]
    assert rms[1] < rms[0] / 5.0, rms
    assert 0.0 < doc["convergence_norm"]["FIN"] < 1.0


def test_fin_table_entry_acts_in_step_with_its_cycle_as_the_loop_model_says() -> None:
    """A 10-cycle force pulse at entry i0 of the fin's table: nothing changes before sample
    i0 + 1 (the entry goes out with the current of cycle i0, acting from SYNC i0 + 1), and the
    change is the model's (ProcessSensitivity.from_loop: I-PD, identified plant, one cycle of
    bus delay) in size and without a shift."""
    bench = _bench("fin_actuator")
    m = bench.master
    ax = m.axes["FIN"]
    model = ProcessSensitivity.from_loop(ax)
    motion = Motion((Move({"FIN": 0.0156}, 0.04), Move({"FIN": 0.0}, 0.04)), 0.2)
    i0 = 200  # on the way out, at constant velocity

    async def trials() -> tuple[Any, Any]:
        await wait_repetition_phase(m)
        await run_trial(m, motion, {})  # the first after homing starts from another state
        await m.wait_for_cycles(300)
        await wait_repetition_phase(m)
        a = await run_trial(m, motion, {})
        n = len(a.errors_m["FIN"])
        pulse = np.zeros(n)
        pulse[i0:i0 + 10] = 50.0
        await m.wait_for_cycles(300)
        await wait_repetition_phase(m)
        b = await run_trial(m, motion, {"FIN": pulse}, n)
        return a, b

    a, b = bench.run(trials())
    de = b.errors_m["FIN"] - a.errors_m["FIN"]
    count_m = 1.0 / ax.cpm  # the 10-bit motor encoder: 2.93 um of nut travel
    assert np.max(np.abs(de[:i0])) <= 6 * count_m  # the trial's own repeatability, no more
    assert np.max(np.abs(de[i0 + 1:i0 + 30])) > 6 * count_m
    gain = response_gain(model, a, b, "FIN")
    assert 0.8 < gain < 1.25, gain
    predicted = -model.response(b.forces_n["FIN"])
    fit = {lag: float(np.dot(np.roll(predicted, lag), de)) for lag in range(-3, 4)}
    assert max(fit, key=lambda lag: fit[lag]) == 0, fit


def test_loop_lag_of_the_i_pd_is_k1_over_ki() -> None:
    """The I-PD's ramp error (thesis 4.58: reference through the integral) is v k1/ki; in the
    record's terms (sample i the position one cycle after set-point i) one cycle less. The
    default motion is slowed to keep it within a quarter of the following-error window."""
    bench = make_bench(parse_machine(tomllib.loads((MACHINES / "fin_actuator.toml").read_text()),
                                     "fin"))
    ax = bench.master.axes["FIN"]
    assert ax.loop is not None
    g = ax.loop.design.state_feedback
    assert loop_lag_s(ax) == pytest.approx(g.k1 / g.ki - bench.master.cycle_s, rel=1e-3)


# --- pmlm: the table acts as the model says ------------------------------------------------------
def test_pmlm_table_acts_as_its_model_says(tmp_path: Path) -> None:
    """The measured error change from trial 1 to 2 is the model's prediction for the table
    change (response gain near 1: before the file's factor group was the drive's it was
    1.6e-4, and the learning stopped), and the error falls."""
    doc = _learn(tmp_path, MACHINES / "pmlm.toml", 2)
    gain = doc["response_gain_by_trial"]["X"][0]
    assert 0.8 < gain < 1.2, gain
    peaks = doc["following_error_peak_um_by_trial"]["X"]
    rms = doc["following_error_rms_um_by_trial"]["X"]
    assert peaks[1] < peaks[0] / 3.0 and rms[1] < rms[0] / 5.0, (peaks, rms)
    assert doc["stopped"] == []


def test_a_factor_group_other_than_the_drives_is_refused(tmp_path: Path) -> None:
    """The pmlm file as it was: 0x6076 = 60 000 mN m over a 1 mm "revolution" is 377 N per
    mille to the master, while the drive (one metre a revolution for a linear motor, rated force
    / 2 pi) applies 0.06 N: every table entry 1/6283 of what the model says."""
    text = (MACHINES / "pmlm.toml").read_text()
    for key, old in (("encoder_increments", 1000), ("feed_um", 1000), ("rated_torque_mnm", 60_000)):
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {old}", text, flags=re.M)
        assert n == 1, key
    path = tmp_path / "pmlm_old.toml"
    path.write_text(text)
    res = CliRunner().invoke(app, ["learn", "--config", str(path), "--trials", "2"])
    assert res.exit_code == 2, res.output
    out = " ".join(res.output.split())
    assert "axes.X.scaling" in out and "0.0001592 times" in out, out


def test_the_first_trial_after_homing_is_not_a_repetition() -> None:
    """Why learning runs the motion once before trial 1 (master.learning.learn, warmup): on the
    pmlm stage the return stops with its 33 N of Coulomb friction stuck and the drive's velocity
    integrator holding what it held; homing (method 37, no motion) leaves neither. The start
    of the first run after homing differs from the second by tens of um, the second and third
    agree to the encoder's count."""
    bench = _bench("pmlm")
    m = bench.master
    motion = Motion((Move({"X": 0.2}, 0.5), Move({"X": 0.0}, 0.5)), 0.2)

    async def three() -> list[Any]:
        out: list[Any] = []
        for _ in range(3):
            await wait_repetition_phase(m)
            out.append(await run_trial(m, motion, {}, out[0].errors_m["X"].size if out else None))
            await m.wait_for_cycles(300)
        return out

    first, second, third = (t.errors_m["X"] for t in bench.run(three()))
    start = slice(0, 60)
    assert np.max(np.abs(second[start] - first[start])) > 30e-6
    assert np.max(np.abs(third - second)) <= 2e-6


# --- determinism ---------------------------------------------------------------------------------
def test_the_same_learn_prints_the_same_figures_in_every_process(tmp_path: Path) -> None:
    """Simulated time, so nothing of the host may enter: the default gantry's learn (two trials)
    in two fresh processes with different string-hash seeds gives identical JSON."""
    docs = []
    for seed in ("0", "4242"):
        out = tmp_path / f"r{seed}.json"
        env = {**os.environ, "PYTHONHASHSEED": seed}
        res = subprocess.run([sys.executable, "-c", "from cli.app import app; app()", "learn",
                              "--trials", "2", "--json", str(out)], cwd=ROOT, env=env,
                             capture_output=True, text=True, check=False)
        assert res.returncode == 0, res.stdout + res.stderr
        docs.append(json.loads(out.read_text()))
    assert docs[0] == docs[1]
    assert docs[0]["following_error_rms_um_by_trial"]["X1"][0] > 0.0
