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
    from cli.bus import app as bus_app
    from cli.dump import dump
    from cli.twin import app as twin_app
    from emulator.demo import demo
    from servonetd.daemon import run

    app.command("demo")(demo)
    app.command("dump")(dump)
    app.command("run")(run)
    app.add_typer(bus_app, name="bus", help="CAN physical and link layer: frame bits, bus capacity.")
    app.add_typer(twin_app, name="twin", help="Measured data in: replay, diagnose, extend the model, measure the gain.")


_mount()

if __name__ == "__main__":
    app()
