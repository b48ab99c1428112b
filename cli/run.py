"""``servonet run``: the machine on wall time (:mod:`servonetd.daemon`), until SIGINT/SIGTERM.

Only the options live here; the daemon, python-can and the master are imported when the command
runs, so ``servonet --help`` does not pay for them.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from servonetd.defaults import SOCKETCAND_HOST, SOCKETCAND_PORT

if TYPE_CHECKING:
    from master.config import MachineConfig


def run(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="The machine file (TOML); "
                                                "default: the shipped default_gantry.toml.")] = None,
    drives_only: Annotated[bool, typer.Option(help="Only the emulated drives (and bridges, trace): "
                                              "an external master drives them.")] = False,
    quiet: Annotated[bool, typer.Option(help="Plain log lines (one status line per second) "
                                        "instead of the live table.")] = False,
    allow_commands: Annotated[bool, typer.Option(help="Execute commands from MQTT (else each is "
                                                 "refused with a reply).")] = False,
    trace: Annotated[list[Path] | None, typer.Option(help="Trace the bus to FILE; the suffix picks "
                                                     "the format: .log (candump) .asc .blf .pcap. "
                                                     "Repeatable.")] = None,
    trace_max_bytes: Annotated[int, typer.Option(min=0, help="Rotate a trace file at this size "
                                                 "(0: never).")] = 0,
    socketcand_port: Annotated[int, typer.Option(min=0, max=65535, help="TCP port of the "
                                                 "socketcand server (0: any free port).")] = SOCKETCAND_PORT,
    socketcand_host: Annotated[str, typer.Option(help="Address the socketcand server binds.")] = SOCKETCAND_HOST,
    no_socketcand: Annotated[bool, typer.Option("--no-socketcand", help="No socketcand server.")] = False,
    mqtt_host: Annotated[str | None, typer.Option(help="MQTT broker (enables MQTT; default from "
                                                  "the \\[mqtt] table).")] = None,
    mqtt_port: Annotated[int | None, typer.Option(min=1, max=65535)] = None,
    mqtt_username: Annotated[str | None, typer.Option()] = None,
    mqtt_password: Annotated[str | None, typer.Option()] = None,
    mqtt_cafile: Annotated[str | None, typer.Option(help="CA certificate: TLS to the broker.")] = None,
    mqtt_certfile: Annotated[str | None, typer.Option()] = None,
    mqtt_keyfile: Annotated[str | None, typer.Option()] = None,
    mqtt_insecure: Annotated[bool | None, typer.Option("--mqtt-insecure", help="No host-name "
                                                       "check of the broker's certificate.")] = None,
    mqtt_rate_hz: Annotated[float | None, typer.Option(min=0.1, max=1000.0)] = None,
    no_mqtt: Annotated[bool, typer.Option("--no-mqtt", help="No MQTT, whatever [mqtt] says.")] = False,
    no_uplink: Annotated[bool, typer.Option("--no-uplink", help="Do not open the [bus] python-can "
                                            "interface (socketcand only).")] = False,
    fault: Annotated[list[str] | None, typer.Option(
        help="Inject a fault once the machine is ready, e.g. drop:id=0x181,p=0.01 · "
             "sync-jitter:jitter=200us · kill:node=X2,at=5s · freeze:node=3,at=2s,for=300ms · "
             "delay:id=0x201,delay=2ms,count=5 (keys: fieldbus/faults/spec.py). Repeatable.")] = None,
    fault_seed: Annotated[int, typer.Option(help="Seed of the probabilistic faults.")] = 0,
    ethercat_iface: Annotated[str | None, typer.Option(
        help="With --drives-only and a [bus] kind = \"ethercat\" machine: the drives answer a real "
             "EtherCAT master (SOEM, IgH, TwinCAT) on this network interface, raw Ethernet "
             "(needs root); --trace FILE.pcap records the line.")] = None,
) -> None:
    """Run the machine on wall time: drives, master, socketcand, MQTT, trace; until SIGINT/SIGTERM."""
    import asyncio
    from dataclasses import replace

    from emulator.machine_file import load_machine
    from fieldbus.faults.spec import FaultSpecError, parse_faults, resolve_names
    from fieldbus.trace.rotation import SUPPORTED_SUFFIXES
    from master.config import ConfigError, default_config_path
    from servonetd.daemon import (
        DaemonOptions,
        fault_targets,
        serve,
        trace_paths,
        with_mqtt_overrides,
    )

    try:
        machine = load_machine(config if config is not None else default_config_path())
        mqtt = with_mqtt_overrides(
            machine.mqtt, host=mqtt_host, port=mqtt_port, username=mqtt_username,
            password=mqtt_password, cafile=mqtt_cafile, certfile=mqtt_certfile,
            keyfile=mqtt_keyfile, insecure=mqtt_insecure, rate_hz=mqtt_rate_hz)
        if no_mqtt:
            mqtt = replace(mqtt, enabled=False)
        for path in trace or ():
            if path.suffix.lower() not in SUPPORTED_SUFFIXES:
                raise ConfigError("--trace", f"{path}: suffix {path.suffix or '(none)'} is not one "
                                  f"of {', '.join(SUPPORTED_SUFFIXES)}")
        if ethercat_iface is not None:
            raise typer.Exit(_run_ethercat_wire(machine, ethercat_iface, drives_only=drives_only,
                                                trace=trace, fault=fault))
        if machine.bus.kind != "can":
            raise ConfigError("bus.kind", f"{machine.bus.kind!r}: servonet run puts a CAN bus on wall time (python-can, "
                              "socketcand); an EtherCAT machine's drives answer a real master with "
                              "--drives-only --ethercat-iface IFACE, and the whole machine runs on "
                              "simulated time: servonet demo --config FILE",
                              machine.source)
        faults = parse_faults(fault or ())
        # the names a fault may refer to, checked now rather than when the machine is ready
        resolve_names(faults, *fault_targets(machine, drives_only=drives_only))
    except (ConfigError, FaultSpecError) as exc:
        typer.echo(f"servonet run: {exc}", err=True)
        raise typer.Exit(2) from None
    options = DaemonOptions(
        faults=faults, fault_seed=fault_seed,
        drives_only=drives_only, quiet=quiet, allow_commands=allow_commands,
        traces=tuple(trace) if trace else trace_paths(machine), trace_max_bytes=trace_max_bytes,
        socketcand_port=None if no_socketcand else socketcand_port, socketcand_host=socketcand_host,
        mqtt=mqtt, uplink=not no_uplink)
    raise typer.Exit(asyncio.run(serve(machine, options)))


def _run_ethercat_wire(machine: MachineConfig, iface: str, *, drives_only: bool, trace: list[Path] | None,
                       fault: list[str] | None) -> int:
    """``--ethercat-iface``: check what it needs (exit 2 naming what is missing), then serve the line."""
    import asyncio

    from fieldbus.ethercat.raw_socket import RawSocketError, open_raw_socket
    from master.config import ConfigError
    from servonetd.ethercat_wire import serve_ethercat_wire

    try:
        if not drives_only:
            raise ConfigError("--ethercat-iface", "needs --drives-only: the master on the interface "
                              "drives the line")
        if machine.bus.kind != "ethercat":
            raise ConfigError("bus.kind", f"{machine.bus.kind!r}: --ethercat-iface serves an EtherCAT "
                              "machine ([bus] kind = \"ethercat\")", machine.source)
        for path in trace or ():
            if path.suffix.lower() != ".pcap":
                raise ConfigError("--trace", f"{path}: an EtherCAT line is traced as Ethernet pcap (.pcap)")
        if len(trace or ()) > 1:
            raise ConfigError("--trace", "one pcap per EtherCAT line")
        if fault:
            raise ConfigError("--fault", "the fault specs act on CAN frames; none on an EtherCAT line")
        open_raw_socket(iface).close()  # at once: no interface, or no privilege, before the drives are built
    except ConfigError as exc:
        typer.echo(f"servonet run: {exc}", err=True)
        return 2
    except RawSocketError as exc:
        typer.echo(f"servonet run: --ethercat-iface {exc}", err=True)
        return 2
    return asyncio.run(serve_ethercat_wire(machine, iface, traces=tuple(trace or ())))
