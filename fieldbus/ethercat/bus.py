"""The EtherCAT-like line: a master port, slaves in order, on the :class:`Clock`.

A frame leaves the master at ``t0`` (or when the port is free: frames queue
back to back). Slave i sees its first bit on port 0 at

    a_1 = t0 + c_1,    a_{i+1} = a_i + f_i + c_{i+1}

(``f_i`` the slave's forwarding delay, ``c_i`` the cable in front of it) and
processes the frame then, on the fly, in one event: every datagram is read or
written as it passes, so a later slave sees an earlier slave's changes. The
last slave (port 1 closed) turns the frame round; on the way back slave i's
port 1 sees it at

    r_{n-1} = a_n + f_n + c_n,    r_{i-1} = r_i + f_i + c_i

and the master has it all at ``r_0 + wire time``, where the wire time is the
frame at ``bitrate`` with preamble+SFD (8), FCS (4) and inter-frame gap (12)
bytes: ESCs forward cut-through, so the frame's own length is paid once. The
forwarding delay applies in both directions of a slave, which is what makes the
DC delay measurement of :mod:`fieldbus.ethercat.dc` exact here.

A slave that is not ``alive`` (powered off, cable cut) closes the link in front
of it: the slave before it turns the frame round, and the master sees a lower
working counter. With the first slave dead, the frame never returns.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from fieldbus.clock import Clock, SimClock
from fieldbus.ethercat.frame import EthercatFrame, wire_time_ns
from fieldbus.ethercat.slave import EthercatSlave
from fieldbus.trace.pcap import EthernetPcapWriter

#: Order of magnitude of an ESC with MII ports: processing in one direction, forwarding in the other.
DEFAULT_FORWARDING_DELAY_NS = 500
#: About 5 ns per metre of cable; 2 m between devices.
DEFAULT_CABLE_DELAY_NS = 10

ReturnCallback = Callable[[EthercatFrame, int], None]


@dataclass(frozen=True)
class FrameTiming:
    """When a frame sent at ``t0`` is where, in ns after ``t0``."""

    port0_ns: tuple[int, ...]
    port1_ns: tuple[int | None, ...]
    wire_ns: int
    round_trip_ns: int


class EthercatBus:
    def __init__(
        self,
        clock: Clock,
        bitrate: float = 100_000_000,
        forwarding_delay_ns: int = DEFAULT_FORWARDING_DELAY_NS,
        cable_delay_ns: int = DEFAULT_CABLE_DELAY_NS,
        *,
        trace: EthernetPcapWriter | None = None,
    ) -> None:
        self.clock = clock
        self.bitrate = bitrate
        self.forwarding_delay_ns = forwarding_delay_ns
        self.cable_delay_ns = cable_delay_ns
        self.trace = trace
        self.slaves: list[EthercatSlave] = []
        self._forwarding: list[int] = []
        self._cable: list[int] = []
        self._port_free_ns = 0
        self.frames_sent = 0
        self._timing: dict[tuple[int, int], FrameTiming] = {}
        #: Time the master's port spent sending (wire time, preamble and gap included), ns.
        self.busy_ns = 0

    def attach(self, slave: EthercatSlave, *, forwarding_delay_ns: int | None = None,
               cable_delay_ns: int | None = None) -> int:
        """Plug ``slave`` in at the end of the line; returns its position (0-based)."""
        slave.attach(self.clock)
        self._timing.clear()
        self.slaves.append(slave)
        self._forwarding.append(self.forwarding_delay_ns if forwarding_delay_ns is None else forwarding_delay_ns)
        self._cable.append(self.cable_delay_ns if cable_delay_ns is None else cable_delay_ns)
        return len(self.slaves) - 1

    def detach(self, slave: EthercatSlave) -> None:
        """Unplug ``slave``; the line closes behind the one before it."""
        i = self.slaves.index(slave)
        del self.slaves[i], self._forwarding[i], self._cable[i]
        self._timing.clear()

    def _reachable(self) -> int:
        n = 0
        for s in self.slaves:
            if not s.alive:
                break
            n += 1
        return n

    def timing(self, frame_length: int) -> FrameTiming:
        """Arrival times of a frame of ``frame_length`` bytes (no FCS) at the reachable slaves."""
        n = self._reachable()
        key = (frame_length, n)
        cached = self._timing.get(key)
        if cached is not None:
            return cached
        self._timing[key] = timing = self._compute_timing(frame_length, n)
        return timing

    def _compute_timing(self, frame_length: int, n: int) -> FrameTiming:
        wire = wire_time_ns(frame_length, self.bitrate)
        f, c = self._forwarding, self._cable
        a: list[int] = []
        t = 0
        for i in range(n):
            t += c[i]
            a.append(t)
            t += f[i]
        if n == 0:
            return FrameTiming((), (), wire, wire)
        r: list[int | None] = [None] * n
        back = a[n - 1] + f[n - 1]
        for i in range(n - 1, 0, -1):
            back += c[i]
            r[i - 1] = back
            back += f[i - 1]
        back += c[0]
        return FrameTiming(tuple(a), tuple(r), wire, back + wire)

    def bus_load(self) -> float:
        """Fraction of the time since 0 that the master's port was sending (frames queue back to back
        on it; every frame passes every slave on the fly, so this is the line's load too)."""
        now_ns = self.clock.now_ns()
        busy = self.busy_ns - max(0, self._port_free_ns - now_ns)
        return busy / now_ns if now_ns > 0 else 0.0

    def round_trip_ns(self, frame_length: int) -> int:
        return self.timing(frame_length).round_trip_ns

    def send(self, frame: EthercatFrame, on_return: ReturnCallback) -> int:
        """Transmit ``frame``; ``on_return(frame, t_ns)`` gets the processed copy when it is back.

        Returns the transmit time (ns). The master's object is not modified: the bus
        carries the encoded bytes, and the slaves work on a decoded copy.
        """
        # the timing needs the length alone (checked_length raises as encode does); the bytes are
        # made for a trace only
        t0 = max(self.clock.now_ns(), self._port_free_ns)
        timing = self.timing(frame.checked_length())
        self._port_free_ns = t0 + timing.wire_ns
        self.frames_sent += 1
        self.busy_ns += timing.wire_ns
        if self.trace is not None:
            self.trace.record(frame.encode(), t0)
        if not timing.port0_ns:
            return t0  # the first link is down: nothing comes back
        on_wire = frame.copy_on_wire()  # EthercatFrame.decode(raw), from the fields
        slaves = self.slaves[: len(timing.port0_ns)]
        for slave, a, r in zip(slaves, timing.port0_ns, timing.port1_ns, strict=True):
            self.clock.call_at_ns(t0 + a, self._pass, slave, on_wire, t0 + a, None if r is None else t0 + r)
        self.clock.call_at_ns(t0 + timing.round_trip_ns, self._returned, on_wire, on_return)
        return t0

    @staticmethod
    def _pass(slave: EthercatSlave, frame: EthercatFrame, port0_ns: int, port1_ns: int | None) -> None:
        if slave.alive:
            slave.on_frame(frame, port0_ns, port1_ns)

    def _returned(self, frame: EthercatFrame, on_return: ReturnCallback) -> None:
        now = self.clock.now_ns()
        if self.trace is not None:
            self.trace.record(frame.encode(), now)
        on_return(frame, now)

    def transfer(self, frame: EthercatFrame) -> EthercatFrame | None:
        """Send and wait for the return on a :class:`SimClock` (tests, scripts); None if it never returns."""
        if not isinstance(self.clock, SimClock):
            raise TypeError("EthercatBus.transfer needs a SimClock; use EthercatMaster on a wall clock")
        box: list[EthercatFrame] = []
        t0 = self.send(frame, lambda f, _t: box.append(f))
        clock = self.clock
        give_up_ns = t0 + self.round_trip_ns(frame.length) + 1
        while not box and (nxt := clock.next_timer_ns()) is not None and nxt <= give_up_ns:
            clock.advance_to_ns(nxt)
        if not box:
            clock.advance_to_ns(max(clock.now_ns(), give_up_ns))
        return box[0] if box else None
