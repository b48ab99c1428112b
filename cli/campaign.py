"""``servonet campaign faults`` / ``servonet campaign sweep``: many emulated runs on Dask.

Only typer is imported here: Dask, pyarrow and the emulator are imported when a command runs,
so that ``servonet --help`` starts at once.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(help="Campaigns on Dask: random fault scenarios, parameter sweeps.", no_args_is_help=True)

ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", help="The machine file (TOML); default: the shipped default_gantry.toml.")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", min=1, help="LocalCluster worker processes (default: one per core).")]
SchedulerOpt = Annotated[str | None, typer.Option(
    "--scheduler", help="An existing Dask scheduler (tcp://HOST:8786) instead of a LocalCluster.")]
JsonOpt = Annotated[Path, typer.Option("--json", help="Write the campaign's summary here (JSON).")]
OutOpt = Annotated[Path | None, typer.Option(
    "--out", help="Write the table of runs here: parquet, or CSV for a .csv suffix.")]
PlotOpt = Annotated[Path | None, typer.Option("--plot", help="Write a PNG here.")]
MoveOpt = Annotated[list[str] | None, typer.Option(
    "--move", help="A move of every run, AXIS=METRES,... (repeatable, in order); default: the "
                   "demo's two XY moves.")]
SetOpt = Annotated[list[str] | None, typer.Option(
    "--set", help="Override a machine-file key for every run, KEY=VALUE (TOML value), e.g. "
                  "axes.X1.homing.method=37. Repeatable.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="The campaign's seed.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", help="No progress bar, no summary.")]


def _machine(config: Path | None, sets: list[str] | None) -> tuple[dict[str, Any], str]:
    from campaign.sweep import ParamError, load_machine
    from master.config import ConfigError

    try:
        return load_machine(config, sets or ())
    except ParamError as err:
        raise typer.BadParameter(str(err), param_hint="--set") from err
    except ConfigError as err:
        raise typer.BadParameter(str(err), param_hint="--config/--set") from err


def _moves(move: list[str] | None) -> tuple[dict[str, float], ...]:
    from campaign.run import moves_from_text

    try:
        return moves_from_text(move or ())
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--move") from err


def _engine(workers: int | None, scheduler: str | None) -> Any:
    from campaign.engine import Engine

    try:
        return Engine(workers, scheduler)
    except (OSError, TimeoutError, ValueError) as err:
        raise typer.BadParameter(f"cannot start the Dask engine: {err}",
                                 param_hint="--scheduler/--workers") from err


def _appender(path: Path | None) -> Any:
    if path is None:
        return None

    def append(row: dict[str, Any]) -> None:
        with path.open("a") as fh:
            fh.write(json.dumps(row, default=str) + "\n")

    return append


def _write_json(path: Path, payload: dict[str, Any]) -> None:
    path.write_text(json.dumps(payload, indent=2, sort_keys=False, default=str) + "\n")


@app.command()
def faults(
    json_path: JsonOpt,
    config: ConfigOpt = None,
    runs: Annotated[int, typer.Option("--runs", min=1, help="How many runs.")] = 100,
    seed: SeedOpt = 0,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    out: OutOpt = None,
    plot: PlotOpt = None,
    move: MoveOpt = None,
    set_: SetOpt = None,
    action: Annotated[list[str] | None, typer.Option(
        "--action", help="Draw only these fault actions (repeatable); default: all nine.")] = None,
    fault: Annotated[list[str] | None, typer.Option(
        "--fault", help="A fault added to every run, in the --fault language (repeatable).")] = None,
    rows_jsonl: Annotated[Path | None, typer.Option(
        "--rows-jsonl", help="Also append each run's row here (JSON lines) as it finishes: a "
                             "campaign stopped early keeps what it had.")] = None,
    quiet: QuietOpt = False,
) -> None:
    """N runs of the machine's motion, each with a random fault scenario, each judged."""
    from campaign.engine import write_table
    from campaign.faults import BaselineError, run_fault_campaign
    from campaign.faults import plot as plot_faults
    from campaign.scenarios import ACTIONS
    from fieldbus.faults.spec import FaultSpecError, parse_faults

    machine, source = _machine(config, set_)
    moves = _moves(move)
    for a in action or ():
        if a not in ACTIONS:
            raise typer.BadParameter(f"{a!r} is not a fault action (one of {', '.join(ACTIONS)})",
                                     param_hint="--action")
    try:
        parse_faults(fault or ())
    except FaultSpecError as err:
        raise typer.BadParameter(str(err), param_hint="--fault") from err
    with _engine(workers, scheduler) as engine:
        try:
            rows, summary = run_fault_campaign(engine, machine, source, runs, seed, moves=moves,
                                               actions=tuple(action or ACTIONS), fixed=tuple(fault or ()),
                                               progress=not quiet, on_row=_appender(rows_jsonl))
        except BaselineError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(1) from err
    _write_json(json_path, summary)
    if out is not None:
        write_table(rows, out)
    if plot is not None:
        plot_faults(rows, plot, f"{runs} fault runs, seed {seed}")
    if not quiet:
        from rich.console import Console

        console = Console(stderr=False, width=None if sys.stdout.isatty() else 120)
        console.print(f"[bold]{summary['runs']} runs[/bold] on {summary['workers']} Dask worker(s) in "
                      f"{summary['wall_s']:.1f} s (slowest run {summary['slowest_run_s']:.1f} s): "
                      f"unsafe {summary['unsafe']}, errors {summary['errors']}, "
                      f"lost frames {summary['lost_frames']}")
        console.print("verdicts: " + ", ".join(f"{k} {v}" for k, v in summary["by_verdict"].items()))
        for r in summary["unsafe_runs"][:10]:
            console.print(f"[red]unsafe[/red] run {r['run']}: {r['faults']}: {r['problems']}")


