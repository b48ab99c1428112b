"""`servonet twin fit`: identify a plant from a measured closed-loop experiment.

The twin's modules are imported inside the command, so ``servonet --help`` does not load them.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from twin.defaults import MAX_STEPS

app = typer.Typer(help="Digital twin: replay, diagnose and fit a plant to measured data.",
                  no_args_is_help=True)


@app.callback()
def _twin() -> None:
    """Digital twin commands."""


@app.command()
def fit(
    estimation: Annotated[
        Path, typer.Argument(help="estimation experiment (.mat EMPS layout or .csv)")],
    json_path: Annotated[Path, typer.Option("--json", help="write the report here (JSON)")],
    validate: Annotated[
        Path | None, typer.Option("--validate", help="validation experiment")] = None,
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
    try:
        est = datasets.load(estimation)
        val = datasets.load(validate) if validate is not None else None
    except (FileNotFoundError, KeyError, ValueError) as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    use_known = not ignore_known_disturbance
    ident = identify(est, val, umax_v=umax, use_known=use_known, max_steps=max_steps)
    meta = {
        "estimation": str(estimation),
        "validation": str(validate) if validate is not None else None,
        "umax_v": umax,
        "known_disturbance_used": use_known,
    }
    write_json(ident, json_path, meta)
    if plot_path is not None:
        plot(ident, est, plot_path, val, use_known)
    if not quiet:
        print_summary(ident, console)
        console.print(f"report written to {json_path}")
