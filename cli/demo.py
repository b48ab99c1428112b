"""``servonet demo``: the default gantry machine (:mod:`emulator.gantry_demo`), or with
``--basic`` the scripted CiA 301 session of :mod:`emulator.demo`, printed as a candump trace.

Only the options live here; the emulator, the master's configuration and the traces are
imported when the command runs, so ``servonet --help`` does not pay for them.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer


def demo(
    trace: Annotated[Path | None, typer.Option(help="Also write the session as a candump .log file.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON.")] = None,
    basic: Annotated[bool, typer.Option(help="Run the short scripted CiA 301 session instead.")] = False,
    cycles: Annotated[int, typer.Option(min=1, help="SYNC cycles of the --basic session.")] = 5,
    quiet: Annotated[bool, typer.Option(help="Print less (no trace of the --basic session).")] = False,
    config: Annotated[Path | None, typer.Option(help="The machine file (TOML) of the session; "
                                                "default: the shipped default_gantry.toml. A machine "
                                                "without the gantry's X1 and Y makes its default "
                                                "motion (each axis out by 40 % of its travel and "
                                                "back). With "
                                                '[bus] kind = "ethercat" the trace is an Ethernet '
                                                ".pcap of the line.")] = None,
    fault: Annotated[list[str] | None, typer.Option(
        help="Inject a fault on the CAN link layer once the machine is homed, e.g. "
             "drop:id=0x181,p=0.05 · kill:node=X2,at=0.5s · sync-jitter:jitter=100us "
             "(keys: fieldbus/faults/spec.py). Repeatable.")] = None,
    fault_seed: Annotated[int, typer.Option(help="Seed of the probabilistic faults.")] = 0,
) -> None:
    """Run the default gantry machine (or --config's) on simulated time: boot, home and square, move with feed-forward."""
    if basic:
        _basic(trace, cycles, quiet)
        return
    from rich.console import Console

    from emulator.gantry_demo import print_figures, run_gantry_demo, write_json
    from emulator.machine_file import load_machine
    from fieldbus.faults.spec import FaultSpecError, parse_faults
    from fieldbus.trace.can_trace import CandumpTrace, Trace
    from fieldbus.trace.pcap import EthercatPcapTrace
    from master.config import ConfigError

    machine = None
    if config is not None:
        try:
            machine = load_machine(config)
        except ConfigError as err:
            raise typer.BadParameter(str(err), param_hint="--config") from err
    console = Console()
    traces: list[Trace] = []
    if trace is not None and machine is not None and machine.bus.kind == "ethercat":
        if trace.suffix.lower() != ".pcap":
            raise typer.BadParameter(f"{trace}: on the EtherCAT-like bus the trace is the Ethernet pcap "
                                     "of the line (a .pcap file); candump has no meaning there",
                                     param_hint="--trace")
        traces.append(EthercatPcapTrace(trace))
    elif trace is not None:
        traces.append(CandumpTrace(trace, channel="can0"))
    try:
        plan = parse_faults(fault or ())
    except FaultSpecError as err:
        raise typer.BadParameter(str(err), param_hint="--fault") from err
    try:
        figures = run_gantry_demo(machine, traces=traces, log=None if quiet else console,
                                  faults=plan, fault_seed=fault_seed)
    except (ValueError, FaultSpecError) as err:
        raise typer.BadParameter(str(err), param_hint="--fault") from err
    print_figures(figures, console)
    if json_out is not None:
        write_json(figures, json_out)


def _basic(trace: Path | None, cycles: int, quiet: bool) -> None:
    """The scripted session: boot, SDO reads, PDO re-mapping, an abort, an EMCY, SYNC cycles."""
    from emulator.demo import run_demo
    from fieldbus.trace.can_trace import CandumpTrace, Trace

    traces: list[Trace] = []
    if not quiet:
        # CandumpTrace flushes a file it did not open, and leaves it open
        traces.append(CandumpTrace(sys.stdout, channel="can0", flush_every=1))
    if trace is not None:
        traces.append(CandumpTrace(trace, channel="can0"))
    result = run_demo(cycles, traces)
    names = result["names"]
    typer.echo(f"# booted {len(names)} nodes: " + ", ".join(f"{n}={v!r}" for n, v in names.items()),
               err=quiet)
    typer.echo(f"# SDO aborts {[f'0x{c:08X}' for c in result['aborts']]}; "
               f"EMCY {[(n, f'0x{c:04X}') for n, c in result['emcy']]}", err=quiet)
    typer.echo(f"# bus load {100 * result['bus_load']:.1f} %", err=quiet)
