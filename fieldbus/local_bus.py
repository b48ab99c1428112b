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
import functools
import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from fieldbus.clock import NS_PER_S, Clock, Timer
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


class FrameTimeClock(Clock):
    """The emulated machine's clock: ``base``'s time, one instant per frame, slipping over stalls.

    One instant per frame. On a real bus every controller sees a frame at one instant.
    Here the receivers of one frame run one after the other on the loop thread,
    microseconds apart; drives coupled in one mechanism (``drives.node.MachineLink``, a
    gantry) lock their cycles to the SYNC and must agree on when it came. During a
    delivery this clock therefore reads the frame's time.

    Slipping over stalls. The emulator shares its host: when the operating system or the
    hypervisor stops the process for a few milliseconds (on this project's 2-core VM a
    bare busy loop sees gaps of 3 to 50 ms a few times a minute), no frame moves and no
    drive runs, but wall time goes on. A drive catching up on its return would see the
    SYNCs stop for that long and its set-point freeze while its motor kept going; the
    master would count overruns and, after a long stall, lose heartbeats: faults the
    emulated machine itself never caused. So the machine's time stands still while its
    host cannot run it, by three rules:

    * with ``master_cycle_s`` (a master whose cycle of that period sleeps on this clock):
      a wake-up of ``sleep_until_ns`` (the master's cycle wakes at every SYNC and at every
      step) more than ``late_wake_tolerance_s`` after its time: the excess is not passed
      on. A late wake within the tolerance is left as it is, so the machine still sees the
      jitter it would see on a real-time host. And while the master sleeps, no other
      reading runs past its wake-up time: after a stall the drives' timers may fire before
      the master resumes, and they must not run the cycle the SYNC is due to start;
    * with ``sync_period_s``, for drives whose master is outside the process
      (``--drives-only``): a SYNC (COB-ID 0x080) that comes between half a period and
      ``sync_window_periods`` periods after the previous one is, for the drives, exactly
      one period after it. Not with an in-process master: its SYNCs are on the machine's
      grid already, and correcting them a second time would lock in a lag;
    * between any two readings more than ``max_gap_s`` of wall time apart (the machine
      reads its clock several times a cycle, so only a stall does that), the excess is
      not passed on. Inside the master's work (from a wake-up to its next sleep, where the
      clock is read every few tens of microseconds) the gap allowed is a tenth of a cycle,
      so a stall in the middle of the work is slipped over as well. What the rule would also
      hide, an emulator too slow for its cycle, shows as the share of time slipped, which is
      reported.

    The machine's time slips behind ``base`` by the difference; ``stalls``,
    ``slipped_s`` and ``max_stall_s`` count it. The traces, the socketcand bridge and MQTT
    keep wall time, so a stall still shows there, as SYNC period jitter.
    """

    simulated = False

    def __init__(self, base: Clock, bus: LocalBus, *, max_gap_s: float | None = None,
                 sync_period_s: float | None = None, sync_window_periods: float = 4.5,
                 master_cycle_s: float | None = None, late_wake_tolerance_s: float = 0.0) -> None:
        self.base = base
        self.bus = bus
        self.max_gap_ns = None if max_gap_s is None else round(max_gap_s * NS_PER_S)
        self.sync_period_ns = None if sync_period_s is None else round(sync_period_s * NS_PER_S)
        self.sync_window_periods = sync_window_periods
        self.late_wake_tolerance_ns = (None if master_cycle_s is None
                                       else round(late_wake_tolerance_s * NS_PER_S))
        # Between a wake-up of the master and its next sleep (its work: a SYNC delivered, or a
        # step and its RPDOs), the clock is read every few tens of microseconds (the longest
        # gap, a drive's SYNC with its plant step, is ~60 us here); a gap of a tenth of a cycle
        # there is the host stopping or slowing the work, which would otherwise end as an overrun.
        self._work_gap_ns: int | None = None
        self._cycle_ns: int | None = None
        if master_cycle_s is not None:
            self._cycle_ns = round(master_cycle_s * NS_PER_S)
            self._work_gap_ns = self._cycle_ns // 10
        self._cycling_until_ns: int | None = None
        self._pending_wake_ns: int | None = None
        self.slip_ns = 0
        self.stalls = 0
        self.max_stall_ns = 0
        self._last_ns: int | None = None
        self._last_sync_ns: int | None = None
        self._sync_frame: can.Message | None = None

    @property
    def slipped_s(self) -> float:
        return self.slip_ns / NS_PER_S

    @property
    def max_stall_s(self) -> float:
        """The longest single slip: the worst stall the machine was kept out of."""
        return self.max_stall_ns / NS_PER_S

    def _slip(self, excess_ns: int) -> None:
        self.slip_ns += excess_ns
        self.stalls += 1
        self.max_stall_ns = max(self.max_stall_ns, excess_ns)

    def now_ns(self) -> int:
        raw = self.bus.delivering_ns
        msg = self.bus.delivering if raw is not None else None
        t = (self.base.now_ns() if raw is None else raw) - self.slip_ns
        last = self._last_ns
        wake = self._pending_wake_ns
        gap = self.max_gap_ns
        if wake is not None:
            gap = None  # the master sleeps: its wake-up bounds the time (below)
        elif self._cycling_until_ns is not None and last is not None and last < self._cycling_until_ns:
            # inside the master's work, which reads the clock densely (judged by the last
            # reading: a long stall must not lift ``t`` out of the window and so escape the rule)
            gap = self._work_gap_ns
        if last is not None and gap is not None and t - last > gap:
            excess = t - last - gap
            self._slip(excess)
            t -= excess
        if wake is not None and t > wake:
            # the master is late for its wake-up (stalled): nothing else may run past it first
            self._slip(t - wake)
            t = wake
        period = self.sync_period_ns
        if msg is not None and period is not None and msg.arbitration_id == 0x080 \
                and not msg.is_extended_id:
            if msg is not self._sync_frame:  # the first reading of this SYNC's delivery
                self._sync_frame = msg
                prev = self._last_sync_ns
                if prev is not None and period // 2 < t - prev <= self.sync_window_periods * period:
                    if t - prev > period + period // 4:
                        self._slip(t - prev - period)
                    else:
                        self.slip_ns += t - prev - period  # the jitter of an external master
                    t = prev + period
                self._last_sync_ns = t
            else:
                t = self._last_sync_ns if self._last_sync_ns is not None else t
        if last is not None and t < last:
            t = last  # time never runs back
        self._last_ns = t
        return t

    def call_at_ns(self, when_ns: int, callback: Callable[..., Any], *args: Any) -> Timer:
        # Timers are not corrected for lateness: asyncio wakes them up to a millisecond late as
        # a matter of course, and the drives' own deadlines are usually met by a SYNC first.
        return self.base.call_at_ns(when_ns + self.slip_ns, callback, *args)

    async def sleep_until_ns(self, when_ns: int) -> None:
        base = self.base
        if self.late_wake_tolerance_ns is not None:
            self._pending_wake_ns = when_ns
        try:
            while True:
                await base.sleep_until_ns(when_ns + self.slip_ns)
                late = base.now_ns() - self.slip_ns - when_ns
                if late >= 0:
                    break  # (else the machine slipped while we slept: its time is not there yet)
        finally:
            self._pending_wake_ns = None
        tol = self.late_wake_tolerance_ns
        if tol is not None and late > tol:
            self._slip(late - tol)
            late = tol
        # the wake-up is a reading of the clock: the gap rule counts from it
        woke = when_ns + late
        if self._last_ns is None or woke > self._last_ns:
            self._last_ns = woke
        if self._cycle_ns is not None:
            # the master goes back to sleep within the cycle: until then, the work's gap rule holds
            self._cycling_until_ns = when_ns + self._cycle_ns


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


