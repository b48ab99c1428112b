"""A machine on the bench: emulated drives, the simulated bus and the master, on one SimClock.

The demo, the benchmarks and the tests all start from here, so they exercise
the same wiring the daemon uses: every frame crosses the bit-timed CAN link
layer, every drive runs its own firmware loop, and the master sees only frames.

With ``[bus] kind = "ethercat"`` the same drives sit behind emulated ESCs on an
EtherCAT-like line (:class:`fieldbus.ethercat.node_host.SlaveNodeHost`), in the
order of the ``[axes]`` of the file, and the master reaches them through
:class:`fieldbus.ethercat.link.EthercatLink`: the machine controller is the same
object on both buses. A trace there is the Ethernet pcap of the line
(:class:`fieldbus.trace.pcap.EthercatPcapTrace`); candump has no meaning on it.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, TypeVar

import can

from drives.node import DriveNode
from emulator.build import build_drives
from emulator.machine_file import emulated
from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.clock import SimClock
from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.dc import DcClock
from fieldbus.ethercat.link import EthercatLink
from fieldbus.ethercat.master import EthercatMaster
from fieldbus.ethercat.node_host import SlaveNodeHost
from fieldbus.ethercat.slave import EthercatSlave
from fieldbus.host import NodeHost
from fieldbus.trace.can_trace import Trace
from fieldbus.trace.pcap import EthercatPcapTrace
from master.config import MachineConfig, default_config
from master.machine import MASTER_NODE_ID, MachineController, MachineFault

T = TypeVar("T")

#: Each CAN controller's TX queue on the bench, frames. A real one is bounded: SocketCAN's
#: default ``txqueuelen`` for a CAN interface is 10 frames, and python-can's drivers then drop
#: the frame (``CanOperationError`` on ENOBUFS, which :class:`fieldbus.transport.PythonCanTransport`
#: swallows) or block. Unbounded, a node frozen for 400 ms would keep 2000 stale frames and
#: flood the bus with them when it thaws. Frames refused are counted in ``SimCanPort.tx_overflows``.
TX_QUEUE_FRAMES = 10


@dataclass
class EthercatLine:
    """The EtherCAT side of a bench: the line, its master, the link the machine talks through, and
    each axis's slave (ESC) by axis name."""

    bus: EthercatBus
    master: EthercatMaster
    link: EthercatLink
    slaves: dict[str, EthercatSlave]
    slave_hosts: dict[str, SlaveNodeHost]


@dataclass
class Bench:
    config: MachineConfig
    clock: SimClock
    #: The bus: a SimCanNetwork, or on EtherCAT the EthercatBus (both have ``bus_load()``).
    net: SimCanNetwork | EthercatBus
    drives: dict[str, DriveNode]
    hosts: dict[str, NodeHost]
    master: MachineController
    frames: list[tuple[float, can.Message]] = field(default_factory=list)
    line: EthercatLine | None = None

    def run(self, coro: Coroutine[Any, Any, T]) -> T:
        """Run a coroutine on simulated time; the master's cycle runs while it does."""
        master = self.master

        async def session() -> T:
            if master.booted:
                master.start()
            try:
                return await coro
            finally:
                await master.stop_cycle()
                if self.line is not None:
                    await self.line.link.settle()

        return self.clock.run(session())

    def bring_up(self) -> None:
        """Boot the network, enable the drives and home the machine, on simulated time (what a
        session does before its first move)."""
        master = self.master

        async def session() -> None:
            await master.boot()
            await master.enable()
            await master.home()

        self.run(session())

    def move_with_fault(self, targets_m: dict[str, float], inject: Callable[[], object], *,
                        after_s: float = 0.15, settle_s: float = 1.0) -> MachineFault:
        """A move, ``inject()`` called ``after_s`` into it, and the :class:`MachineFault` the move
        ended with (the machine's fault reaction to what was injected), after ``settle_s`` more.
        A move that ends without a fault is an AssertionError."""
        m = self.master

        async def scenario() -> MachineFault:
            move = asyncio.ensure_future(m.move(targets_m))
            await self.clock.sleep(after_s)
            inject()
            try:
                await move
            except MachineFault as fault:
                await self.clock.sleep(settle_s)
                return fault
            raise AssertionError(f"the move to {targets_m} ended without a machine fault")

        return self.run(scenario())

    def truth_m(self, axis: str) -> float:
        """The physical (motor-side) position of an axis, which the master cannot see."""
        return self.drives[axis].sim.truth().motor_position_m


