"""The fin actuator thesis, reproduced: its experiments on the emulated machine, over the bus.

Every experiment is a fresh bench (:func:`emulator.bench.make_bench`: the drive, the CAN bus
and the master on one simulated clock) of ``master/machines/fin_actuator.toml``: NMT and SDO
boot, enable, then the master's own loop in cyclic torque (:mod:`master.controllers`) at 1 kHz
on the positions the drive returns by PDO. The thesis's experiments (seed-machines.md, Fin
actuator, 2.3):

- identification: the PRBS current of ``[axes.FIN.controller.identification]`` open loop, and
  :func:`master.controllers.identification.identify_inertia` on the motor-derived angle (the
  fin's 10-bit encoder, 0.35 deg per count, is too coarse at 1 kHz), against 281.6 /
  (0.02092 s^2 + s) deg/A;
- step: a 12 deg reference step through the +/-300 deg/s rate limiter, PID and state
  feedback (I-PD), no load, 0-0.5 s (Table 5.1). Overshoot and 1 % settling on the
  motor-derived angle (the controlled variable), peak and RMS current from the drive's
  measured current (0x6078) over the same 0-0.5 s (the document's assumption for the RMS
  window);
- backlash: the same step with the 5 N m/deg spring on the fin, state feedback, the readings of
  both encoders at 0.5 s (Fig 5.8: motor-derived 12.04 deg, fin 11.27 deg);
- loaded: the spring, state feedback, 0-4 s (Figs 5.12-5.14), without and with the
  dual-sensor compensation; the steady-state error is the step minus the fin encoder's mean
  over the last second, as the fin encoder sees it.

The gains rows are the master's design from the model in the machine file (pole placement,
:func:`master.controllers.config.design`). ``step_deg`` other than the thesis's 12 deg runs
every experiment at that step; the step-dependent rows then have no published value.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drives.plant.effects import Linkage, PositionSpring
from emulator.bench import Bench, make_bench
from emulator.machine_file import load_machine, plant_effects
from emulator.reproduce.rows import Row
from master.config import AxisConfig, MachineConfig, shipped_machine_path
from master.controllers.config import Design, design
from master.controllers.identification import IdentifiedModel, identify_inertia, prbs_current
from master.controllers.loop import AxisLoop

MACHINE_FILE = "fin_actuator.toml"
THESIS_STEP_DEG = 12.0
THESIS_SPRING_NM_DEG = 5.0  # the load rig's angular spring, linear within +/-40 deg
STEP_WINDOW_S = 0.5  # Table 5.1 and Fig 5.8 plot 0-0.5 s
LOADED_WINDOW_S = 4.0  # Figs 5.12-5.14
SETTLING_BAND = 0.01  # 1 % settling (Table 5.1)
STEADY_WINDOW_S = 1.0  # the last second of a loaded run is its steady state
HOLD_BEFORE_STEP_S = 0.02  # at rest under the closed loop before the step

#: (published value or None, unit, note) of each row key, the thesis's figures.
PUBLISHED: dict[str, tuple[float | None, str, str]] = {
    "identification.gain_deg_s_a": (281.6, "deg/(s A)", "(3.11) 281.6/(0.02092 s^2 + s)"),
    "identification.time_constant_s": (0.02092, "s", ""),
    "identification.delay_cycles": (None, "cycles", "bus: sent after SYNC k, acts from SYNC k+1"),
    "identification.vaf_pct": (None, "%", "thesis best 94.8 % (Box-Jenkins, measured)"),
    "pid.overshoot_pct": (8.3, "%", "Table 5.1"),
    "pid.peak_current_a": (11.65, "A", ""),
    "pid.rms_current_a": (0.5955, "A", ""),
    "pid.settling_s": (0.05, "s", "1 %"),
    "pid.derivative_filter_s": (None, "s", "not in the thesis: the smallest within the design radius"),
    "state_feedback.overshoot_pct": (None, "%", "published < 1 %"),
    "state_feedback.peak_current_a": (2.2, "A", ""),
    "state_feedback.rms_current_a": (0.2557, "A", ""),
    "state_feedback.settling_s": (0.05, "s", "1 %"),
    "state_feedback.k1": (7.3488, "A/deg", "placed from -150+/-150j, -180"),
    "state_feedback.k2": (0.0321, "A s/deg", ""),
    "state_feedback.h": (81.8187, "1/s", "the thesis divides k_i by the rounded 7.3488"),
    "backlash.motor_side_deg": (12.04, "deg", "Fig 5.8, at 0.5 s, 5 N m/deg load"),
    "backlash.fin_side_deg": (11.27, "deg", "fin encoder"),
    "loaded.uncompensated.steady_state_error_deg": (None, "deg", "visible (12 - 11.27 = 0.73 in Fig 5.8)"),
    "loaded.compensated.steady_state_error_deg": (0.0, "deg", "'no steady-state error'"),
    "loaded.compensated.rms_current_a": (5.0903, "A", "0-4 s"),
}
#: Rows over the whole loaded run: published for the thesis's 0-4 s only.
WINDOWED = ("loaded.compensated.rms_current_a",)
#: Rows that do not depend on the step: they keep their published value at any --step-deg.
STEP_INDEPENDENT = ("identification.", "state_feedback.k1", "state_feedback.k2", "state_feedback.h",
                    "pid.derivative_filter_s")


def default_fin_config() -> MachineConfig:
    return load_machine(shipped_machine_path(MACHINE_FILE))


def controlled_axis(config: MachineConfig) -> AxisConfig:
    """The machine's axis with a ``[controller]`` (the fin)."""
    for a in config.axes:
        if a.controller is not None:
            return a
    raise ValueError(f"{config.source or config.name}: no axis has a [controller] table")


