"""What a node needs of a bus: send a frame, and be handed every frame received.

A CANopen device never knows which bus it is on. It sees a
:class:`FrameTransport`; adapters make a python-can ``BusABC`` (virtual,
socketcan, pcan, socketcand, ...), the simulated-time CAN link layer, or the
EtherCAT-like bus look like one.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Protocol

import can

FrameCallback = Callable[[can.Message], None]


class FrameTransport(Protocol):
    def send(self, msg: can.Message) -> None: ...

    def add_receiver(self, callback: FrameCallback) -> None: ...


class _Dispatch(can.Listener):
    def __init__(self, callbacks: list[FrameCallback]) -> None:
        self._callbacks = callbacks

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        for cb in self._callbacks:
            cb(msg)

    def on_error(self, exc: Exception) -> None:  # a bus read error must not kill the notifier
        pass


class PythonCanTransport:
    """A python-can bus as a transport, through python-can's own ``Notifier``.

    With ``loop`` given, the notifier hands each frame to the callbacks on that
    asyncio loop's thread, so the node and its timers stay single-threaded.
    """

    def __init__(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.bus = bus
        self._callbacks: list[FrameCallback] = []
        self._notifier = can.Notifier(bus, [_Dispatch(self._callbacks)], timeout=0.05, loop=loop)

    def send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError:
            # A full TX queue or a bus-off controller loses the frame, as real hardware would;
            # the protocol layer notices through its own timeouts.
            pass

    def add_receiver(self, callback: FrameCallback) -> None:
        self._callbacks.append(callback)

    def stop(self) -> None:
        self._notifier.stop()
