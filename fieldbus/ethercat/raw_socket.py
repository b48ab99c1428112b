"""The line of emulated ESCs on a real wire: raw Ethernet on a Linux interface (AF_PACKET, 0x88A4).

A real EtherCAT master (SOEM, IgH, TwinCAT, a PLC) sends its frames out of a network interface; the
slaves process each frame as it passes and the last one sends it back, so the master receives it on
the same port, working counters raised and read data filled in. :class:`RawEthercatLine` is that line
for a master on the other end of any Linux interface: a veth pair on one machine, a TAP device, or a
NIC cabled to the master's NIC.

* Every EtherCAT frame (EtherType 0x88A4) that arrives is decoded and passed through the slaves in
  line order, each at the instant the bus timing model gives for its port 0 (the frame's arrival
  plus cables and forwarding delays: :meth:`EthercatBus.timing`); the frame goes back out of the
  same interface at once, and only then does each slave's firmware react to it (AL control,
  mailbox, the process-data cycle: :meth:`EthercatSlave.after_frame`), as an ESC forwards a frame
  long before its application has served the interrupt. A frame is never held: the master's
  round trip is the host's turn-around, not an emulated delay.
* The returned frame carries the source MAC with bit 1 of its first byte set (locally
  administered), as every ESC's port 0 sets it (ETG.1000.4): a master can tell its own frames on
  the wire from returned ones.
* Time is the clock's: wall time for a real master (the daemon's lets the emulated machine slip over
  host stalls). SYNC0, the SyncManager watchdog, the drives' loops run on it; the slaves'
  distributed clocks count from it. The trace has Unix time, as a capture on the wire would.
* Frames we send ourselves are not received again: the socket is bound to EtherType 0x88A4 (the
  kernel gives protocol-bound packet sockets no copy of outgoing frames), and a frame marked
  PACKET_OUTGOING is skipped all the same.
* A host stall must not turn into a queue: a frame that waited longer than ``max_age_s`` before the
  process got to it is dropped (counted as stale), as a frame lost on the wire.
* :meth:`close` is pulling the cable: the slaves keep running (their SM watchdog drops them from
  OP), the master sees no frame come back. :meth:`open` plugs it in again.

Opening needs the interface and CAP_NET_RAW (root): without one or the other, :class:`RawSocketError`
says which. Python's socket module speaks AF_PACKET itself; there is no Python package for the slave
side of EtherCAT (pysoem and others are masters), so the frame handling is the project's own.
"""

from __future__ import annotations

import asyncio
import errno
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass, field

from fieldbus.clock import Clock
from fieldbus.ethercat.bus import DEFAULT_CABLE_DELAY_NS, DEFAULT_FORWARDING_DELAY_NS, EthercatBus
from fieldbus.ethercat.frame import ETHERTYPE_ETHERCAT, EthercatFrame
from fieldbus.ethercat.slave import EthercatSlave
from fieldbus.trace.pcap import EthernetPcapWriter

SO_TIMESTAMPNS = 35  # Linux: the kernel's receive time of each frame (CLOCK_REALTIME, ns)
SOL_PACKET = 263
PACKET_ADD_MEMBERSHIP = 1
PACKET_MR_PROMISC = 1
PACKET_OUTGOING = 4
#: Bit 1 of the first source MAC byte: "locally administered", set by an ESC on the way back.
SOURCE_MAC_RETURNED = 0x02
_ETHERTYPE_BYTES = struct.pack(">H", ETHERTYPE_ETHERCAT)
#: A frame that waited longer than this in the host's receive queue is dropped, not answered: a wire
#: has no queue, and a master has stopped waiting for it (SOEM's default is 2 ms, the generous
#: settings of our tests 50 ms). Answering it would only feed the backlog that delayed it, and a
#: master that reuses frame indices (SOEM: 16 of them) could take the old answer for a new one.
DEFAULT_MAX_AGE_S = 0.1
_RECV_BYTES = 1 << 14


_ANCILLARY_BYTES = socket.CMSG_SPACE(16)


def _kernel_time_ns(ancillary: list[tuple[int, int, bytes]]) -> int:
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack_from("qq", data)
            return sec * 1_000_000_000 + nsec
    return 0


class RawSocketError(Exception):
    """The line cannot be put on the interface; the message names the interface and the reason."""

    def __init__(self, iface: str, reason: str, *, missing_interface: bool = False,
                 permission: bool = False) -> None:
        super().__init__(f"{iface}: {reason}")
        self.iface = iface
        self.missing_interface = missing_interface
        self.permission = permission


def open_raw_socket(iface: str) -> socket.socket:
    """A non-blocking AF_PACKET socket on ``iface`` for EtherType 0x88A4, in promiscuous mode.

    Raises RawSocketError: the interface does not exist (checked first: that needs no privilege),
    or the process may not open raw sockets (no CAP_NET_RAW: not root).
    """
    try:
        ifindex = socket.if_nametoindex(iface)
    except OSError:
        raise RawSocketError(iface, f"no network interface {iface!r} (see `ip link`)",
                             missing_interface=True) from None
    try:
        sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETHERTYPE_ETHERCAT))
    except PermissionError:
        raise RawSocketError(iface, "raw Ethernet (AF_PACKET) needs root or CAP_NET_RAW; "
                             "run as root, or: setcap cap_net_raw+ep on the Python interpreter",
                             permission=True) from None
    try:
        sock.bind((iface, ETHERTYPE_ETHERCAT))
        # Any destination address: EtherCAT frames are broadcast by convention, not by rule.
        mreq = struct.pack("iHH8s", ifindex, PACKET_MR_PROMISC, 0, b"")
        sock.setsockopt(SOL_PACKET, PACKET_ADD_MEMBERSHIP, mreq)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        if exc.errno in (errno.ENODEV, errno.ENXIO):
            raise RawSocketError(iface, f"no network interface {iface!r}", missing_interface=True) from None
        raise RawSocketError(iface, f"cannot bind a raw socket: {exc.strerror}") from None
    return sock