def with_controller(config: MachineConfig, **changes: Any) -> MachineConfig:
    """The machine with its controlled axis's controller table changed (law, compensation...)."""
    axis = controlled_axis(config)
    assert axis.controller is not None
    new_axis = dataclasses.replace(axis, controller=dataclasses.replace(axis.controller, **changes))
    return dataclasses.replace(config, axes=tuple(new_axis if a is axis else a for a in config.axes))


def spring_effect(axis: AxisConfig, spring_nm_deg: float) -> PositionSpring:
    """The load rig's angular spring as the effect library's position spring on the joint's load
    coordinate (arm x angle): k_theta / arm^2, k_theta in N m/rad."""
    link = next((e for e in plant_effects(axis) if isinstance(e, Linkage)), None)
    if link is None:
        raise ValueError(f"axes.{axis.name}.plant.effects: a joint spring needs the linkage "
                         "(the arm turns N m/deg into N/m)")
    return PositionSpring(k_n_m=spring_nm_deg * (180.0 / math.pi) / link.arm_m**2)


@dataclass(frozen=True)
class Run:
    """One experiment's record, from the first cycle with the new reference (t = 0)."""

    t_s: np.ndarray
    target: float  # the reference step, deg
    reference: np.ndarray  # the shaped reference the law saw, deg
    motor_deg: np.ndarray  # motor-derived angle, deg
    fin_deg: np.ndarray  # fin encoder, deg
    current_a: np.ndarray  # the drive's measured current (0x6078), A
    command_a: np.ndarray  # the current the master sent, A
    #: the fin's true angle at the end (the plant's, which no sensor gives the master), deg
    fin_truth_deg: float = math.nan
    #: the motor's true position at the end, as a motor-derived angle (through the arm), deg
    motor_truth_deg: float = math.nan

    def at(self, t_s: float, values: np.ndarray, span_s: float = 0.05) -> float:
        """Mean of ``values`` over the ``span_s`` before ``t_s``."""
        sel = (self.t_s > t_s - span_s) & (self.t_s <= t_s + 1e-9)
        return float(np.mean(values[sel]))


def _bench(config: MachineConfig, spring_nm_deg: float) -> tuple[Bench, AxisLoop]:
    axis = controlled_axis(config)
    bench = make_bench(config, start_positions_m={a.name: 0.0 for a in config.axes})
    if spring_nm_deg:
        sim = bench.drives[axis.name].sim
        sim.set_effects([*plant_effects(axis), spring_effect(axis, spring_nm_deg)])
    loop = bench.master.axes[axis.name].loop
    assert loop is not None
    return bench, loop


def _record(loop: AxisLoop, target: float, bench: Bench) -> Run:
    rec = loop.record
    t = np.array([s.t_s for s in rec])
    axis = controlled_axis(bench.config)
    link = next((e for e in plant_effects(axis) if isinstance(e, Linkage)), None)
    truth = bench.drives[axis.name].sim.truth()
    arm = link.arm_m if link is not None else math.nan
    fin_truth, motor_truth = (math.degrees(q / arm) for q in (truth.load_position_m,
                                                               truth.motor_position_m))
    return Run(t - t[0], target, np.array([s.reference for s in rec]),
               np.array([s.motor for s in rec]),
               np.array([np.nan if s.load is None else s.load for s in rec]),
               np.array([np.nan if s.measured_current_a is None else s.measured_current_a
                         for s in rec]),
               np.array([s.current_a for s in rec]), fin_truth, motor_truth)


