"""CAN link layer on simulated time: arbitration, delivery, error confinement.

:class:`SimCanNetwork` is one CAN bus. Every attached :class:`SimCanPort` is a
:class:`fieldbus.transport.FrameTransport`, so a node hosted with
:class:`fieldbus.host.NodeHost` attaches unchanged.

The model, bit-accurate in time (bit time = 1 / bitrate, frame lengths from
:mod:`fieldbus.can.bits`):

* **TX queue.** Each controller keeps its pending frames ordered by priority
  (arbitration field, lowest first; FIFO among equal IDs), as a controller
  with several TX mailboxes that always offers its highest-priority one
  does. A frame sent while a lower-priority one is on the wire waits for the
  next arbitration.
* **Arbitration.** When the bus is idle (end of the 3 intermission bits) the
  head frames of all controllers contend. The arbitration field is compared
  bit by bit, dominant (0) winning: base ``ID[10..0] RTR IDE`` and extended
  ``ID[28..18] SRR IDE ID[17..0] RTR``. So a base frame beats an extended
  frame with the same top 11 bits (its RTR/IDE are dominant where SRR/IDE are
  recessive), and a data frame beats a remote frame of the same ID. Two
  controllers sending the same arbitration field at once is a CANopen
  configuration error; the model lets the one attached first win instead of
  simulating the collision. Frames queued while the bus is busy, or at the
  instant it goes idle from the same callback chain, contend together.
* **Delivery** happens at the end of the EOF (before intermission), to every
  other port that is receiving (not killed, not bus-off), with the received
  copy's ``timestamp`` set to the delivery time; the transmitter's TX listeners
  are told of the successful transmission at the same instant. (ISO lets
  receivers accept at the last-but-one EOF bit; one instant for both keeps
  traces simple.)
* **Acknowledgement.** A frame nobody acknowledges (no other receiving,
  non-listen-only port) is an ACK error, as on a real bus: a lone node
  retransmits forever and ends up error-passive with TEC = 128. Pass
  ``require_ack=False`` to let a lone port's frames succeed.
* **Errors** (injected by :mod:`fieldbus.faults.link`, or the missing ACK)
  produce an error frame (6 flag + 8 delimiter bits) at the bit where they are
  detected, the counters move by the ISO 11898-1 rules
  (:mod:`fieldbus.can.confinement`), and the frame goes back to its
  controller's queue for automatic retransmission. A bus-off controller
  neither sends nor receives; its queue is kept and resumes after recovery
  (128 x 11 recessive bits).

Monitors (``add_monitor``) see every :class:`BusEvent`: frames delivered,
error frames (``can.Message(is_error_frame=True)`` in SocketCAN's error-frame
encoding, so a candump writer logs them meaningfully), injected faults, and
error-state changes.
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol

import can

from fieldbus.can.bits import INTERMISSION_BITS, TAIL_BITS, stuffed_bits
from fieldbus.can.confinement import (
    ERROR_FLAG_BITS,
    ERROR_FRAME_BITS,
    RECOVERY_SEQUENCE_BITS,
    SUSPEND_TRANSMISSION_BITS,
    ErrorCounters,
    ErrorKind,
    ErrorState,
    error_flag_start_bit,
)
from fieldbus.clock import NS_PER_S, Clock, SimClock, Timer
from fieldbus.transport import FrameCallback

# SocketCAN error-frame encoding (linux/can/error.h): error class in the CAN ID, details in data.
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40
CAN_ERR_PROT_BIT = 0x01
CAN_ERR_PROT_FORM = 0x02
CAN_ERR_PROT_STUFF = 0x04
CAN_ERR_PROT_TX = 0x80
CAN_ERR_PROT_LOC_CRC_SEQ = 0x08
CAN_ERR_PROT_LOC_ACK = 0x19
CAN_ERR_PROT_LOC_EOF = 0x1A

_PROT_TYPE = {
    ErrorKind.BIT: CAN_ERR_PROT_BIT,
    ErrorKind.STUFF: CAN_ERR_PROT_STUFF,
    ErrorKind.FORM: CAN_ERR_PROT_FORM,
    ErrorKind.CRC: 0,
    ErrorKind.ACK: 0,
    ErrorKind.EOF_LAST_BIT: CAN_ERR_PROT_FORM,
}
_PROT_LOC = {ErrorKind.CRC: CAN_ERR_PROT_LOC_CRC_SEQ, ErrorKind.ACK: CAN_ERR_PROT_LOC_ACK, ErrorKind.EOF_LAST_BIT: CAN_ERR_PROT_LOC_EOF}


class BusEventKind(StrEnum):
    FRAME = "frame"  # a frame delivered (message = the received copy)
    ERROR_FRAME = "error-frame"  # message = can.Message(is_error_frame=True); original = the frame hit
    FAULT = "fault"  # an injected fault that is not an error frame (delay, silent drop, kill...)
    STATE = "state"  # a controller's error state changed (text = "old -> new")


@dataclass(frozen=True, slots=True)
class BusEvent:
    kind: BusEventKind
    t_s: float
    port: str  # the transmitter, or the port the fault/state change concerns
    message: can.Message | None = None
    text: str = ""
    original: can.Message | None = None  # the frame as sent, when the event concerns one


BusMonitor = Callable[[BusEvent], None]


@dataclass(frozen=True, slots=True)
class TxFault:
    """What the fault injector does to one transmission attempt.

    ``error`` set: the attempt fails with that error (``bit_position`` in
    stuffed bits from SOF, ``detected_by`` the one receiver that sees it first,
    None = all receivers at once). ``silent_receivers``: the frame succeeds
    but these ports' software never sees it (empty set with ``silent_all``:
    every receiver misses it).
    """

    error: ErrorKind | None = None
    bit_position: int | None = None
    detected_by: str | None = None
    silent_receivers: frozenset[str] = frozenset()
    silent_all: bool = False
    text: str = ""


class FaultHook(Protocol):
    def on_send(self, msg: can.Message, sender: str, now_s: float) -> tuple[float, str]:
        """Extra delay (s) before the frame enters the TX queue, and a text for monitors."""
        ...

    def on_transmit(self, msg: can.Message, sender: str, now_s: float) -> TxFault | None: ...


@dataclass(frozen=True, slots=True)
class LatencyStats:
    """Queue-to-delivery latency of one CAN ID (from ``send`` to end of EOF)."""

    count: int
    min_s: float
    mean_s: float
    max_s: float


def arbitration_key(can_id: int, extended: bool, remote: bool) -> int:
    """The arbitration field as an integer, MSB first: lower wins (dominant = 0)."""
    rtr = 1 if remote else 0
    if extended:
        return ((can_id >> 18) << 21) | (1 << 20) | (1 << 19) | ((can_id & 0x3FFFF) << 1) | rtr
    return (can_id << 21) | (rtr << 20)  # IDE (bit 19) dominant


_BUS_OFF = ErrorState.BUS_OFF
_Message = can.Message
_ERROR_PASSIVE = ErrorState.ERROR_PASSIVE


class _Pending:
    """A frame in a controller's TX queue.

    The queue is a heap of ``(key, seq, pending)`` tuples rather than of these objects,
    so heap operations compare ints in C instead of calling a Python ``__lt__``.
    ``stuffed`` is the frame's stuffed length SOF..CRC sequence; every other length
    follows from it (``+ TAIL_BITS``, ``+ INTERMISSION_BITS``; :func:`frame_bits` has them all).
    """

    __slots__ = ("key", "seq", "send_ns", "msg", "stuffed", "attempts")

    def __init__(self, key: int, seq: int, send_ns: int, msg: can.Message, stuffed: int) -> None:
        self.key = key
        self.seq = seq
        self.send_ns = send_ns
        self.msg = msg
        self.stuffed = stuffed
        self.attempts = 0

    @property
    def entry(self) -> tuple[int, int, _Pending]:
        return (self.key, self.seq, self)


class SimCanPort:
    """One CAN controller on a :class:`SimCanNetwork`; a ``FrameTransport``."""

    def __init__(
        self, network: SimCanNetwork, name: str, index: int, *, listen_only: bool, tx_queue_limit: int | None
    ) -> None:
        self.network = network
        self.name = name
        self.index = index
        self.listen_only = listen_only
        self.tx_queue_limit = tx_queue_limit
        self.counters = ErrorCounters()
        self.killed = False
        self.frozen = False
        self.tx_overflows = 0
        self.frames_sent = 0
        self.frames_received = 0
        self._queue: list[tuple[int, int, _Pending]] = []  # heap, see _Pending
        #: (callback, acceptance filter or None): see :meth:`add_filtered_receiver`.
        self._receivers: list[tuple[FrameCallback, Callable[[int], bool] | None]] = []
        self._tx_listeners: list[FrameCallback] = []
        self._state_listeners: list[Callable[[ErrorState], None]] = []
        self._earliest_sof_ns = 0  # suspend transmission of an error-passive transmitter
        self._boff_from_ns = 0

    # --- FrameTransport ----------------------------------------------------------------------
    def send(self, msg: can.Message) -> None:
        self.network._send(self, msg)

    def add_receiver(self, callback: FrameCallback) -> None:
        self._receivers.append((callback, None))

    def add_filtered_receiver(self, callback: FrameCallback, accepts: Callable[[int], bool]) -> None:
        """A receiver behind an acceptance filter: handed only frames whose 11/29-bit ID it accepts.

        The filter of a CAN controller: the frame is still received (and acknowledged, and
        counted in ``frames_received``) by the port, but the software never sees it.
        """
        self._receivers.append((callback, accepts))

    # --- controller view ---------------------------------------------------------------------
    def add_tx_listener(self, callback: FrameCallback) -> None:
        """Called with the frame as sent when its transmission succeeded (end of EOF)."""
        self._tx_listeners.append(callback)

    def add_state_listener(self, callback: Callable[[ErrorState], None]) -> None:
        """Called with the new error state whenever it changes: the controller's status
        interrupt (an SJA1000's error-warning / bus-off interrupt; SocketCAN's CAN_ERR_BUSOFF
        error frame), by which the node's software learns it went bus-off (ISO 11898-1 12.1.4)."""
        self._state_listeners.append(callback)

    @property
    def state(self) -> ErrorState:
        return self.counters.state

    @property
    def tec(self) -> int:
        return self.counters.tec

    @property
    def rec(self) -> int:
        return self.counters.rec

    @property
    def pending(self) -> int:
        return len(self._queue)

    @property
    def receiving(self) -> bool:
        return not self.killed and self.counters.state is not ErrorState.BUS_OFF

    def kill(self, reason: str = "node killed") -> None:
        """The node disappears: it stops sending and receiving; its pending frames are lost."""
        self.network._kill(self, reason)

    def revive(self) -> None:
        """Power the node back on: error-active, counters 0, empty queue."""
        self.network._revive(self)

    def freeze(self, reason: str = "node frozen") -> None:
        """Stop transmitting, keep the TX queue (and keep receiving/acknowledging)."""
        self.network._freeze(self, reason)

    def thaw(self) -> None:
        self.network._thaw(self)

    def __repr__(self) -> str:
        return f"SimCanPort({self.name!r}, {self.counters.state.value}, TEC={self.tec}, REC={self.rec})"