def make_bench(config: MachineConfig | None = None, *, start_positions_m: dict[str, float] | None = None,
               traces: list[Trace] | None = None, record_frames: bool = False,
               bitrate: int | None = None, master_heartbeat_ms: int = 50,
               configure: Callable[[MachineController], None] | None = None,
               tx_queue_frames: int | None = TX_QUEUE_FRAMES) -> Bench:
    """The machine of ``config`` on its bus (``config.bus.kind``), at rest, before boot.

    ``traces`` get every frame on the bus (CAN traces on CAN; one :class:`EthercatPcapTrace` on
    EtherCAT); ``record_frames`` keeps the CAN frames in ``Bench.frames`` (CAN only).
    ``tx_queue_frames`` bounds each CAN controller's TX queue (None: unbounded).
    """
    # the hardware checked against the drive, the feed-forward's model completed from the plant
    config = emulated(config or default_config())
    if config.bus.kind == "ethercat":
        return _ethercat_bench(config, start_positions_m=start_positions_m, traces=traces,
                               record_frames=record_frames, master_heartbeat_ms=master_heartbeat_ms,
                               configure=configure)
    clock = SimClock()
    net = SimCanNetwork(clock, bitrate=bitrate or config.bus.bitrate)
    frames: list[tuple[float, can.Message]] = []
    if traces or record_frames:
        def monitor(ev: BusEvent) -> None:
            if ev.kind in (BusEventKind.FRAME, BusEventKind.ERROR_FRAME) and ev.message is not None:
                if record_frames:
                    frames.append((ev.t_s, ev.message))
                for trace in traces or ():
                    trace.record(ev.message, ev.t_s)
            elif ev.kind is BusEventKind.FAULT:
                # an injected fault that is no error frame on the wire (a delay, a silent drop,
                # a killed node): candump has no comment line, so it is marked by an error frame
                for trace in traces or ():
                    trace.mark_fault(ev.t_s)
        net.add_monitor(monitor)
    # A drive cut off from the master (no RPDO, no SYNC) ramps down on its own one cycle after
    # the master notices the missing TPDO1 and quick-stops the others: the two carriages of a
    # gantry then stop together, each on its quick-stop ramp, rather than one dead at its last
    # target while the other ramps on (drives.node.DriveConfig.setpoint_loss_cycles).
    drives = build_drives(config, start_positions_m=start_positions_m,
                          setpoint_loss_cycles=config.bus.missing_tpdo_cycles + 1)
    hosts: dict[str, NodeHost] = {}
    for name, drive in drives.items():
        host = NodeHost(drive, clock, net.attach(name, tx_queue_limit=tx_queue_frames))
        host.start()
        host.emit(drive.boot(0))
        hosts[name] = host
    master = MachineController(config, net.attach("master", tx_queue_limit=tx_queue_frames), clock,
                               heartbeat_ms=master_heartbeat_ms, master_node_id=MASTER_NODE_ID)
    if configure is not None:
        configure(master)
    return Bench(config, clock, net, drives, hosts, master, frames)


#: Each ESC's free-running clock: its own power-on instant and a crystal a few ppm off. The
#: first slave is the DC reference, and the master's cycle runs on its time base (what a
#: master's "DC master shift" achieves), so it is not drifted.
_DC_DRIFTS_PPM = (0.0, 12.0, -8.0, 5.0, -15.0, 9.0)


def _ethercat_bench(config: MachineConfig, *, start_positions_m: dict[str, float] | None,
                    traces: list[Trace] | None, record_frames: bool, master_heartbeat_ms: int,
                    configure: Callable[[MachineController], None] | None) -> Bench:
    if record_frames:
        raise ValueError("record_frames keeps CAN frames: there are none on the EtherCAT-like bus "
                         "(trace the line with an EthercatPcapTrace)")
    pcaps = []
    for trace in traces or ():
        if not isinstance(trace, EthercatPcapTrace):
            raise ValueError(f"{type(trace).__name__} {trace.name}: a CAN trace has nothing to record on the "
                             "EtherCAT-like bus; trace it as an Ethernet pcap (EthercatPcapTrace, a .pcap file)")
        pcaps.append(trace)
    if len(pcaps) > 1:
        raise ValueError("one Ethernet pcap per EtherCAT line")
    clock = SimClock()
    bus = EthercatBus(clock, bitrate=config.bus.bitrate, trace=pcaps[0].writer if pcaps else None)
    drives = build_drives(config, start_positions_m=start_positions_m)
    slave_hosts: dict[str, SlaveNodeHost] = {}
    for k, (name, drive) in enumerate(drives.items()):
        dc_clock = DcClock(start_ns=1_000_000_007 * (k + 3), drift_ppm=_DC_DRIFTS_PPM[k % len(_DC_DRIFTS_PPM)])
        host = SlaveNodeHost(drive, clock, name=name, dc_clock=dc_clock)
        bus.attach(host.slave)
        host.start()
        slave_hosts[name] = host
    ecat = EthercatMaster(bus)
    link = EthercatLink(ecat, config.cycle_s)
    master = MachineController(config, link, clock, heartbeat_ms=master_heartbeat_ms,
                               master_node_id=MASTER_NODE_ID)
    if configure is not None:
        configure(master)
    line = EthercatLine(bus, ecat, link, {n: h.slave for n, h in slave_hosts.items()}, slave_hosts)
    return Bench(config, clock, bus, drives, {n: h.host for n, h in slave_hosts.items()}, master, [], line)
