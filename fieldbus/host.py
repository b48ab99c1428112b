"""Run frame-and-time protocol objects on a clock and a transport: one node, or many in lock-step.

This is the "main loop" of an embedded node: frames received are fed to the
object, the object's ``process`` is called when its next deadline comes, and
whatever it returns is sent. The time is read from the clock here, in integer
nanoseconds, and handed to the object with each call (``on_frame(msg, now_ns)``,
``process(now_ns)``); the object never reads a clock. There is exactly one pending
timer per host (:class:`DeadlineTimer`), re-armed for the earliest deadline after
every call, so an idle node costs nothing.

* :class:`NodeHost` hosts one object, on any clock and transport.
* :class:`LockstepHost` hosts several drive nodes on one timer, so that they run
  their cycles in step, like one machine (on wall time, where a late loop would
  otherwise let one node catch up several cycles before the others run one).
* :class:`HostedDevice` is a node on a python-can bus with wall-clock time, on a
  background thread: how a node meets the ``canopen`` package, can-utils, a PLC.

An object with an ``accepts(cob_id)`` acceptance filter on a transport that can filter
(``add_filtered_receiver``, as :class:`fieldbus.can.link.SimCanPort` and
:class:`fieldbus.local_bus.LocalPort`) has the filter applied by the transport.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

import can

from fieldbus.background import BackgroundLoop
from fieldbus.clock import Clock, Timer, WallClock
from fieldbus.transport import FrameCallback, FrameTransport, PythonCanTransport

T = TypeVar("T")


class Processable(Protocol):
    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]: ...

    def process(self, now_ns: int) -> list[can.Message]: ...

    def next_deadline_ns(self) -> int | None: ...


class BootableNode(Processable, Protocol):
    """A node that is powered on (:meth:`boot`) by its host: a CANopen device, a drive."""

    node_id: int

    def boot(self, now_ns: int) -> list[can.Message]: ...


def attach_receiver(obj: object, transport: FrameTransport, on_frame: FrameCallback) -> None:
    """Hand ``on_frame`` the frames ``obj`` accepts (its ``accepts(cob_id)``, if it has one).

    The acceptance filter of a CAN controller: frames the node has no use for never reach
    its software (and cost no deadline bookkeeping). A transport that can filter applies
    it itself; on another, the filter runs before ``on_frame``.
    """
    accepts: Callable[[int], bool] | None = getattr(obj, "accepts", None)
    if accepts is None:
        transport.add_receiver(on_frame)
        return
    add_filtered = getattr(transport, "add_filtered_receiver", None)
    if add_filtered is not None:
        add_filtered(on_frame, accepts)
        return

    def filtered(msg: can.Message) -> None:
        if accepts(msg.arbitration_id):
            on_frame(msg)

    transport.add_receiver(filtered)


class DeadlineTimer:
    """A host's one pending timer, armed for the earliest deadline of what it runs.

    :meth:`arm` with the deadline it is armed for already does nothing (most frames leave a
    node's next deadline where it was); another deadline replaces the timer; None cancels
    it. When the timer fires, ``callback`` runs with the timer already disarmed.
    """

    __slots__ = ("clock", "callback", "timer", "armed_for_ns")

    def __init__(self, clock: Clock, callback: Callable[[], None]) -> None:
        self.clock = clock
        self.callback = callback
        self.timer: Timer | None = None
        self.armed_for_ns: int | None = None

    def arm(self, deadline_ns: int | None) -> None:
        timer = self.timer
        if timer is not None:
            if deadline_ns == self.armed_for_ns:
                return
            timer.cancel()
            self.timer = None
            self.armed_for_ns = None
        if deadline_ns is not None:
            self.armed_for_ns = deadline_ns
            self.timer = self.clock.call_at_ns(deadline_ns, self._fire)

    def cancel(self) -> None:
        self.arm(None)

    def _fire(self) -> None:
        self.timer = None
        self.armed_for_ns = None
        self.callback()


class NodeHost:
    def __init__(self, obj: Processable, clock: Clock, transport: FrameTransport) -> None:
        self.obj = obj
        self.clock = clock
        self.transport = transport
        self.running = False
        self._timer = DeadlineTimer(clock, self._tick)
        attach_receiver(obj, transport, self._on_frame)
        # A controller that reports its error state (fieldbus.can.link.SimCanPort) to a node
        # that reacts to it (a drive: bus-off is a communication error, CiA 301 7.5.2.32).
        on_state = getattr(obj, "on_controller_state", None)
        add_state_listener = getattr(transport, "add_state_listener", None)
        if on_state is not None and add_state_listener is not None:
            add_state_listener(self._on_controller_state)

    def _on_controller_state(self, state: Any) -> None:
        if not self.running:
            return
        frames = self.obj.on_controller_state(state, self.clock.now_ns())  # type: ignore[attr-defined]
        if frames:
            self._send_all(frames)
        self._rearm()

    def start(self) -> None:
        """Call once the clock can take timers (inside the loop for a WallClock)."""
        self.running = True
        self._tick()

    def stop(self) -> None:
        self.running = False
        self._timer.cancel()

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
        # attach_receiver applied the acceptance filter already.
        if not self.running:
            return
        frames = self.obj.on_frame(msg, self.clock.now_ns())
        if frames:
            self._send_all(frames)
        self._rearm()

    def _tick(self) -> None:
        if not self.running:
            return
        frames = self.obj.process(self.clock.now_ns())
        if frames:
            self._send_all(frames)
        self._rearm()

    def _rearm(self) -> None:
        if self.running:
            self._timer.arm(self.obj.next_deadline_ns())


class LockstepHost:
    """Hosts drive nodes on one clock so that they run their cycles in step, like one machine.

    :class:`NodeHost` gives each node its own timer; on wall time a late loop makes the
    first node to wake catch up several cycles before the others run one. Drives coupled
    in one mechanism (``drives.node.MachineLink``: a gantry's beam advanced once for all
    three drives) need every member to run cycle k before any runs k + 1, as they do on
    simulated time. So here one timer serves all nodes: it catches up, deadline by
    deadline, in time order, every node that is due, each at its own deadline (not at
    "now"; a deadline before the instant the host has already reached, as
    :data:`~fieldbus.cia301.service.AT_ONCE_NS`, runs at that instant, so a member's time
    never runs back). A received frame first brings every node up to the frame's time,
    then is handed to each, so a SYNC finds them all at the same point of their cycle.

    Frames the nodes produce are sent after the step that produced them, on each node's own
    port, so a frame never re-enters the hosts half-way through a step.
    """

    def __init__(self, clock: Clock, members: list[tuple[Any, FrameTransport]]) -> None:
        self.clock = clock
        self.members = members
        self.running = False
        self._timer = DeadlineTimer(clock, self._tick)
        self._busy = False
        self._out: list[tuple[FrameTransport, can.Message]] = []
        # Each member's next deadline, cached: asking every node after every frame would cost
        # more than the frames themselves (7 frames x 3 nodes per cycle).
        self._deadlines: list[int | None] = [None] * len(members)
        #: The latest instant handed to a member (a frame's, or a deadline's).
        self._reached_ns: int | None = None
        for i, (obj, port) in enumerate(members):
            # The member's acceptance filter, applied by the port where it can: a frame the
            # node has no use for costs it nothing (of 7 frames a cycle, each drive wants 2).
            attach_receiver(obj, port, functools.partial(self._on_frame, i))

    def start(self) -> None:
        self.running = True
        self._tick()

    def stop(self) -> None:
        self.running = False
        self._timer.cancel()

    def emit(self, obj: Any, frames: list[can.Message]) -> None:
        i = next(k for k, (o, _) in enumerate(self.members) if o is obj)
        for msg in frames:
            self.members[i][1].send(msg)
        self._deadlines[i] = obj.next_deadline_ns()
        self._rearm()

    def _next_ns(self) -> int | None:
        best = None
        for d in self._deadlines:
            if d is not None and (best is None or d < best):
                best = d
        return best

    def _catch_up(self, now_ns: int) -> None:
        members, deadlines, out = self.members, self._deadlines, self._out
        while True:
            t_ns = self._next_ns()
            if t_ns is None or t_ns > now_ns:
                return
            reached = self._reached_ns
            at_ns = t_ns if reached is None or t_ns > reached else reached
            self._reached_ns = at_ns
            for i, d in enumerate(deadlines):
                if d == t_ns:
                    obj, port = members[i]
                    for msg in obj.process(at_ns):
                        out.append((port, msg))
                    deadlines[i] = obj.next_deadline_ns()

    def _flush(self) -> None:
        out, self._out = self._out, []
        for port, msg in out:
            port.send(msg)

    def _on_frame(self, i: int, msg: can.Message) -> None:
        # The member's acceptance filter ran already (see __init__).
        if not self.running:
            return
        obj, port = self.members[i]
        now_ns = self.clock.now_ns()
        nested = self._busy
        self._busy = True
        deadlines = self._deadlines
        try:
            if not nested:
                # _catch_up, entered only if some member is due (most frames find none)
                for d in deadlines:
                    if d is not None and d <= now_ns:
                        self._catch_up(now_ns)
                        break
            reached = self._reached_ns
            if reached is None or now_ns > reached:
                self._reached_ns = now_ns
            replies = obj.on_frame(msg, now_ns)
            if replies:
                out = self._out
                for reply in replies:
                    out.append((port, reply))
            deadlines[i] = obj.next_deadline_ns()
        finally:
            self._busy = nested
        if not nested and self._out:
            self._flush()
        self._rearm()

    def _tick(self) -> None:
        if not self.running:
            return
        if any(d is None for d in self._deadlines):
            self._deadlines = [obj.next_deadline_ns() for obj, _ in self.members]
        self._busy = True
        try:
            self._catch_up(self.clock.now_ns())
        finally:
            self._busy = False
        self._flush()
        self._rearm()

    def _rearm(self) -> None:
        if self.running:
            self._timer.arm(self._next_ns())


class HostedDevice:
    """A node hosted on a python-can bus with wall-clock time, on a background thread.

    This is how a node meets the outside world: the ``canopen`` package, can-utils,
    a PLC on real hardware. The node runs on a :class:`BackgroundLoop` so that a
    blocking peer may share the process.
    """

    def __init__(self, device: BootableNode, bus: can.BusABC, *, boot: bool = True) -> None:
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
        self.loop.call(lambda: self.host.emit(self.device.boot(self.clock.now_ns())))

    def call(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on the node's thread (to read or change its OD safely)."""
        return self.loop.call(fn)

    def close(self) -> None:
        self.loop.call(self.host.stop)
        self.transport.stop()
        self.loop.stop()
