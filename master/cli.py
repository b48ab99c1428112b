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
    # Each module owns its sub-commands; the root only mounts them.
    from fieldbus.can.cli import app as bus_app
    from master.daemon import run
    from master.demo import demo
    from master.dump import dump
    from twin.cli import app as twin_app

    app.command("demo")(demo)
    app.command("dump")(dump)
    app.command("run")(run)
    app.add_typer(bus_app, name="bus", help="CAN physical and link layer: frame bits, bus capacity.")
    app.add_typer(twin_app, name="twin", help="Measured data in: replay, diagnose, extend the model, measure the gain.")


_mount()

if __name__ == "__main__":
    app()
