"""``servonet``: one sub-command group per module, in the cantools spirit."""

from __future__ import annotations

import typer

app = typer.Typer(
    help="servonet: a fieldbus motion-system emulator and its digital twin.",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def main() -> None:
    """servonet: a fieldbus motion-system emulator and its digital twin."""


def _mount() -> None:
    # Each module owns its sub-commands; the root only mounts them. The command modules import
    # the heavy ones (emulator, daemon, scipy, numba, python-can) when a command runs, so that
    # `servonet --help` starts at once (benchmarks/cli_startup.py).
    from cli.bus import app as bus_app
    from cli.campaign import app as campaign_app
    from cli.demo import demo
    from cli.dump import dump
    from cli.esi import esi
    from cli.learn import learn
    from cli.reproduce import app as reproduce_app
    from cli.run import run
    from cli.tune import app as tune_app
    from cli.twin import app as twin_app

    app.command("demo")(demo)
    app.command("dump")(dump)
    app.command("esi")(esi)
    app.command("learn")(learn)
    app.command("run")(run)
    app.add_typer(bus_app, name="bus", help="CAN physical and link layer: frame bits, bus capacity.")
    app.add_typer(twin_app, name="twin", help="Measured data in: replay, diagnose, extend the model, measure the gain.")
    app.add_typer(campaign_app, name="campaign",
                  help="Many emulated runs on Dask: random fault scenarios, parameter sweeps.")
    app.add_typer(reproduce_app, name="reproduce",
                  help="A seed machine's published results, run on its emulated machine.")
    app.add_typer(tune_app, name="tune", help="Identify an axis on its emulated machine (relay).")


_mount()

if __name__ == "__main__":
    app()
