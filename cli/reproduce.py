"""``servonet reproduce``: a seed machine's published results, run on its emulated machine.

Only the options live here; the emulator, the master and matplotlib are imported when a
command runs, so ``servonet --help`` does not load them.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(help="Reproduce a seed machine's published results on the emulated machine.",
                  no_args_is_help=True)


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
    from rich.console import Console

    from emulator.machine_file import load_machine
    from emulator.reproduce.fin import plot_fin, reproduce_fin
    from emulator.reproduce.rows import print_table, write_json
    from master.config import ConfigError

    console = Console()
    if console.width < 110:  # the row keys and four numbers need that much
        console = Console(width=110)
    try:
        machine = load_machine(config) if config is not None else None
        result = reproduce_fin(machine, step_deg=step_deg, loaded_window_s=loaded_window_s)
    except (ConfigError, ValueError) as exc:
        console.print(f"[bold red]error:[/bold red] {exc}")
        sys.exit(2)
    print_table(console, "fin_actuator", result.rows,
                f"fin actuator: thesis vs emulation ({step_deg:g} deg step)")
    if json_path is not None:
        write_json(json_path, "fin_actuator", result.rows)
    if plot_path is not None:
        plot_fin(result, plot_path)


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
    from rich.console import Console

    from emulator.machine_file import load_machine
    from emulator.reproduce.pmlm import plot_pmlm, reproduce_pmlm
    from emulator.reproduce.rows import print_table, write_json
    from master.config import ConfigError

    console = Console()
    if console.width < 110:
        console = Console(width=110)
    try:
        machine = load_machine(config) if config is not None else None
        result = reproduce_pmlm(machine, load_step_n=load_step_n, ilc_trials=ilc_trials)
    except (ConfigError, ValueError) as exc:
        console.print(f"[bold red]error:[/bold red] {exc}")
        sys.exit(2)
    print_table(console, "pmlm", result.rows, "linear-motor stage: the book vs emulation")
    console.print("ilc.tracking_error_max_um by iteration: "
                  + ", ".join(f"{v:.1f}" for v in result.ilc_max_um), soft_wrap=True)
    if json_path is not None:
        write_json(json_path, "pmlm", result.rows)
        import json

        doc = json.loads(json_path.read_text())
        doc["ilc_tracking_error_max_um_by_iteration"] = [float(v) for v in result.ilc_max_um]
        json_path.write_text(json.dumps(doc, indent=2) + "\n")
    if plot_path is not None:
        plot_pmlm(result, plot_path)
