"""A CANopen device hosted on a python-can bus with wall-clock time.

This is how a node meets the outside world: the ``canopen`` package, can-utils,
a PLC on real hardware. The device runs on a :class:`BackgroundLoop` so that a
blocking peer may share the process.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import can

from fieldbus.background import BackgroundLoop
from fieldbus.cia301.device import CanopenDevice
from fieldbus.clock import WallClock
from fieldbus.host import NodeHost
from fieldbus.transport import PythonCanTransport

T = TypeVar("T")


class HostedDevice:
    def __init__(self, device: CanopenDevice, bus: can.BusABC, *, boot: bool = True) -> None:
        self.device = device
        self.bus = bus
        self.loop = BackgroundLoop(f"node-{device.node_id}")
        self.clock = WallClock()
        self.clock.attach(self.loop.loop)
        self.transport = PythonCanTransport(bus, loop=self.loop.loop)
        self.host = NodeHost(device, self.clock, self.transport)
        self.loop.call(self.host.start)
        if boot:
            self.boot()

    def boot(self) -> None:
        self.loop.call(lambda: self.host.emit(self.device.boot(self.clock.now())))

    def call(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on the node's thread (to read or change its OD safely)."""
        return self.loop.call(fn)

    def close(self) -> None:
        self.loop.call(self.host.stop)
        self.transport.stop()
        self.loop.stop()
