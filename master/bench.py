"""A machine on the bench: emulated drives, the simulated CAN bus and the master, on one SimClock.

The demo, the benchmarks and the tests all start from here, so they exercise
the same wiring the daemon uses: every frame crosses the bit-timed CAN link
layer, every drive runs its own firmware loop, and the master sees only frames.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, TypeVar

import can

from drives.node import DriveNode
from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.clock import SimClock
from fieldbus.host import NodeHost
from fieldbus.trace import Trace
from master.config import MachineConfig, default_config
from master.emulation import build_drives
from master.machine import MASTER_NODE_ID, MachineController

T = TypeVar("T")


@dataclass
class Bench:
    config: MachineConfig
    clock: SimClock
    net: SimCanNetwork
    drives: dict[str, DriveNode]
    hosts: dict[str, NodeHost]
    master: MachineController
    frames: list[tuple[float, can.Message]] = field(default_factory=list)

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

        return self.clock.run(session())

    def truth_m(self, axis: str) -> float:
        """The physical (motor-side) position of an axis, which the master cannot see."""
        return self.drives[axis].sim.truth().motor_position_m


def make_bench(config: MachineConfig | None = None, *, start_positions_m: dict[str, float] | None = None,
               traces: list[Trace] | None = None, record_frames: bool = False,
               bitrate: int | None = None, master_heartbeat_ms: int = 50,
               configure: Callable[[MachineController], None] | None = None) -> Bench:
    config = config or default_config()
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
    drives = build_drives(config, start_positions_m=start_positions_m)
    hosts: dict[str, NodeHost] = {}
    for name, drive in drives.items():
        host = NodeHost(drive, clock, net.attach(name))
        host.start()
        host.emit(drive.boot(0.0))
        hosts[name] = host
    master = MachineController(config, net.attach("master"), clock, heartbeat_ms=master_heartbeat_ms,
                               master_node_id=MASTER_NODE_ID)
    if configure is not None:
        configure(master)
    return Bench(config, clock, net, drives, hosts, master, frames)