def run_step(config: MachineConfig, step: float, window_s: float, *, spring_nm_deg: float = 0.0) -> Run:
    """A reference step of ``step`` (the controller's unit) from rest, recorded ``window_s``."""
    bench, loop = _bench(config, spring_nm_deg)
    m = bench.master

    async def session() -> None:
        await m.boot()
        await m.enable()
        await bench.clock.sleep(HOLD_BEFORE_STEP_S)
        loop.record.clear()
        loop.recording = True
        loop.set_reference(loop.target + step)
        await bench.clock.sleep(window_s)
        loop.recording = False

    bench.run(session())
    return _record(loop, step, bench)


def identify_axis(config: MachineConfig) -> tuple[IdentifiedModel, Run]:
    """The PRBS of the controller table, open loop over the bus, and the fit on its response."""
    axis = controlled_axis(config)
    assert axis.controller is not None
    s = axis.controller.identification
    u = prbs_current(s.register_bits, s.clock_cycles, s.amplitude_a)
    bench, loop = _bench(config, 0.0)
    m = bench.master

    async def session() -> None:
        await m.boot()
        await m.enable()
        await bench.clock.sleep(HOLD_BEFORE_STEP_S)
        loop.record.clear()
        loop.recording = True
        loop.excite(u)
        await m.wait_cycles(lambda: not loop.exciting, len(u) * config.cycle_s + 1.0, "the PRBS")
        loop.recording = False

    bench.run(session())
    run = _record(loop, 0.0, bench)
    n = len(u)
    found = identify_inertia(run.command_a[:n], run.motor_deg[:n], config.cycle_s)
    return found, run


@dataclass(frozen=True)
class StepFigures:
    overshoot_pct: float
    peak_current_a: float
    rms_current_a: float
    settling_s: float


