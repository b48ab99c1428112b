"""``servonet tune``: identify an axis on its machine, over the bus, on simulated time.

``servonet tune relay --config FILE --axis X`` runs the book's two-channel relay experiment
(master/controllers/relay_tuning.py: a relay on the error and one on its integral, two
experiments of different heights, a least-squares sinusoid through each limit cycle, Tp, f1, f2
by the book's formulas 3.13) on the emulated axis: the machine file's drive, the CAN bus and
the master on one simulated clock, the relay in the master acting on the torque set-point
(CiA 402 cyclic synchronous torque, 0x6071) on the positions the drive returns by PDO (0x6064).

The axis is tuned on its own: the file's other axes and its ``[gantry]`` coupling are left out
(a relay experiment moves one axis), and the axis runs in cst whatever its file's mode. In
torque the command is a force: no electrical damping, so Kp is infinite and the viscous
friction is all of f2; the JSON gives ``tp_s`` and ``kp`` of the linear model with the viscous
friction as its damping (Kp = 1/f2, Tp = b/f2), ``f1`` (A), ``f2`` (A s/m), and the same in
the axis's mechanics: ``mass_kg`` (b times the force per ampere), ``coulomb_n``,
``viscous_n_s_m``; and the gains: the PID placed on the identified model
(:func:`master.controllers.pid.place_pid`) and the friction feed-forward f1 sgn(v) + f2 v.

Only the options live here; the emulator and scipy are imported when the command runs.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(help="Identify an axis on its emulated machine.", no_args_is_help=True)

#: The relay heights, as fractions of the axis's continuous current: experiment 1 (h1, h2),
#: experiment 2 (h1, h2). h2 must exceed the Coulomb level (the book: a limit cycle needs
#: h2 > f1); the two h2 set the two cycles' a w apart, f1 being their intercept.
DEFAULT_HEIGHTS = (0.03, 0.0125, 0.03, 0.0085)
RECORD_S = 15.0
SETTLE_S = 7.0
TUNE_BANDWIDTH_HZ = 20.0


@app.callback()
def _tune() -> None:
    """Identification experiments on the emulated machine."""


def _single_axis_data(data: dict[str, Any], axis: str) -> dict[str, Any]:
    """The machine file's data with ``axis`` alone, in cst, its loop the master's."""
    import copy

    if axis not in data.get("axes", {}):
        raise KeyError(axis)
    out = copy.deepcopy(data)
    out.pop("gantry", None)
    a = out["axes"][axis]
    out["axes"] = {axis: a}
    a["mode"] = "cst"
    a["pdo"] = {"rpdo": [["controlword", "target_torque"]],
                "tpdo": [["statusword", "position_actual_value", "current_actual_value"]]}
    # a placeholder law: the relay replaces it for the experiment (the poles are never used)
    a["controller"] = {"law": "state_feedback", "unit": "m",
                       "poles_1_s": [[-12.0, 0.0], [-11.0, 0.0], [-10.0, 0.0]],
                       "current_limit_a": float(a.get("motor", {}).get("max_current_a", 10.0)),
                       "model": {"gain_per_s_a": 1.0, "time_constant_s": 1.0},
                       "pid": {"kp_a_per_unit": 0.0, "ki_a_per_unit_s": 0.0,
                               "kd_a_s_per_unit": 0.0, "derivative_filter_s": 0.001}}
    a.pop("homing", None)
    a.pop("shaping", None)
    return out


class _RelayLaw:
    """The relay in the place of the loop's law: ``step(reference, position)`` -> current."""

    def __init__(self, relay: Any) -> None:
        self.relay = relay

    def reset(self, position: float) -> None:
        self.relay.reset()

    def step(self, reference: float, position: float) -> float:
        return float(self.relay.step(reference - position))


def _relay_on_bench(config: Any, axis: str, heights: Any, centre_m: float, record_s: float,
                    settle_s: float) -> tuple[Any, Any, Any]:
    """One experiment: a fresh bench, boot, enable, the relay in the loop's place for
    ``record_s``; (t, e, the fitted cycle)."""
    import numpy as np

    from emulator.bench import make_bench
    from master.controllers.relay_tuning import TwoChannelRelay, fit_sinusoid, whole_periods

    bench = make_bench(config, start_positions_m={axis: centre_m})
    m = bench.master
    loop = m.axes[axis].loop
    assert loop is not None
    relay = TwoChannelRelay(heights, config.cycle_s)

    async def session() -> None:
        await m.boot()
        await m.enable()
        loop.law = _RelayLaw(relay)  # type: ignore[assignment]
        loop.hold(loop.position(m.axes[axis].loop_feedback_counts))
        relay.reset()
        loop.record.clear()
        loop.recording = True
        await bench.clock.sleep(record_s)
        loop.recording = False

    bench.run(session())
    t = np.array([s.t_s for s in loop.record])
    e = np.array([s.reference - s.motor for s in loop.record])
    tw, ew = whole_periods(t - t[0], e, settle_s)
    return t - t[0], e, fit_sinusoid(tw, ew)


