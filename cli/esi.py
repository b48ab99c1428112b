"""``servonet esi``: the EtherCAT Slave Information file of a machine's emulated drives.

The file (ETG.2000) describes the device type the line of ``servonet run --ethercat-iface`` serves:
vendor, product code and revision, SyncManagers, FMMUs, mailbox and CoE features, the default PDOs
with their entries, the distributed-clocks modes. It is written from the same description as each
drive's SII EEPROM (:mod:`fieldbus.ethercat.esi`), so a configuration tool (TwinCAT, IgH's tools)
set up offline from it finds online what it expects. The heavy modules are imported when it runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def esi(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="The machine file (TOML); "
                                                "default: the shipped default_gantry.toml.")] = None,
    output: Annotated[Path, typer.Option("--output", "-o", help="The ESI file to write (XML).")] = Path("drives.xml"),
) -> None:
    """Write the EtherCAT Slave Information (ESI) XML of the machine's drives."""
    from emulator.ethercat_line import machine_slave_descriptions
    from emulator.machine_file import load_machine
    from fieldbus.ethercat.esi import esi_xml
    from master.config import ConfigError, default_config_path

    try:
        machine = load_machine(config if config is not None else default_config_path())
    except ConfigError as exc:
        typer.echo(f"servonet esi: {exc}", err=True)
        raise typer.Exit(2) from None
    descriptions = machine_slave_descriptions(machine)
    try:
        text = esi_xml(list(descriptions.values()))
    except ValueError as exc:
        typer.echo(f"servonet esi: {exc}", err=True)
        raise typer.Exit(2) from None
    try:
        output.write_text(text, encoding="utf-8")
    except OSError as exc:
        typer.echo(f"servonet esi: {output}: {exc.strerror}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"{output}: {len(descriptions)} drives ({', '.join(descriptions)}) as "
               f"{text.count('<Device ')} device type(s)")