@app.command()
def sweep(
    json_path: JsonOpt,
    param: Annotated[list[str], typer.Option(
        "--param", help="A machine-file key and its values: KEY=LO:HI:N or KEY=V1,V2,... (repeatable).")],
    config: ConfigOpt = None,
    samples: Annotated[int | None, typer.Option(
        "--samples", min=1, help="N random draws in the ranges instead of the grid.")] = None,
    seed: SeedOpt = 0,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    out: OutOpt = None,
    plot: PlotOpt = None,
    move: MoveOpt = None,
    set_: SetOpt = None,
    merit: Annotated[str, typer.Option(
        "--merit", help="The figure of merit: a numeric column (default: the largest peak "
                        "following error over the axes).")] = "following_error_peak_max_m",
    quiet: QuietOpt = False,
) -> None:
    """The machine's motion over a grid of machine-file keys; the demo figures per point."""
    from campaign.engine import write_table
    from campaign.sweep import ParamError, parse_param, points, run_sweep, sweep_tasks
    from campaign.sweep import plot as plot_sweep
    from master.config import ConfigError

    machine, source = _machine(config, set_)
    moves = _moves(move)
    try:
        params = [parse_param(p) for p in param]
        sweep_tasks(machine, source, points(params, samples, seed), moves)  # every point checked first
    except ParamError as err:
        raise typer.BadParameter(str(err), param_hint="--param") from err
    except ConfigError as err:
        raise typer.BadParameter(str(err), param_hint="--param") from err
    with _engine(workers, scheduler) as engine:
        try:
            rows, summary = run_sweep(engine, machine, source, params, samples=samples, seed=seed,
                                      moves=moves, merit=merit, progress=not quiet)
        except ParamError as err:
            raise typer.BadParameter(str(err), param_hint="--merit") from err
    _write_json(json_path, summary)
    if out is not None:
        write_table(rows, out)
    if plot is not None:
        plot_sweep(rows, params, merit, plot, is_grid=samples is None)
    if not quiet:
        typer.echo(f"{summary['points']} points on {summary['workers']} Dask worker(s) in "
                   f"{summary['wall_s']:.1f} s; errors {summary['errors']}; best {summary['best']}")