def run_relay_tune(config_path: Path, axis: str, heights_a: tuple[float, float, float, float] | None
                   = None, *, record_s: float = RECORD_S, settle_s: float = SETTLE_S) -> dict[str, Any]:
    """The two experiments over the bus; the result as the JSON's mapping."""
    import tomllib

    from emulator.machine_file import drive_motor, parse_machine
    from master.config import ConfigError
    from master.controllers.config import BUS_DELAY_CYCLES
    from master.controllers.model import InertiaModel
    from master.controllers.pid import place_pid
    from master.controllers.relay_tuning import RelayHeights, identify_relay

    try:
        with config_path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("", f"machine file {str(config_path)!r} not found") from None
    try:
        single = _single_axis_data(data, axis)
    except KeyError:
        raise ConfigError("axes", f"no axis {axis!r} (has {', '.join(data.get('axes', {}))})",
                          str(config_path)) from None
    config = parse_machine(single, str(config_path))
    ax = config.axis(axis)
    motor = drive_motor(ax, config.source)
    force_per_a = float(motor.force_constant_n_a)
    continuous = float(ax.motor.params["continuous_current_a"])
    h = heights_a or tuple(f * continuous for f in DEFAULT_HEIGHTS)
    if len(h) != 4:
        raise ValueError(f"--heights: four values h1,h2,h1,h2 (A), got {len(h)}")
    heights = (RelayHeights(h[0], h[1]), RelayHeights(h[2], h[3]))
    centre = 0.5 * (ax.limits.position_min_m + ax.limits.position_max_m)
    records = [_relay_on_bench(config, axis, hh, centre, record_s, settle_s) for hh in heights]
    # the dead time from the sampled error to the force: the bus cycle (a target torque sent
    # after SYNC k acts from SYNC k+1, master/controllers/config.py), which the model's relay
    # does not have; uncorrected, the Y axis of the default gantry reads 3.5 N instead of 3.9 N
    # Coulomb and 12.7 instead of 11.7 N s/m viscous (true: 4 N, 10 N s/m)
    delay_s = BUS_DELAY_CYCLES * config.cycle_s
    found = identify_relay(heights, (records[0][2], records[1][2]), math.inf, delay_s)
    b = 0.5 * (found.b_1 + found.b_2)  # both real parts measure the mass: their mean
    kp = 1.0 / found.f2 if found.f2 > 0.0 else math.inf
    model = InertiaModel(b, max(found.f2, 1e-12), 1.0)
    w = 2.0 * math.pi * TUNE_BANDWIDTH_HZ
    gains = place_pid(model, (complex(-w, 0), complex(-0.7071 * w, 0.7071 * w),
                              complex(-0.7071 * w, -0.7071 * w)))
    return {
        "machine": config.name, "axis": axis, "command": "A (cst, 0x6071)",
        "heights_a": [list(map(float, (x.h1, x.h2))) for x in heights],
        "cycles": [{"amplitude_m": r[2].amplitude, "omega_rad_s": r[2].omega_rad_s,
                    "phase_rad": r[2].phase_rad, "rms_residual_m": r[2].rms_residual}
                   for r in records],
        "tp_s": b * kp if math.isfinite(kp) else None, "kp": kp if math.isfinite(kp) else None,
        "f1": found.f1, "f2": found.f2, "b_a_s2_m": b, "delay_s": delay_s,
        "force_per_a_n": force_per_a,
        "mass_kg": b * force_per_a, "coulomb_n": found.f1 * force_per_a,
        "viscous_n_s_m": found.f2 * force_per_a,
        "gains": {"kp_a_per_m": gains.kp, "ki_a_per_m_s": gains.ki, "kd_a_s_per_m": gains.kd,
                  "bandwidth_hz": TUNE_BANDWIDTH_HZ,
                  "friction_feedforward": {"coulomb_a": found.f1, "viscous_a_s_m": found.f2}},
        "_records": records,
    }


@app.command()
def relay(
    config: Annotated[Path, typer.Option(help="the machine file")],
    axis: Annotated[str, typer.Option(help="the axis to tune (alone, in cst)")],
    json_path: Annotated[Path | None, typer.Option("--json", help="write the result here")] = None,
    plot_path: Annotated[Path | None, typer.Option(
        "--plot", help="write a PNG: both limit cycles and their fitted sinusoids")] = None,
    heights: Annotated[str | None, typer.Option(
        help="h1,h2,h1,h2 of the two experiments, A (default: 1 %,1 % and 2 %,0.85 % of the "
             "axis's continuous current)")] = None,
) -> None:
    """The book's relay auto-tuning (two experiments) over the bus on simulated time."""
    from rich.console import Console

    from master.config import ConfigError

    console = Console()
    try:
        try:
            h = tuple(float(v) for v in heights.split(",")) if heights else None
        except ValueError:
            raise ValueError(f"--heights: expected h1,h2,h1,h2 in A, got {heights!r}") from None
        result = run_relay_tune(config, axis, h)  # type: ignore[arg-type]
    except (ConfigError, ValueError) as exc:
        console.print(f"[bold red]error:[/bold red] {exc}")
        sys.exit(2)
    records = result.pop("_records")
    for key in ("tp_s", "kp", "f1", "f2", "mass_kg", "coulomb_n", "viscous_n_s_m"):
        console.print(f"{key:>14} = {result[key]}")
    console.print(f"{'gains':>14} = {result['gains']}")
    if json_path is not None:
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    if plot_path is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(12, 4))
        for a, (t, e, fit), hh in zip(axes, records, result["heights_a"], strict=True):
            a.plot(t, e * 1e3, lw=0.8, label="error (limit cycle)")
            a.plot(t, fit(t) * 1e3, "--", lw=1.0, label=f"fit: a {fit.amplitude * 1e3:.3g} mm, "
                                                        f"w {fit.omega_rad_s:.3g} rad/s")
            a.set_title(f"h1 {hh[0]:.3g} A, h2 {hh[1]:.3g} A")
            a.set_xlabel("time, s")
            a.set_ylabel("mm")
            a.grid(True, alpha=0.3)
            a.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(plot_path, dpi=100)
        plt.close(fig)
