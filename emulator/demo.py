"""The scripted CiA 301 session of ``servonet demo --basic`` (the command is :mod:`cli.demo`).

The session runs on simulated time: the master resets the network, waits for the boot-ups,
reads the devices' identity over SDO (expedited and segmented), re-maps a TPDO
and an RPDO by the CiA 301 procedure, starts the nodes, and runs a few SYNC
cycles in which each node answers the master's RPDO with its TPDO.
"""

from __future__ import annotations

from typing import TypedDict

import can

from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.emcy import EmcyReceived
from fieldbus.cia301.nmt import NmtCommand
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.sdo_client import SdoClientError
from fieldbus.cia301.service import frame
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import SimClock
from fieldbus.host import NodeHost
from fieldbus.trace.can_trace import Trace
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

    def on_sync(_counter: int | None, _now_ns: int) -> None:
        counter.value = (int(counter.value) + 1) & 0xFFFF

    device.add_sync_hook(on_sync)
    return device


class DemoResult(TypedDict):
    """What the scripted session saw: the devices' names (0x1008), the echoes of each node's
    TPDO, the SDO abort codes, the EMCYs as (node, code), and the bus load (0..1)."""

    names: dict[int, str]
    echoes: dict[int, list[int]]
    aborts: list[int]
    emcy: list[tuple[int, int]]
    bus_load: float


async def scripted_session(clock: SimClock, net: SimCanNetwork, cycles: int) -> DemoResult:
    master = MasterNetwork(net.attach("master"), clock)
    hosts = []
    for node_id in NODE_IDS:
        device = demo_device(node_id)
        host = NodeHost(device, clock, net.attach(f"node{node_id}"))
        host.start()
        hosts.append(host)
        host.emit(device.boot(clock.now_ns()))

    await master.reset_and_wait_boot(NODE_IDS)
    names: dict[int, str] = {}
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
        def on_tpdo(msg: can.Message, n: int = node_id) -> None:
            echoes[n].append(int.from_bytes(msg.data[2:6], "little", signed=True))

        master.listen(0x180 + node_id, on_tpdo)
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


def run_demo(cycles: int, traces: list[Trace]) -> DemoResult:
    clock = SimClock()
    net = SimCanNetwork(clock, bitrate=1_000_000)

    def monitor(ev: BusEvent) -> None:
        if ev.kind in (BusEventKind.FRAME, BusEventKind.ERROR_FRAME) and ev.message is not None:
            for trace in traces:
                trace.record(ev.message, ev.t_s)

    net.add_monitor(monitor)

    async def main() -> DemoResult:
        return await scripted_session(clock, net, cycles)

    try:
        return clock.run(main())
    finally:
        for trace in traces:
            trace.close()

