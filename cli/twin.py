"""`servonet twin fit`: identify a plant from a measured closed-loop experiment.

The twin's modules are imported inside the command, so ``servonet --help`` does not load them.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from twin.defaults import MAX_STEPS

#: suffixes of a fieldbus trace (fieldbus.trace.can_trace.read_trace reads them)
TRACE_SUFFIXES = (".log", ".pcap", ".asc", ".blf")

app = typer.Typer(help="Digital twin: replay, diagnose and fit a plant to measured data.",
                  no_args_is_help=True)


@app.callback()
def _twin() -> None:
    """Digital twin commands."""


@app.command()
def fit(
    estimation: Annotated[
        Path, typer.Argument(help="estimation experiment: .mat (EMPS layout) or .csv, or a "
                             "fieldbus trace (candump .log, SocketCAN .pcap) with --config")],
    json_path: Annotated[Path, typer.Option("--json", help="write the report here (JSON)")],
    validate: Annotated[
        Path | None, typer.Option("--validate", help="validation experiment (of the same kind)")] = None,
    config: Annotated[Path | None, typer.Option(
        "--config", help="machine file (TOML) of a traced machine: PDO mapping, scaling, the "
                         "drive's [axes.X.loops] and [axes.X.feedforward]")] = None,
    axis: Annotated[str | None, typer.Option(
        "--axis", help="the traced axis (default: the machine's only axis)")] = None,
    export: Annotated[Path | None, typer.Option(
        "--export", help="write the --config machine file with the axis's [axes.X.plant] "
                         "replaced by the fitted model (servonet demo --config runs it)")] = None,
    plot_path: Annotated[
        Path | None, typer.Option("--plot", help="write a PNG report here")] = None,
    umax: Annotated[float, typer.Option("--umax", help="drive voltage limit, V")] = 10.0,
    ignore_known_disturbance: Annotated[bool, typer.Option(
        "--ignore-known-disturbance",
        help="drop pulses_N (known injected volts) from the replay, so the twin must find it",
    )] = False,
    max_steps: Annotated[int, typer.Option("--max-steps", help="most effects to add")] = MAX_STEPS,
    quiet: Annotated[bool, typer.Option("--quiet", help="no console summary")] = False,
) -> None:
    """Fit the rigid baseline, then add the effects the residual points at, one by one."""
    from rich.console import Console

    from twin import datasets
    from twin.diagnose import identify
    from twin.report import plot, print_summary, write_json

    # rich wraps at 80 columns when not on a terminal; the error table needs more
    console = Console(width=None if sys.stdout.isatty() else 120)
    traced = estimation.suffix.lower() in TRACE_SUFFIXES
    machine = axis_config = None
    coupled: tuple[str, ...] = ()
    est: datasets.Experiment
    val: datasets.Experiment | None
    try:
        if traced:
            from emulator.machine_file import load_machine
            from twin.trace import coupled_axes, find_axis, load_trace

            if config is None:
                raise ValueError(f"{estimation.name}: a fieldbus trace needs --config, the machine "
                                 "file that says what its PDOs carry and what the drive's loops are")
            machine = load_machine(config)
            if axis is None:
                if len(machine.axes) != 1:
                    raise ValueError("--axis: the machine has axes "
                                     f"{', '.join(a.name for a in machine.axes)}; name the traced one")
                axis = machine.axes[0].name
            axis_config = find_axis(machine, axis)
            coupled = coupled_axes(machine, axis)
            est = load_trace(estimation, machine, axis)
            val = load_trace(validate, machine, axis) if validate is not None else None
        else:
            if export is not None:
                raise ValueError("--export writes a machine file: it needs a fieldbus trace and "
                                 "its --config")
            est = datasets.load(estimation)
            val = datasets.load(validate) if validate is not None else None
    except (FileNotFoundError, KeyError, ValueError) as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    use_known = not ignore_known_disturbance
    ident = identify(est, val, umax_v=umax, use_known=use_known, max_steps=max_steps)
    meta: dict[str, Any] = {
        "estimation": str(estimation),
        "validation": str(validate) if validate is not None else None,
        "umax_v": umax,
        "known_disturbance_used": use_known,
    }
    if traced:
        from twin.drive_replay import DriveExperiment

        assert isinstance(est, DriveExperiment) and est.loop is not None
        meta["trace"] = {
            "config": str(config), "axis": axis, "cycles": est.n,
            "frame_offset_m": est.frame_offset_m,
            "motor_reflected_mass_kg": est.loop.motor_mass_kg,
            "load_mass_kg": ident.final.mass_kg - est.loop.motor_mass_kg,
            "coupled_with": list(coupled),
        }
        if export is not None:
            from master.config import ConfigError
            from twin.export import export_machine

            assert machine is not None and axis_config is not None
            note = (f"fitted by `servonet twin fit {estimation.name}` (axis {axis}): estimation u "
                    f"{ident.final_relerr['u']:.3g} %, replay floor {ident.noise_floor_u:.3g} %")
            try:
                export_machine(machine, axis_config, ident.final, est.loop.motor_mass_kg,
                               est.loop.gains, export, note)
            except ConfigError as exc:
                console.print(f"[red]error:[/red] --export: {exc}")
                raise typer.Exit(2) from exc
            meta["export"] = str(export)
    write_json(ident, json_path, meta)
    if plot_path is not None:
        plot(ident, est, plot_path, val, use_known)
    if not quiet:
        print_summary(ident, console)
        if coupled:
            console.print(f"[yellow]note:[/yellow] {axis} shares its mechanics with "
                          f"{', '.join(coupled)} in {config}: the single-axis model takes their "
                          "share of the force as this axis's mass, friction and effects (the "
                          "axis as its drive feels it, not its plant alone)")
        console.print(f"report written to {json_path}")
        if export is not None:
            console.print(f"machine file written to {export}")