class SimCanNetwork:
    """A CAN bus on a :class:`fieldbus.clock.Clock` (normally a ``SimClock``)."""

    def __init__(
        self,
        clock: Clock,
        bitrate: int = 1_000_000,
        *,
        faults: FaultHook | None = None,
        require_ack: bool = True,
        history: int = 65536,
    ) -> None:
        if bitrate <= 0:
            raise ValueError(f"bitrate must be positive, got {bitrate}")
        self.clock = clock
        # On simulated time the next arbitration may run ahead, when nothing can come first
        # (see _deliver).
        self._sim_clock = clock if isinstance(clock, SimClock) else None
        self.bitrate = bitrate
        self.bit_ns: float = NS_PER_S / bitrate
        if self.bit_ns.is_integer():
            self.bit_ns = int(self.bit_ns)
        self.faults = faults
        self.require_ack = require_ack
        self.ports: list[SimCanPort] = []
        self._by_name: dict[str, SimCanPort] = {}
        self._monitors: list[BusMonitor] = []
        self._seq = 0
        self._in_frame = False
        self._busy_until_ns = 0
        self._arb_timer: Timer | None = None
        self._recovery_timer: Timer | None = None
        self._recessive_since_ns = 0
        # statistics
        self.frames = 0  # frames delivered
        self.error_frames = 0
        self.bits = 0  # bits on the bus (frames incl. intermission, error frames, intermission)
        self.busy_ns = 0
        self._history: deque[tuple[int, int]] = deque(maxlen=history)
        self._latency: dict[tuple[int, bool], list[int]] = {}
        # Fixed durations, in ns, that every frame needs (bit_ns does not change).
        self._intermission_ns = self._ns(INTERMISSION_BITS)
        self._suspend_ns = self._ns(SUSPEND_TRANSMISSION_BITS)

    # --- wiring ------------------------------------------------------------------------------
    def attach(self, name: str, *, listen_only: bool = False, tx_queue_limit: int | None = None) -> SimCanPort:
        if name in self._by_name:
            raise ValueError(f"a port named {name!r} is already attached to this CAN network")
        port = SimCanPort(self, name, len(self.ports), listen_only=listen_only, tx_queue_limit=tx_queue_limit)
        self.ports.append(port)
        self._by_name[name] = port
        return port

    def port(self, name: str) -> SimCanPort:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no port named {name!r} on this CAN network") from None

    def add_monitor(self, callback: BusMonitor) -> None:
        self._monitors.append(callback)

    def _ns(self, bits: int) -> int:
        return round(bits * self.bit_ns)

    def _emit(self, event: BusEvent) -> None:
        for cb in self._monitors:
            cb(event)

    def _fault_event(self, port: SimCanPort, text: str, original: can.Message | None = None) -> None:
        if self._monitors:
            self._emit(BusEvent(BusEventKind.FAULT, self.clock.now(), port.name, None, text, original))

    # --- statistics --------------------------------------------------------------------------
    def bus_load(self, start_s: float | None = None, end_s: float | None = None) -> float:
        """Fraction of [start_s, end_s] the bus was busy (frames, error frames, intermission).

        Without bounds: since time 0. With bounds: from the recent history
        (the last ``history`` frames).
        """
        now_ns = self.clock.now_ns()
        if start_s is None and end_s is None:
            # the intermission of the last frame may still lie ahead of now
            busy = self.busy_ns - max(0, self._busy_until_ns - now_ns)
            return busy / now_ns if now_ns > 0 else 0.0
        a = 0 if start_s is None else round(start_s * NS_PER_S)
        b = now_ns if end_s is None else round(end_s * NS_PER_S)
        if b <= a:
            raise ValueError(f"empty bus-load window [{start_s}, {end_s}]")
        busy = 0
        for s, e in self._history:
            lo, hi = max(s, a), min(e, b)
            if hi > lo:
                busy += hi - lo
        return busy / (b - a)

    def stats(self) -> dict[str, float | int]:
        """Counters since time 0, for reports."""
        return {
            "frames": self.frames,
            "error_frames": self.error_frames,
            "bits": self.bits,
            "bus_load": self.bus_load(),
            "time_s": self.clock.now(),
        }

    def latency(self, can_id: int, *, extended: bool = False) -> LatencyStats:
        try:
            n, total, lo, hi = self._latency[(can_id, extended)]
        except KeyError:
            raise KeyError(f"no frame with CAN ID 0x{can_id:X} has been delivered") from None
        return LatencyStats(n, lo / NS_PER_S, total / n / NS_PER_S, hi / NS_PER_S)

    def latency_table(self) -> dict[int, LatencyStats]:
        return {cid: self.latency(cid, extended=ext) for cid, ext in sorted(self._latency)}

    # --- TX path -----------------------------------------------------------------------------
    def _send(self, port: SimCanPort, msg: can.Message) -> None:
        if port.killed:
            self._fault_event(port, "killed node: frame not sent", msg)
            return
        now_ns = self.clock.now_ns()
        if self.faults is not None:
            delay_s, text = self.faults.on_send(msg, port.name, now_ns / NS_PER_S)
            if delay_s > 0.0:
                self._fault_event(port, text or f"delayed {delay_s * 1e6:.1f} us", msg)
                self.clock.call_at_ns(now_ns + round(delay_s * NS_PER_S), self._enqueue, port, msg, now_ns)
                return
        self._enqueue(port, msg, now_ns)

    def _enqueue(self, port: SimCanPort, msg: can.Message, send_ns: int) -> None:
        if port.killed:
            self._fault_event(port, "killed node: frame not sent", msg)
            return
        if port.tx_queue_limit is not None and len(port._queue) >= port.tx_queue_limit:
            port.tx_overflows += 1
            self._fault_event(port, f"TX queue full ({port.tx_queue_limit}): frame rejected", msg)
            return
        remote = msg.is_remote_frame
        can_id = msg.arbitration_id
        extended = msg.is_extended_id
        stuffed = stuffed_bits(can_id, b"" if remote else bytes(msg.data), extended, remote, msg.dlc)
        self._seq += 1
        seq = self._seq
        # arbitration_key() of a base frame, inline (the usual case)
        key = arbitration_key(can_id, True, remote) if extended else (can_id << 21) | (remote << 20)
        heapq.heappush(port._queue, (key, seq, _Pending(key, seq, send_ns, msg, stuffed)))
        if not self._in_frame and self._arb_timer is None:
            self._request_arbitration()

    def _request_arbitration(self) -> None:
        if self._in_frame or self._arb_timer is not None:
            return
        now_ns = self.clock.now_ns()
        busy = self._busy_until_ns
        self._arb_timer = self.clock.call_at_ns(busy if busy > now_ns else now_ns, self._arbitrate)

    def _arbitrate(self) -> None:
        self._arb_timer = None
        if self._in_frame:
            return
        self._arbitrate_at(self.clock.now_ns(), False)

    def _arbitrate_at(self, t0: int, ahead: bool) -> None:
        """Arbitration at ``t0``; ``ahead``: called before ``t0``, in the knowledge that nothing
        happens until then (see _deliver): a case that needs the moment itself (a bus-off
        controller counting recessive bits) falls back to a timer at ``t0``."""
        clock = self.clock
        ports = self.ports
        winner: SimCanPort | None = None
        head_key = 0
        suspended_until: int | None = None
        bus_off = False  # a bus-off controller counts recessive sequences (_start_of_frame)
        live: list[SimCanPort] = []  # not killed, not bus-off: the receivers, and the winner
        for p in ports:
            if p.counters.state is _BUS_OFF:
                bus_off = bus_off or not p.killed
                continue
            if p.killed:
                continue
            live.append(p)
            q = p._queue
            if not q or p.frozen:
                continue
            if p._earliest_sof_ns > t0:
                if suspended_until is None or p._earliest_sof_ns < suspended_until:
                    suspended_until = p._earliest_sof_ns
                continue
            key = q[0][0]
            if winner is None or key < head_key:
                winner, head_key = p, key
        if ahead and bus_off:
            self._arb_timer = clock.call_at_ns(t0, self._arbitrate)
            return
        if winner is None:
            if suspended_until is not None:
                self._arb_timer = clock.call_at_ns(suspended_until, self._arbitrate)
            return
        head = heapq.heappop(winner._queue)[2]
        head.attempts += 1
        fault: TxFault | None = None
        # Bus-off controllers, recovery, or a fault hook: the slow path. Otherwise no controller
        # is bus-off now, and none can be by the end of this frame (only an error frame makes
        # one so): _deliver need not look for one.
        unusual = bus_off or self._recovery_timer is not None or self.faults is not None
        if unusual:
            if bus_off or self._recovery_timer is not None:
                self._start_of_frame(t0)
            else:
                self._in_frame = True  # all _start_of_frame has to do
            if self.faults is not None:
                fault = self.faults.on_transmit(head.msg, winner.name, t0 / NS_PER_S)
            # A bus-off controller may have recovered, a fault hook may have killed a node:
            # the receivers are looked for again.
            live = [p for p in ports if not p.killed and p.counters.state is not _BUS_OFF]
        else:
            self._in_frame = True  # all _start_of_frame has to do
        # Receivers: every other port that is not killed and not bus-off; one of them
        # that is not listen-only is enough to acknowledge.
        receivers = [p for p in live if p is not winner]
        acknowledged = False
        for p in receivers:
            if not p.listen_only:
                acknowledged = True
                break
        if (fault is None or fault.error is None) and self.require_ack and not acknowledged:
            fault = TxFault(ErrorKind.ACK, text="no acknowledgement: no other node on the bus")
        bits_without_intermission = head.stuffed + TAIL_BITS
        if fault is None or fault.error is None:
            clock.call_at_ns(
                t0 + round(bits_without_intermission * self.bit_ns), self._deliver, winner, head, receivers, t0, fault,
                unusual,
            )
            return
        kind = fault.error
        flag_bit = error_flag_start_bit(kind, head.stuffed, fault.bit_position)
        if kind is ErrorKind.EOF_LAST_BIT:
            # Receivers accept at the last-but-one EOF bit; only the transmitter sees the error.
            clock.call_at_ns(t0 + self._ns(bits_without_intermission - 1), self._receive_only, winner, head, receivers)
        elif kind is ErrorKind.ACK and winner.counters.state is ErrorState.ERROR_PASSIVE and receivers:
            # A passive transmitter's recessive error flag is invisible: receivers accept the frame.
            clock.call_at_ns(t0 + self._ns(bits_without_intermission), self._receive_only, winner, head, receivers)
        clock.call_at_ns(t0 + self._ns(flag_bit), self._on_error, winner, head, receivers, t0, fault)

    def _start_of_frame(self, t0: int) -> None:
        self._in_frame = True
        if self._recovery_timer is not None:
            self._recovery_timer.cancel()
            self._recovery_timer = None
        for p in self.ports:
            if p.counters.state is _BUS_OFF and not p.killed:
                seq_ns = self._ns(RECOVERY_SEQUENCE_BITS)
                start = max(self._recessive_since_ns, p._boff_from_ns)
                n = (t0 - start) // seq_ns if t0 > start else 0
                p.counters.recessive_sequences(n)
                if p.counters.state is not ErrorState.BUS_OFF:
                    self._state_event(p, ErrorState.BUS_OFF, t0 / NS_PER_S)
                else:
                    p._boff_from_ns = t0  # the run is broken by this SOF

    def _end_of_frame(self, t_start: int, idle_ns: int, recessive_since_ns: int) -> None:
        self._in_frame = False
        self._busy_until_ns = idle_ns
        self._recessive_since_ns = recessive_since_ns
        self.busy_ns += idle_ns - t_start
        self._history.append((t_start, idle_ns))
        for p in self.ports:
            if p.counters.state is _BUS_OFF and not p.killed:
                self._arm_recovery()
                return

    def _arm_recovery(self) -> None:
        seq_ns = self._ns(RECOVERY_SEQUENCE_BITS)
        when: int | None = None
        for p in self.ports:
            if p.counters.state is ErrorState.BUS_OFF and not p.killed:
                start = max(self._recessive_since_ns, p._boff_from_ns)
                t = start + p.counters.sequences_to_recovery * seq_ns
                when = t if when is None else min(when, t)
        if when is not None:
            if self._recovery_timer is not None:
                self._recovery_timer.cancel()
            self._recovery_timer = self.clock.call_at_ns(when, self._recovery_due)

    def _recovery_due(self) -> None:
        self._recovery_timer = None
        if self._in_frame:
            return
        now = self.clock.now_ns()
        seq_ns = self._ns(RECOVERY_SEQUENCE_BITS)
        for p in self.ports:
            if p.counters.state is ErrorState.BUS_OFF and not p.killed:
                start = max(self._recessive_since_ns, p._boff_from_ns)
                p.counters.recessive_sequences((now - start) // seq_ns)
                p._boff_from_ns = now
                if p.counters.state is not ErrorState.BUS_OFF:
                    self._state_event(p, ErrorState.BUS_OFF, now / NS_PER_S)
        self._arm_recovery()
        self._request_arbitration()

    # --- outcomes ----------------------------------------------------------------------------
    def _hand_to_receivers(
        self, sender: SimCanPort, pend: _Pending, receivers: list[SimCanPort], fault: TxFault | None, now_ns: int
    ) -> None:
        t_s = now_ns / NS_PER_S
        msg = pend.msg
        can_id = msg.arbitration_id
        # The receivers' copy. Positional arguments (timestamp, arbitration_id, is_extended_id,
        # is_remote_frame, is_error_frame, channel, dlc, data, is_fd, is_rx): half the cost of
        # keywords, and one copy is made per frame on the bus.
        rx = _Message(t_s, can_id, msg.is_extended_id, msg.is_remote_frame, False,
                      sender.name, msg.dlc, msg.data, False, True)
        self.frames += 1
        lat = now_ns - pend.send_ns
        latency_key = (can_id, msg.is_extended_id)
        entry = self._latency.get(latency_key)
        if entry is None:
            self._latency[latency_key] = [1, lat, lat, lat]
        else:
            entry[0] += 1
            entry[1] += lat
            if lat < entry[2]:
                entry[2] = lat
            if lat > entry[3]:
                entry[3] = lat
        monitors = self._monitors
        if monitors:
            self._emit(BusEvent(BusEventKind.FRAME, t_s, sender.name, rx, "", msg))
        silent: frozenset[str] = frozenset()
        silent_all = False
        if fault is not None and (fault.silent_all or fault.silent_receivers):
            silent, silent_all = fault.silent_receivers, fault.silent_all
            missed = [p.name for p in receivers if silent_all or p.name in silent]
            if monitors:
                self._emit(
                    BusEvent(
                        BusEventKind.FAULT, t_s, sender.name, rx,
                        fault.text or f"silent drop: not seen by {', '.join(missed) or 'nobody'}", msg,
                    )
                )
        for p in receivers:
            c = p.counters
            if c.rec:
                old = c.state
                c.receive_success()
                if c.state is not old:
                    self._state_event(p, old, t_s)
        for p in receivers:
            # `receiving`, inline: a callback earlier in this loop may have killed a port.
            if p.killed or p.counters.state is _BUS_OFF or silent_all or (silent and p.name in silent):
                continue
            p.frames_received += 1
            for cb, accepts in p._receivers:
                if accepts is None or accepts(can_id):
                    cb(rx)

    def _deliver(
        self, sender: SimCanPort, pend: _Pending, receivers: list[SimCanPort], t0: int, fault: TxFault | None,
        bus_off_possible: bool = True,
    ) -> None:
        now_ns = self.clock.now_ns()
        stuffed = pend.stuffed
        self.bits += stuffed + TAIL_BITS + INTERMISSION_BITS
        c = sender.counters
        old = c.state
        passive = old is _ERROR_PASSIVE
        if c.tec:
            c.transmit_success()
            if c.state is not old:
                self._state_event(sender, old, now_ns / NS_PER_S)
        sender.frames_sent += 1
        idle_ns = now_ns + self._intermission_ns
        if passive:
            sender._earliest_sof_ns = idle_ns + self._suspend_ns
        # _end_of_frame, inline
        self._in_frame = False
        self._busy_until_ns = idle_ns
        self._recessive_since_ns = t0 + round((stuffed + 2) * self.bit_ns)
        self.busy_ns += idle_ns - t0
        self._history.append((t0, idle_ns))
        if bus_off_possible:
            for p in self.ports:
                if p.counters.state is _BUS_OFF and not p.killed:
                    self._arm_recovery()
                    break
        self._hand_to_receivers(sender, pend, receivers, fault, now_ns)
        for cb in sender._tx_listeners:
            cb(pend.msg)
        if self._arb_timer is None:
            for p in self.ports:
                if p._queue:
                    # The next arbitration is at the end of the intermission. When nothing can
                    # happen before it (no timer due, no caller between two advances, no fault
                    # injector to ask), it is run now for that instant: a frame queued in the
                    # meantime could only come from a timer, and there is none. Saves a timer
                    # for each frame sent back to back.
                    sim = self._sim_clock
                    if (sim is not None and self.faults is None and self._recovery_timer is None
                            and not self._in_frame and sim.quiet_through_ns(idle_ns)):
                        self._arbitrate_at(idle_ns, True)
                    else:
                        self._request_arbitration()
                    break

    def _receive_only(self, sender: SimCanPort, pend: _Pending, receivers: list[SimCanPort]) -> None:
        self._hand_to_receivers(sender, pend, receivers, None, self.clock.now_ns())

    def _on_error(
        self, sender: SimCanPort, pend: _Pending, receivers: list[SimCanPort], t0: int, fault: TxFault
    ) -> None:
        now_ns = self.clock.now_ns()
        t_s = now_ns / NS_PER_S
        kind = fault.error
        assert kind is not None
        before = {p.name: p.counters.state for p in receivers}
        tx_old = sender.counters.state
        tx_passive = tx_old is ErrorState.ERROR_PASSIVE
        sender.counters.transmit_error(kind)
        if kind is ErrorKind.ACK:
            if not tx_passive:
                for p in receivers:  # the active flag in the ACK delimiter is a form error to them
                    p.counters.receive_error()
        elif kind is not ErrorKind.EOF_LAST_BIT:
            for p in receivers:
                p.counters.receive_error(first_to_detect=(p.name == fault.detected_by))
        error_bits = ERROR_FRAME_BITS + INTERMISSION_BITS
        flag_bits = round((now_ns - t0) / self.bit_ns)
        self.error_frames += 1
        self.bits += flag_bits + error_bits
        idle_ns = now_ns + self._ns(error_bits)
        if tx_passive or sender.counters.state is ErrorState.ERROR_PASSIVE:
            sender._earliest_sof_ns = idle_ns + self._ns(SUSPEND_TRANSMISSION_BITS)
        if self._monitors:
            self._emit(
                BusEvent(
                    BusEventKind.ERROR_FRAME, t_s, sender.name,
                    self._error_message(sender, kind, t_s),
                    fault.text or f"{kind.value} error on attempt {pend.attempts}", pend.msg,
                )
            )
        if sender.counters.state is not tx_old:
            if sender.counters.state is ErrorState.BUS_OFF:
                sender._boff_from_ns = now_ns + self._ns(ERROR_FLAG_BITS)
            self._state_event(sender, tx_old, t_s)
        for p in receivers:
            if p.counters.state is not before[p.name]:
                if p.counters.state is ErrorState.BUS_OFF:
                    p._boff_from_ns = now_ns + self._ns(ERROR_FLAG_BITS)
                self._state_event(p, before[p.name], t_s)
        if not sender.killed:
            heapq.heappush(sender._queue, pend.entry)  # automatic retransmission
        self._end_of_frame(t0, idle_ns, now_ns + self._ns(ERROR_FLAG_BITS))
        self._request_arbitration()

    def _error_message(self, sender: SimCanPort, kind: ErrorKind, t_s: float) -> can.Message:
        c = sender.counters
        ident = CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_CNT
        crtl = 0
        if kind is ErrorKind.ACK:
            ident |= CAN_ERR_ACK
        if c.state is ErrorState.BUS_OFF:
            ident |= CAN_ERR_BUSOFF
        elif c.state is ErrorState.ERROR_PASSIVE:
            ident |= CAN_ERR_CRTL
            crtl |= CAN_ERR_CRTL_TX_PASSIVE if c.tec > 127 else CAN_ERR_CRTL_RX_PASSIVE
        elif c.warning:
            ident |= CAN_ERR_CRTL
            crtl |= CAN_ERR_CRTL_TX_WARNING if c.tec >= 96 else CAN_ERR_CRTL_RX_WARNING
        data = bytes(
            [0, crtl, _PROT_TYPE[kind] | CAN_ERR_PROT_TX, _PROT_LOC.get(kind, 0), 0, 0, min(c.tec, 255), min(c.rec, 255)]
        )
        return can.Message(
            timestamp=t_s, arbitration_id=ident, is_extended_id=False, is_error_frame=True,
            dlc=8, data=data, channel=sender.name,
        )

    def _state_event(self, port: SimCanPort, old: ErrorState, t_s: float) -> None:
        new = port.counters.state
        if new is ErrorState.ERROR_ACTIVE and old is ErrorState.BUS_OFF:
            self._request_arbitration()
        if self._monitors:
            text = f"{old.value} -> {new.value} (TEC={port.tec}, REC={port.rec})"
            self._emit(BusEvent(BusEventKind.STATE, t_s, port.name, None, text))
        for cb in port._state_listeners:
            cb(new)

    # --- node faults -------------------------------------------------------------------------
    def _kill(self, port: SimCanPort, reason: str) -> None:
        if port.killed:
            return
        port.killed = True
        lost, port._queue = port._queue, []
        self._fault_event(port, f"{reason}: {len(lost)} pending frame(s) lost")
        for _, _, pend in sorted(lost):
            self._fault_event(port, f"{reason}: pending frame lost", pend.msg)

    def _revive(self, port: SimCanPort) -> None:
        if not port.killed:
            return
        port.killed = False
        port.frozen = False
        port.counters.reset()
        self._fault_event(port, "node revived")

    def _freeze(self, port: SimCanPort, reason: str) -> None:
        if not port.frozen:
            port.frozen = True
            self._fault_event(port, f"{reason}: transmission halted, {len(port._queue)} frame(s) kept")

    def _thaw(self, port: SimCanPort) -> None:
        if port.frozen:
            port.frozen = False
            self._fault_event(port, "node thawed: transmission resumes")
            self._request_arbitration()


class SimCanBus(can.BusABC):
    """A :class:`SimCanPort` seen as a python-can bus, for code that wants ``BusABC``.

    ``recv`` never blocks (there is nothing to wait for in simulated time): it
    returns the oldest buffered frame or None. Frames are buffered from the
    moment the adapter is made, up to ``rx_buffer`` (oldest dropped).
    """

    def __init__(self, port: SimCanPort, *, rx_buffer: int = 4096, **kwargs: Any) -> None:
        self.port = port
        self._rx: deque[can.Message] = deque(maxlen=rx_buffer)
        port.add_receiver(self._rx.append)
        super().__init__(channel=port.name, **kwargs)
        self.channel_info = f"servonet simulated CAN port {port.name!r}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.port.send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self._rx.popleft() if self._rx else None), False