@dataclass
class LineCounters:
    """What the line has seen since it was made."""

    frames: int = 0  # EtherCAT frames processed and sent back
    malformed: int = 0  # EtherCAT frames that could not be decoded (dropped, as an ESC drops a bad FCS)
    send_errors: int = 0  # frames that could not be sent back (link down)
    receive_errors: int = 0
    stale: int = 0  # frames older than the line's max_age_s when it got to them: dropped
    #: Turn-around of the recent frames: from the kernel's receive time to our send, ns. It is the
    #: time the frame spent in this host (queued, waiting for the process, processed), the part of
    #: the master's round trip the emulation adds; a host that stalls the process shows here.
    turnaround_ns: deque[int] = field(default_factory=lambda: deque(maxlen=100_000))

    def turnaround_summary(self) -> str:
        values = sorted(self.turnaround_ns)
        if not values:
            return "no frames"
        def at(q: float) -> float:
            return values[min(len(values) - 1, int(q * len(values)))] / 1e3
        return f"turn-around p50 {at(0.5):.0f} us, p99 {at(0.99):.0f} us, max {values[-1] / 1e3:.0f} us"


class RawEthercatLine:
    """The slaves of ``bus`` (attach them there, or with :meth:`attach`) on interface ``iface``."""

    def __init__(self, iface: str, clock: Clock, *, forwarding_delay_ns: int = DEFAULT_FORWARDING_DELAY_NS,
                 cable_delay_ns: int = DEFAULT_CABLE_DELAY_NS, trace: EthernetPcapWriter | None = None,
                 max_age_s: float = DEFAULT_MAX_AGE_S) -> None:
        self.iface = iface
        self.max_age_ns = round(max_age_s * 1e9)
        self.clock = clock
        #: The timing model and the slaves' clock; its ``send`` is not used (the master is outside).
        self.bus = EthercatBus(clock, forwarding_delay_ns=forwarding_delay_ns, cable_delay_ns=cable_delay_ns)
        self.trace = trace
        if trace is not None:
            trace.epoch_offset_ns = 0  # records carry Unix time: what a capture on the wire shows
        self.counters = LineCounters()
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def slaves(self) -> list[EthercatSlave]:
        return self.bus.slaves

    def attach(self, slave: EthercatSlave) -> int:
        return self.bus.attach(slave)

    @property
    def plugged(self) -> bool:
        return self._sock is not None

    # --- the socket -----------------------------------------------------------------------------
    def open(self) -> None:
        """Plug in: open the socket and serve it on the running asyncio loop."""
        if self._sock is not None:
            return
        sock = open_raw_socket(self.iface)
        loop = asyncio.get_running_loop()
        self._sock, self._loop = sock, loop
        loop.add_reader(sock.fileno(), self._readable)

    def close(self) -> None:
        """Unplug: stop answering (the slaves run on; their watchdogs notice)."""
        sock, self._sock = self._sock, None
        if sock is None:
            return
        if self._loop is not None:
            self._loop.remove_reader(sock.fileno())
        sock.close()
        if self.trace is not None:
            self.trace.flush()

    def _readable(self) -> None:
        sock = self._sock
        while sock is not None:
            try:
                raw, ancillary, _flags, address = sock.recvmsg(_RECV_BYTES, _ANCILLARY_BYTES)
            except BlockingIOError:
                return
            except OSError as exc:
                self.counters.receive_errors += 1
                if exc.errno in (errno.ENETDOWN, errno.ENXIO, errno.ENODEV):
                    return  # link down: frames come again when it is up
                raise
            if address[2] == PACKET_OUTGOING or raw[12:14] != _ETHERTYPE_BYTES:
                continue
            received_ns = _kernel_time_ns(ancillary)
            if received_ns and time.time_ns() - received_ns > self.max_age_ns:
                self.counters.stale += 1  # the master gave up on it long ago: lost, not answered late
                continue
            if self.serve(raw, sock) is not None and received_ns:
                self.counters.turnaround_ns.append(time.time_ns() - received_ns)
            sock = self._sock

    def serve(self, raw: bytes, sock: socket.socket | None = None) -> bytes | None:
        """One frame from the wire: through the slaves, back out (if ``sock``), then the firmware.
        Returns the frame as sent back, or None for a frame that could not be decoded."""
        now = self.clock.now_ns()
        try:
            frame = EthercatFrame.decode(raw)
        except ValueError:
            self.counters.malformed += 1
            return None
        if self.trace is not None:
            self.trace.record(raw, time.time_ns())
        slaves = self.reachable()
        timing = self.bus.timing(len(raw))
        for slave, a, r in zip(slaves, timing.port0_ns, timing.port1_ns, strict=False):
            slave.pass_frame(frame, now + a, None if r is None else now + r)
        if not slaves:
            return None  # nobody on the line: the frame is lost, as with the first cable cut
        frame.src = bytes([frame.src[0] | SOURCE_MAC_RETURNED]) + frame.src[1:]
        out = frame.encode()
        if len(out) < len(raw):
            out = out.ljust(len(raw), b"\x00")  # keep the master's padding
        if sock is not None:
            try:
                sock.send(out)
            except OSError:
                self.counters.send_errors += 1
        self.counters.frames += 1
        if self.trace is not None:
            self.trace.record(out, time.time_ns())
        for slave in slaves:
            slave.after_frame()
        return out

    def reachable(self) -> list[EthercatSlave]:
        out = []
        for s in self.bus.slaves:
            if not s.alive:
                break
            out.append(s)
        return out
