"""An in-process CAN bus on the daemon's loop thread, and its uplink to a python-can bus.

Why not one python-can ``virtual`` bus per node. On wall time the daemon runs three
drives and the master at 1 kHz on one asyncio loop. With a ``can.Bus`` per node, every
frame is copied into every other bus's queue and handed back to the loop by each
bus's ``Notifier`` thread (``call_soon_threadsafe``): per cycle ~7 frames x 4 receivers,
four threads contending for the GIL with a loop that must wake within tens of
microseconds. ``benchmarks/wall_cycle.py --bus virtual`` measures that wiring against
this one.

:class:`LocalBus` instead delivers each frame synchronously, on the loop thread, to
every attached port but the sender's, in the order frames were sent (a frame sent from
inside a receiver is queued behind the one being delivered, so delivery never
recurses). It has no bit timing: on wall time the 100 us-scale timers of
``fieldbus.can.link.SimCanNetwork`` cannot be honoured by asyncio, and the drives do
not need them (the SYNC-to-RPDO schedule is the master's).

The outside world sees the bus through exactly one python-can bus instance
(:class:`PythonCanUplink`, the configured ``[bus]`` interface: ``virtual``,
``socketcan``, ``pcan``, ...) and through the socketcand bridge and traces, which
attach to the :class:`LocalBus` as ports and monitors.
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import Callable

import can

from fieldbus.clock import NS_PER_S, Clock
from fieldbus.transport import FrameCallback, PythonCanTransport

log = logging.getLogger("servonet.bus")

#: A monitor sees every frame on the bus with the clock time it was sent at.
BusMonitor = Callable[[can.Message, float], None]


class LocalPort:
    """One controller on a :class:`LocalBus`: a :class:`fieldbus.transport.FrameTransport`."""

    def __init__(self, bus: LocalBus, name: str) -> None:
        self.bus = bus
        self.name = name
        #: (callback, acceptance filter or None), in the order they were added.
        self.receivers: list[tuple[FrameCallback, Callable[[int], bool] | None]] = []
        self.frames_sent = 0

    def send(self, msg: can.Message) -> None:
        self.frames_sent += 1
        self.bus.transmit(msg, self)

    def add_receiver(self, callback: FrameCallback) -> None:
        self.receivers.append((callback, None))

    def add_filtered_receiver(self, callback: FrameCallback, accepts: Callable[[int], bool]) -> None:
        """A receiver handed only the frames whose CAN ID ``accepts`` (a controller's acceptance filter)."""
        self.receivers.append((callback, accepts))


class LocalBus:
    """Synchronous frame delivery to every attached port on one thread (see the module doc)."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.ports: list[LocalPort] = []
        self._monitors: list[BusMonitor] = []
        self._queue: deque[tuple[can.Message, LocalPort | None]] = deque()
        self._delivering = False
        self._delivery_ns: int | None = None
        #: The frame being delivered now (valid while :attr:`delivering_ns` is not None).
        self.delivering: can.Message | None = None
        self.frames = 0
        self.receiver_errors = 0

    def attach(self, name: str) -> LocalPort:
        port = LocalPort(self, name)
        self.ports.append(port)
        return port

    def add_monitor(self, monitor: BusMonitor) -> None:
        self._monitors.append(monitor)

    def transmit(self, msg: can.Message, sender: LocalPort | None = None) -> None:
        queue = self._queue
        queue.append((msg, sender))
        if self._delivering:
            return
        self._delivering = True
        clock, ports, monitors = self.clock, self.ports, self._monitors
        try:
            while queue:
                msg, sender = queue.popleft()
                # The delivery of one frame (written out here: seven frames a cycle).
                self.frames += 1
                now_ns = clock.now_ns()
                self._delivery_ns = now_ns
                self.delivering = msg
                if monitors:
                    now_s = now_ns / NS_PER_S
                    for monitor in monitors:
                        monitor(msg, now_s)
                can_id = msg.arbitration_id
                for port in ports:
                    if port is sender:
                        continue
                    for cb, accepts in port.receivers:
                        try:
                            if accepts is None or accepts(can_id):
                                cb(msg)
                        except Exception:
                            # One receiver's bug must not stop the frame reaching the others (on
                            # a real bus every controller gets it regardless); logged once per
                            # hundred.
                            self.receiver_errors += 1
                            if self.receiver_errors % 100 == 1:
                                log.exception("receiver on port %s failed (%d so far)", port.name,
                                              self.receiver_errors)
        finally:
            self._delivering = False
            self._delivery_ns = None

    @property
    def delivering_ns(self) -> int | None:
        """The clock time of the frame being delivered now, or None outside a delivery."""
        return self._delivery_ns


class PythonCanUplink:
    """The :class:`LocalBus` bridged to one python-can bus: frames go both ways, never echoed.

    A frame from the local bus is sent on ``bus``; a frame received from ``bus`` is put on
    the local bus from the uplink's own port, so it is not sent back out. The python-can
    ``Notifier`` hands received frames to the loop thread (``loop``).
    """

    PORT_NAME = "uplink"

    def __init__(self, local: LocalBus, bus: can.BusABC, loop: asyncio.AbstractEventLoop) -> None:
        self.bus = bus
        self.port = local.attach(self.PORT_NAME)
        self.transport = PythonCanTransport(bus, loop)
        self.port.add_receiver(self.transport.send)
        self.transport.add_receiver(self.port.send)

    def stop(self) -> None:
        self.transport.stop()
        self.bus.shutdown()
