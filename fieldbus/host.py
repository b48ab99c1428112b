"""Run a frame-and-time protocol object on a clock and a transport.

This is the "main loop" of an embedded node: frames received are fed to the
object, the object's ``process`` is called when its next deadline comes, and
whatever it returns is sent. There is exactly one pending timer per hosted
object, re-armed after every call, so an idle node costs nothing.

An object may also offer ``next_deadline_ns() -> int | None`` (the same instant in
integer nanoseconds, as the clock keeps it): the host then uses that, and a deadline
is compared and armed without a round trip through float seconds. An object with an
``accepts(cob_id)`` acceptance filter on a transport that can filter
(``add_filtered_receiver``, as :class:`fieldbus.can.link.SimCanPort` and
:class:`fieldbus.local_bus.LocalPort`) has the filter applied by the transport.
"""

from __future__ import annotations

from typing import Protocol

import can

from fieldbus.clock import Clock, Timer
from fieldbus.transport import FrameTransport


class Processable(Protocol):
    def on_frame(self, msg: can.Message, now_s: float) -> list[can.Message]: ...


    def process(self, now_s: float) -> list[can.Message]: ...

    def next_deadline_s(self) -> float | None: ...


class NodeHost:
    def __init__(self, obj: Processable, clock: Clock, transport: FrameTransport) -> None:
        self.obj = obj
        self.clock = clock
        self.transport = transport
        self._timer: Timer | None = None
        self._armed_for: float | int | None = None  # what _timer was armed for (s, or ns with _deadline_ns)
        self.running = False
        self._accepts = getattr(obj, "accepts", None)
        self._deadline_ns = getattr(obj, "next_deadline_ns", None)
        add_filtered = getattr(transport, "add_filtered_receiver", None)
        if self._accepts is not None and add_filtered is not None:
            add_filtered(self._on_accepted_frame, self._accepts)
        else:
            transport.add_receiver(self._on_frame)

    def start(self) -> None:
        """Call once the clock can take timers (inside the loop for a WallClock)."""
        self.running = True
        self._tick()

    def stop(self) -> None:
        self.running = False
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _send_all(self, frames: list[can.Message]) -> None:
        if frames:
            send = self.transport.send
            for msg in frames:
                send(msg)

    def emit(self, frames: list[can.Message]) -> None:
        """Send frames the object produced outside on_frame/process (boot-up, an application call)."""
        self._send_all(frames)
        self._rearm()

    def _on_frame(self, msg: can.Message) -> None:
        # The acceptance filter of a CAN controller: frames the node has no use for never
        # reach its software (and cost no deadline bookkeeping).
        if not self.running or (self._accepts is not None and not self._accepts(msg.arbitration_id)):
            return
        frames = self.obj.on_frame(msg, self.clock.now())
        if frames:
            self._send_all(frames)
        self._rearm()

    def _on_accepted_frame(self, msg: can.Message) -> None:
        # The transport applied the acceptance filter already.
        if not self.running:
            return
        frames = self.obj.on_frame(msg, self.clock.now())
        if frames:
            self._send_all(frames)
        self._rearm()

    def _tick(self) -> None:
        self._timer = None
        self._armed_for = None
        if not self.running:
            return
        frames = self.obj.process(self.clock.now())
        if frames:
            self._send_all(frames)
        self._rearm()

    def _rearm(self) -> None:
        if not self.running:
            return
        deadline_ns = self._deadline_ns
        deadline = self.obj.next_deadline_s() if deadline_ns is None else deadline_ns()
        if deadline == self._armed_for and self._timer is not None:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
            self._armed_for = None
        if deadline is not None:
            self._armed_for = deadline
            if deadline_ns is None:
                self._timer = self.clock.call_at(deadline, self._tick)
            else:
                self._timer = self.clock.call_at_ns(deadline, self._tick)