def step_figures(run: Run, window_s: float = STEP_WINDOW_S) -> StepFigures:
    """Overshoot and 1 % settling of the motor-derived angle, peak and RMS measured current over
    ``window_s`` from the step."""
    sel = run.t_s <= window_s + 1e-9
    y = run.motor_deg[sel]
    i = run.current_a[sel]
    step = run.target
    sign = 1.0 if step >= 0.0 else -1.0
    overshoot = 100.0 * max(0.0, float(np.max(sign * y)) - abs(step)) / abs(step)
    outside = np.nonzero(np.abs(y - step) > SETTLING_BAND * abs(step))[0]
    t = run.t_s[sel]
    settling = float(t[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(t) else (
        float("inf") if len(outside) else 0.0)
    return StepFigures(overshoot, float(np.max(np.abs(i))), float(np.sqrt(np.mean(i * i))), settling)


@dataclass(frozen=True)
class FinReproduction:
    rows: list[Row]
    design: Design
    identified: IdentifiedModel
    runs: dict[str, Run]
    step_deg: float


def reproduce_fin(config: MachineConfig | None = None, *, step_deg: float = THESIS_STEP_DEG,
                  spring_nm_deg: float = THESIS_SPRING_NM_DEG,
                  loaded_window_s: float = LOADED_WINDOW_S) -> FinReproduction:
    """Run the thesis's experiments (module docstring) and return the rows."""
    config = config or default_fin_config()
    if step_deg == 0.0:
        raise ValueError("--step-deg must not be 0 (overshoot and settling are relative to it)")
    if not loaded_window_s > STEP_WINDOW_S + STEADY_WINDOW_S / 2:
        raise ValueError(f"loaded_window_s ({loaded_window_s}) must leave a steady state after "
                         f"the {STEP_WINDOW_S} s step window")
    axis = controlled_axis(config)
    assert axis.controller is not None
    designed = design(axis.controller, config.cycle_s)
    identified, ident_run = identify_axis(config)
    runs = {"identification": ident_run}
    runs["pid"] = run_step(with_controller(config, law="pid", backlash_compensation=False), step_deg,
                           STEP_WINDOW_S)
    sf = with_controller(config, law="state_feedback", backlash_compensation=False)
    runs["state_feedback"] = run_step(sf, step_deg, STEP_WINDOW_S)
    runs["loaded.uncompensated"] = run_step(sf, step_deg, loaded_window_s, spring_nm_deg=spring_nm_deg)
    runs["loaded.compensated"] = run_step(with_controller(sf, backlash_compensation=True), step_deg,
                                          loaded_window_s, spring_nm_deg=spring_nm_deg)
    pid, sfig = step_figures(runs["pid"]), step_figures(runs["state_feedback"])
    unc, comp = runs["loaded.uncompensated"], runs["loaded.compensated"]
    end = loaded_window_s

    def steady_error(run: Run) -> float:
        return step_deg - run.at(end, run.fin_deg, STEADY_WINDOW_S)

    emulated = {
        "identification.gain_deg_s_a": identified.gain_per_s_a,
        "identification.time_constant_s": identified.time_constant_s,
        "identification.delay_cycles": float(identified.delay_cycles),
        "identification.vaf_pct": identified.vaf_pct,
        "pid.overshoot_pct": pid.overshoot_pct,
        "pid.peak_current_a": pid.peak_current_a,
        "pid.rms_current_a": pid.rms_current_a,
        "pid.settling_s": pid.settling_s,
        "pid.derivative_filter_s": designed.derivative_filter_s,
        "state_feedback.overshoot_pct": sfig.overshoot_pct,
        "state_feedback.peak_current_a": sfig.peak_current_a,
        "state_feedback.rms_current_a": sfig.rms_current_a,
        "state_feedback.settling_s": sfig.settling_s,
        "state_feedback.k1": designed.state_feedback.k1,
        "state_feedback.k2": designed.state_feedback.k2,
        "state_feedback.h": designed.state_feedback.h,
        "backlash.motor_side_deg": unc.at(STEP_WINDOW_S, unc.motor_deg),
        "backlash.fin_side_deg": unc.at(STEP_WINDOW_S, unc.fin_deg),
        "loaded.uncompensated.steady_state_error_deg": steady_error(unc),
        "loaded.compensated.steady_state_error_deg": steady_error(comp),
        "loaded.compensated.rms_current_a": float(np.sqrt(np.mean(comp.current_a**2))),
    }
    rows = fin_rows(emulated, step_deg=step_deg, spring_nm_deg=spring_nm_deg,
                    loaded_window_s=loaded_window_s)
    return FinReproduction(rows, designed, identified, runs, step_deg)


def fin_rows(emulated: dict[str, float], *, step_deg: float, spring_nm_deg: float,
             loaded_window_s: float) -> list[Row]:
    """The rows of the emulated figures, each beside the thesis's where the run was the
    thesis's: its 12 deg step and 5 N m/deg spring (and its 0-4 s for the loaded RMS)."""
    thesis_conditions = step_deg == THESIS_STEP_DEG and spring_nm_deg == THESIS_SPRING_NM_DEG
    rows = []
    for key, value in emulated.items():
        published, unit, note = PUBLISHED[key]
        off = not thesis_conditions and not key.startswith(STEP_INDEPENDENT)
        if off or (key in WINDOWED and loaded_window_s != LOADED_WINDOW_S):
            published, note = None, ""
        rows.append(Row(key, published, float(value), unit, note))
    return rows


def plot_fin(result: FinReproduction, path: Path) -> None:
    """Step responses and currents of both controllers; the loaded runs with and without
    compensation (fin encoder and motor-derived angle, and their currents)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex="col")
    r = result.runs
    (a_step, a_load), (a_cur, a_lcur) = axes
    for name, style in (("pid", "C3"), ("state_feedback", "C0")):
        run = r[name]
        sel = run.t_s <= STEP_WINDOW_S
        a_step.plot(run.t_s[sel], run.motor_deg[sel], style, label=f"{name} (motor-derived)")
        a_cur.plot(run.t_s[sel], run.current_a[sel], style, label=name)
    sel = r["state_feedback"].t_s <= STEP_WINDOW_S
    a_step.plot(r["state_feedback"].t_s[sel], r["state_feedback"].reference[sel], "k--", lw=0.8,
                label="rate-limited reference")
    a_step.set_ylabel("angle, deg")
    a_step.set_title(f"{result.step_deg:g} deg step, no load")
    a_cur.set_ylabel("current (0x6078), A")
    a_cur.set_xlabel("time, s")
    for name, style in (("loaded.uncompensated", "C1"), ("loaded.compensated", "C2")):
        run = r[name]
        label = name.split(".")[1]
        a_load.step(run.t_s, run.fin_deg, style, where="post", label=f"{label}: fin encoder")
        a_load.plot(run.t_s, run.motor_deg, style, lw=0.8, alpha=0.6, label=f"{label}: motor-derived")
        a_lcur.plot(run.t_s, run.current_a, style, label=label)
    a_load.axhline(result.step_deg, color="k", ls="--", lw=0.8)
    a_load.set_title(f"state feedback under the spring load ({result.step_deg:g} deg)")
    a_load.set_ylabel("angle, deg")
    a_lcur.set_ylabel("current (0x6078), A")
    a_lcur.set_xlabel("time, s")
    for a in axes.flat:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
