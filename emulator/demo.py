"""``servonet demo``: the default gantry machine (see ``emulator.gantry_demo``), or with
``--basic`` a scripted CiA 301 session on the emulated bus, printed as a candump trace.

The scripted session runs on simulated time: the master resets the network, waits for the boot-ups,
reads the devices' identity over SDO (expedited and segmented), re-maps a TPDO
and an RPDO by the CiA 301 procedure, starts the nodes, and runs a few SYNC
cycles in which each node answers the master's RPDO with its TPDO.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.emcy import EmcyReceived
from fieldbus.cia301.nmt import NmtCommand
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.sdo_client import SdoClientError
from fieldbus.cia301.service import frame
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import SimClock
from fieldbus.faults.spec import FaultSpecError, parse_faults
from fieldbus.host import NodeHost
from fieldbus.trace.can_trace import CandumpTrace, Trace
from fieldbus.trace.pcap import EthercatPcapTrace
from master.config import ConfigError, load_config
from master.network import MasterNetwork

NODE_IDS = (1, 2, 3)
SAMPLE_COUNTER = 0x2100
ECHO = 0x2101
CYCLE_S = 0.001


def demo_device(node_id: int) -> CanopenDevice:
    od = ObjectDictionary(node_id)
    add_communication_profile(od, node_id, device_name=f"servonet demo node {node_id}")
    od.add_variable(SAMPLE_COUNTER, "Sample counter", DataType.UNSIGNED16, access=AccessType.RWR,
                    pdo_mappable=True)
    od.add_variable(ECHO, "Echo", DataType.INTEGER32, access=AccessType.RWW, pdo_mappable=True)
    device = CanopenDevice(od, node_id)
    counter = od.find(SAMPLE_COUNTER)

    def on_sync(_counter: int | None, _now_s: float) -> None:
        counter.value = (int(counter.value) + 1) & 0xFFFF

    device.add_sync_hook(on_sync)
    return device


async def scripted_session(clock: SimClock, net: SimCanNetwork, cycles: int) -> dict[str, object]:
    master = MasterNetwork(net.attach("master"), clock)
    hosts = []
    for node_id in NODE_IDS:
        host = NodeHost(demo_device(node_id), clock, net.attach(f"node{node_id}"))
        host.start()
        hosts.append(host)
        host.emit(host.obj.boot(clock.now()))  # type: ignore[attr-defined]

    await master.reset_and_wait_boot(NODE_IDS)
    names = {}
    for node_id in NODE_IDS:
        names[node_id] = (await master.sdo(node_id).upload(0x1008, 0)).decode("latin-1")
        await master.read_u32(node_id, 0x1000)
        await master.read_u32(node_id, 0x1018, 1)
        await master.configure_pdo(node_id, "tpdo", 1, [(SAMPLE_COUNTER, 0, 16), (ECHO, 0, 32)])
        await master.configure_pdo(node_id, "rpdo", 1, [(ECHO, 0, 32)])
    # Bad input gets the standard's answer: an SDO abort for a missing object (0x06020000) ...
    aborts: list[int] = []
    try:
        await master.sdo(NODE_IDS[0]).upload(0x2FFF, 0)
    except SdoClientError as err:
        aborts.append(err.code)
    echoes: dict[int, list[int]] = {n: [] for n in NODE_IDS}
    for node_id in NODE_IDS:
        master.listen(0x180 + node_id,
                      lambda msg, n=node_id: echoes[n].append(int.from_bytes(msg.data[2:6], "little", signed=True)))
    master.command(NmtCommand.START)
    sync = SyncProducer(period_s=CYCLE_S)
    sync_host = NodeHost(sync, clock, net.attach("sync"))
    sync_host.start()
    # ... and EMCY 0x8210 for an RPDO shorter than its mapping.
    master.send(frame(0x200 + NODE_IDS[-1], b"\x01\x02"))
    for k in range(cycles):
        for node_id in NODE_IDS:
            master.send(frame(0x200 + node_id, (1000 * node_id + k).to_bytes(4, "little", signed=True)))
        await clock.sleep(CYCLE_S)
    sync_host.stop()
    master.command(NmtCommand.STOP)
    await clock.sleep(CYCLE_S)
    for host in hosts:
        host.stop()
    emcy = [(e.node_id, e.code) for e in master.events if isinstance(e, EmcyReceived)]
    return {"names": names, "echoes": echoes, "aborts": aborts, "emcy": emcy, "bus_load": net.bus_load()}


def run_demo(cycles: int, traces: list[Trace]) -> dict[str, object]:
    clock = SimClock()
    net = SimCanNetwork(clock, bitrate=1_000_000)

    def monitor(ev: BusEvent) -> None:
        if ev.kind in (BusEventKind.FRAME, BusEventKind.ERROR_FRAME) and ev.message is not None:
            for trace in traces:
                trace.record(ev.message, ev.t_s)

    net.add_monitor(monitor)

    async def main() -> dict[str, object]:
        return await scripted_session(clock, net, cycles)

    try:
        return clock.run(main())
    finally:
        for trace in traces:
            trace.close()


def demo(
    trace: Annotated[Path | None, typer.Option(help="Also write the session as a candump .log file.")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write the figures as JSON.")] = None,
    basic: Annotated[bool, typer.Option(help="Run the short scripted CiA 301 session instead.")] = False,
    cycles: Annotated[int, typer.Option(min=1, help="SYNC cycles of the --basic session.")] = 5,
    quiet: Annotated[bool, typer.Option(help="Print less (no trace of the --basic session).")] = False,
    config: Annotated[Path | None, typer.Option(help="The machine file (TOML) of the gantry session; "
                                                "default: the shipped default_gantry.toml. With "
                                                '[bus] kind = "ethercat" the trace is an Ethernet '
                                                ".pcap of the line.")] = None,
    fault: Annotated[list[str] | None, typer.Option(
        help="Inject a fault on the CAN link layer once the machine is homed, e.g. "
             "drop:id=0x181,p=0.05 · kill:node=X2,at=0.5s · sync-jitter:jitter=100us "
             "(keys: fieldbus/faults/spec.py). Repeatable.")] = None,
    fault_seed: Annotated[int, typer.Option(help="Seed of the probabilistic faults.")] = 0,
) -> None:
    """Run the default gantry machine on simulated time: boot, home and square, move with feed-forward."""
    if basic:
        _basic(trace, cycles, quiet)
        return
    from rich.console import Console

    from emulator.gantry_demo import print_figures, run_gantry_demo, write_json

    machine = None
    if config is not None:
        try:
            machine = load_config(config)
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
    traces: list[Trace] = []
    if not quiet:
        # CandumpTrace flushes a file it did not open, and leaves it open
        traces.append(CandumpTrace(sys.stdout, channel="can0", flush_every=1))
    if trace is not None:
        traces.append(CandumpTrace(trace, channel="can0"))
    result = run_demo(cycles, traces)
    names = result["names"]
    assert isinstance(names, dict)
    typer.echo(f"# booted {len(names)} nodes: " + ", ".join(f"{n}={v!r}" for n, v in names.items()),
               err=quiet)
    typer.echo(f"# SDO aborts {[f'0x{c:08X}' for c in result['aborts']]}; "  # type: ignore[attr-defined]
               f"EMCY {[(n, f'0x{c:04X}') for n, c in result['emcy']]}", err=quiet)  # type: ignore[attr-defined]
    typer.echo(f"# bus load {100 * float(result['bus_load']):.1f} %", err=quiet)
