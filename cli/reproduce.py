"""``servonet reproduce``: a seed machine's published results, run on its emulated machine.

Only the options live here; the emulator, the master and matplotlib are imported when a
command runs, so ``servonet --help`` does not load them.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from emulator.reproduce.rows import Series

app = typer.Typer(help="Reproduce a seed machine's published results on the emulated machine.",
                  no_args_is_help=True)


def _report(machine: str, title: str, config: Path | None, json_path: Path | None,
            plot_path: Path | None, run: Callable[[Any], Any], plot: Callable[[Any, Path], None],
            series: Callable[[Any], Sequence[Series]] | None = None) -> None:
    """Run a reproduction on the machine file (the shipped one without ``config``), print its
    rows and series, write the JSON and the PNG; a bad machine file exits 2 naming the key."""
    from rich.console import Console

    from emulator.machine_file import load_machine
    from emulator.reproduce.rows import print_table, write_json
    from master.config import ConfigError

    console = Console()
    if console.width < 110:  # the row keys and four numbers need that much
        console = Console(width=110)
    try:
        result = run(load_machine(config) if config is not None else None)
    except (ConfigError, ValueError) as exc:
        console.print(f"[bold red]error:[/bold red] {exc}")
        sys.exit(2)
    print_table(console, machine, result.rows, title)
    listed = series(result) if series is not None else ()
    for key, values, unit in listed:
        console.print(f"{key} ({unit}): " + ", ".join(f"{v:.3g}" for v in values), soft_wrap=True)
    if json_path is not None:
        write_json(json_path, machine, result.rows, listed, getattr(result, "facts", None))
    if plot_path is not None:
        plot(result, plot_path)


@app.callback()
def _reproduce() -> None:
    """Reproductions of the source documents' experiments."""


@app.command()
def fin(
    step_deg: Annotated[float, typer.Option(
        "--step-deg", help="the step of every experiment, deg (the thesis's 12; another step has "
                           "no published figures)")] = 12.0,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the rows here (JSON)")] = None,
    plot_path: Annotated[Path | None, typer.Option(
        "--plot", help="write a PNG: both controllers' steps and currents, the loaded runs")] = None,
    config: Annotated[Path | None, typer.Option(
        help="the machine file (default: the shipped master/machines/fin_actuator.toml)")] = None,
    loaded_window_s: Annotated[float, typer.Option(
        "--loaded-window-s", help="length of the loaded runs, s (the thesis's 0-4 s; its RMS "
                                  "current is published for 4 s only)")] = 4.0,
) -> None:
    """The fin actuator thesis: identification, PID against state feedback, backlash, the
    spring load with and without dual-sensor compensation."""
    from emulator.reproduce.fin import plot_fin, reproduce_fin

    _report("fin_actuator", f"fin actuator: thesis vs emulation ({step_deg:g} deg step)", config,
            json_path, plot_path,
            lambda m: reproduce_fin(m, step_deg=step_deg, loaded_window_s=loaded_window_s), plot_fin)


@app.command()
def pmlm(
    json_path: Annotated[Path | None, typer.Option("--json", help="write the rows here (JSON)")] = None,
    plot_path: Annotated[Path | None, typer.Option(
        "--plot", help="write a PNG: the relay limit cycles and their fits, the observer, the "
                       "sliding controller, the learning by iteration")] = None,
    config: Annotated[Path | None, typer.Option(
        help="the machine file (default: the shipped master/machines/pmlm.toml)")] = None,
    load_step_n: Annotated[float, typer.Option(
        "--load-step-n", help="the load step of the observer experiment, N (the book gives no "
                              "size; 4 N by default)")] = 4.0,
    ilc_trials: Annotated[int, typer.Option(
        "--ilc-trials", help="learning trials (the book's figure is at 50)")] = 50,
) -> None:
    """The book's linear-motor stage: relay auto-tuning, the disturbance observer, adaptive
    robust (sliding) control, learning control (on the sampled model of the stage)."""
    from emulator.reproduce.pmlm import plot_pmlm, reproduce_pmlm

    _report("pmlm", "linear-motor stage: the book vs emulation", config, json_path, plot_path,
            lambda m: reproduce_pmlm(m, load_step_n=load_step_n, ilc_trials=ilc_trials), plot_pmlm,
            lambda r: [("ilc.tracking_error_max_um_by_iteration", r.ilc_max_um, "um")])


@app.command()
def scara(
    trials: Annotated[int, typer.Option("--trials", help="learning trials (the report's end-effector "
                                                        "figure is after 8)")] = 8,
    speed_mm_s: Annotated[float, typer.Option(
        "--speed-mm-s", help="peak tool speed of the straight line, mm/s (the report's 200; another "
                             "speed has no published figures)")] = 200.0,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the rows here (JSON)")] = None,
    plot_path: Annotated[Path | None, typer.Option(
        "--plot", help="write a PNG: error per axis for PID and the last trial, the error by "
                       "trial, the TCP path error")] = None,
    config: Annotated[Path | None, typer.Option(
        help="the machine file (default: the shipped master/machines/scara.toml)")] = None,
) -> None:
    """The SCARA ILC report: PID, friction and inverse-model feed-forward, and iterative learning
    control on the straight-line move (on the model of the three flexible joints)."""
    from emulator.reproduce.scara import plot_scara, reproduce_scara

    _report("scara", "SCARA robot: the ILC report vs emulation (joint model)", config, json_path,
            plot_path, lambda m: reproduce_scara(m, trials=trials, speed_mm_s=speed_mm_s), plot_scara,
            lambda r: [(f"ilc.encoder_error_max_mrad_by_trial.axis{j + 1}",
                        [b[j] for b in r.encoder_max_mrad_by_trial], "mrad") for j in range(3)])


@app.command("up-axis")
def up_axis(
    json_path: Annotated[Path | None, typer.Option("--json", help="write the rows here (JSON)")] = None,
    plot_path: Annotated[Path | None, typer.Option(
        "--plot", help="write a PNG: the 5000 mm/min profiles, qz of the productivity lines")] = None,
    config: Annotated[Path | None, typer.Option(
        help="the machine file (default: the shipped master/machines/up_axis.toml)")] = None,
    bus: Annotated[bool, typer.Option(
        "--bus/--no-bus", help="also run the 5000 mm/min, 50 m/s^3 line over the EtherCAT-like "
                               "bus at 16 kHz (about 15 s of wall time)")] = True,
) -> None:
    """The ultra-precision axis chapter: the cutting tests' surface profiles with and without
    input shaping and the guide's acceleration feed-forward, the line time (on the model of the
    machine with the master's loop code at 16 kHz; one line over the bus)."""
    from emulator.reproduce.up_axis import plot_up_axis, reproduce_up_axis

    _report("up_axis", "ultra-precision axis: the chapter vs emulation", config, json_path,
            plot_path, lambda m: reproduce_up_axis(m, bus=bus), plot_up_axis)