class LockstepHost:
    """Hosts drive nodes on wall time so that they run their cycles in step, like one machine.

    :class:`fieldbus.host.NodeHost` gives each node its own timer; on wall time a late loop
    makes the first node to wake catch up several cycles before the others run one. Drives
    coupled in one mechanism (``drives.node.MachineLink``: a gantry's beam advanced once for
    all three drives) need every member to run cycle k before any runs k + 1, as they do on
    simulated time. So here one timer serves all nodes: it catches up, deadline by
    deadline, in time order, every node that is due, each at its own deadline (not at "now").
    A received frame first brings every node up to the frame's time, then is handed to
    each, so a SYNC finds them all at the same point of their cycle.

    Frames the nodes produce are sent after the step that produced them, on each node's own
    port, so a frame never re-enters the hosts half-way through a step.
    """

    def __init__(self, clock: Clock, members: list[tuple[Any, LocalPort]]) -> None:
        self.clock = clock
        self.members = members
        self.running = False
        self._timer: Timer | None = None
        self._armed_for: float | None = None
        self._busy = False
        self._out: list[tuple[LocalPort, can.Message]] = []
        # Each member's next deadline, cached: asking every node after every frame would cost
        # more than the frames themselves (7 frames x 3 nodes per cycle).
        self._deadlines: list[float | None] = [None] * len(members)
        for i, (obj, port) in enumerate(members):
            # The member's acceptance filter, applied by the port: a frame the node has no use
            # for costs it nothing (of 7 frames a cycle, each drive wants 2).
            accepts = getattr(obj, "accepts", None)
            if accepts is None:
                port.add_receiver(functools.partial(self._on_frame, i))
            else:
                port.add_filtered_receiver(functools.partial(self._on_frame, i), accepts)

    def start(self) -> None:
        self.running = True
        self._tick()

    def stop(self) -> None:
        self.running = False
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def emit(self, obj: Any, frames: list[can.Message]) -> None:
        i = next(k for k, (o, _) in enumerate(self.members) if o is obj)
        for msg in frames:
            self.members[i][1].send(msg)
        self._deadlines[i] = obj.next_deadline_s()
        self._rearm()

    def _next_s(self) -> float | None:
        best = None
        for d in self._deadlines:
            if d is not None and (best is None or d < best):
                best = d
        return best

    def _catch_up(self, now_s: float) -> None:
        members, deadlines, out = self.members, self._deadlines, self._out
        while True:
            t_s = self._next_s()
            if t_s is None or t_s > now_s:
                return
            for i, d in enumerate(deadlines):
                if d == t_s:
                    obj, port = members[i]
                    for msg in obj.process(t_s):
                        out.append((port, msg))
                    deadlines[i] = obj.next_deadline_s()

    def _flush(self) -> None:
        out, self._out = self._out, []
        for port, msg in out:
            port.send(msg)

    def _on_frame(self, i: int, msg: can.Message) -> None:
        # The member's acceptance filter ran in the port already (see __init__).
        if not self.running:
            return
        obj, port = self.members[i]
        now_s = self.clock.now()
        nested = self._busy
        self._busy = True
        deadlines = self._deadlines
        try:
            if not nested:
                # _catch_up, entered only if some member is due (most frames find none)
                for d in deadlines:
                    if d is not None and d <= now_s:
                        self._catch_up(now_s)
                        break
            replies = obj.on_frame(msg, now_s)
            if replies:
                out = self._out
                for reply in replies:
                    out.append((port, reply))
            deadlines[i] = obj.next_deadline_s()
        finally:
            self._busy = nested
        if not nested and self._out:
            self._flush()
        if self.running:
            # _rearm's test, inline: most frames leave the earliest deadline where it was
            deadline = None
            for d in self._deadlines:
                if d is not None and (deadline is None or d < deadline):
                    deadline = d
            if deadline != self._armed_for or self._timer is None:
                self._rearm()

    def _tick(self) -> None:
        self._timer = None
        self._armed_for = None
        if not self.running:
            return
        if any(d is None for d in self._deadlines):
            self._deadlines = [obj.next_deadline_s() for obj, _ in self.members]
        self._busy = True
        try:
            self._catch_up(self.clock.now())
        finally:
            self._busy = False
        self._flush()
        self._rearm()

    def _rearm(self) -> None:
        if not self.running:
            return
        deadline = None  # _next_s(), inline
        for d in self._deadlines:
            if d is not None and (deadline is None or d < deadline):
                deadline = d
        if deadline == self._armed_for and self._timer is not None:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
            self._armed_for = None
        if deadline is not None:
            self._armed_for = deadline
            self._timer = self.clock.call_at(deadline, self._tick)
