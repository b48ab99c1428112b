"""Heartbeat: the error-control protocol (CiA 301, 7.2.8.3.2.2; objects 0x1016, 0x1017).

The producer sends its NMT state on 0x700 + node ID every 0x1017 ms. The
consumer watches the nodes listed in 0x1016; it starts watching a node when
its first heartbeat arrives, and reports one timeout per loss.

Both read their configuration from the object dictionary. A write to 0x1017
restarts the producer's period at the next ``process`` call, which a host makes
at once because ``next_deadline_ns`` then says
:data:`~fieldbus.cia301.service.AT_ONCE_NS`. A write to 0x1016 is taken up by the
consumer on its next call.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import can

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.cobid import NODE_ID_MAX, NODE_ID_MIN, FunctionCode, check_node_id
from fieldbus.cia301.nmt import CommObject, NmtState, service_allowed
from fieldbus.cia301.od import (
    AccessType,
    DataType,
    ObjectDictionary,
    ObjectEntry,
    ObjectType,
    Variable,
)
from fieldbus.cia301.service import AT_ONCE_NS, Event, Service, frame

PRODUCER_HEARTBEAT_TIME = 0x1017
CONSUMER_HEARTBEAT_TIME = 0x1016

_NS_PER_MS = 1_000_000


def consumer_entry(node_id: int, time_ms: int) -> int:
    """A 0x1016 sub-entry: node ID in bits 16..23, heartbeat time in ms in bits 0..15."""
    if not 0 <= time_ms <= 0xFFFF:
        raise ValueError(f"consumer heartbeat time {time_ms} ms for node {node_id} exceeds 65535 ms")
    return (check_node_id(node_id) << 16) | time_ms


def split_consumer_entry(value: int) -> tuple[int, int]:
    """(node ID, time in ms) of a 0x1016 sub-entry."""
    return (value >> 16) & 0xFF, value & 0xFFFF


def _entry_active(node_id: int, time_ms: int) -> bool:
    return NODE_ID_MIN <= node_id <= NODE_ID_MAX and time_ms > 0


def add_heartbeat_objects(od: ObjectDictionary, consumer_entries: int = 4) -> None:
    """Add 0x1017 Producer heartbeat time and 0x1016 Consumer heartbeat time to ``od``."""
    if not 1 <= consumer_entries <= 127:
        raise ValueError(f"0x1016 consumer_entries={consumer_entries} must be 1..127")
    od.add_variable(
        PRODUCER_HEARTBEAT_TIME, "Producer heartbeat time", DataType.UNSIGNED16,
        access=AccessType.RW, default=0, unit="ms",
        description="Period of this node's heartbeat; 0 disables it (CiA 301, 7.5.2.32).",
    )
    od.add_record(CONSUMER_HEARTBEAT_TIME, "Consumer heartbeat time", ObjectType.ARRAY)
    od.add_sub(CONSUMER_HEARTBEAT_TIME, 0, "Highest sub-index supported", DataType.UNSIGNED8,
               access=AccessType.RO, default=consumer_entries)
    entry = od[CONSUMER_HEARTBEAT_TIME]
    for sub in range(1, consumer_entries + 1):
        var = od.add_sub(
            CONSUMER_HEARTBEAT_TIME, sub, f"Consumer heartbeat time {sub}", DataType.UNSIGNED32,
            access=AccessType.RW, default=0,
            description="Bits 16..23 node ID, bits 0..15 heartbeat time in ms (CiA 301, 7.5.2.31).",
        )

        def no_duplicate_node(var: Variable, value: int, entry: ObjectEntry = entry) -> None:
            # CiA 301 7.5.2.31: one node may be watched by one entry only.
            node_id, time_ms = split_consumer_entry(int(value))
            if not (node_id and time_ms):
                return
            for other in entry:
                if other.subindex == 0 or other is var:
                    continue
                o_node, o_time = split_consumer_entry(int(other.get()))
                if o_node == node_id and o_time:
                    raise SdoAbortError(
                        SdoAbortCode.GENERAL_PARAMETER_INCOMPATIBILITY,
                        f"node {node_id} is already watched by 0x1016:{other.subindex:02X}",
                    )

        var.write_hooks.append(no_duplicate_node)


def _heartbeat_node(msg: can.Message) -> int | None:
    """The producer's node ID if ``msg`` is a well-formed heartbeat/boot-up frame."""
    cob = msg.arbitration_id
    if msg.is_extended_id or msg.is_remote_frame or cob & 0x780 != FunctionCode.NMT_ERROR_CONTROL:
        return None
    node_id = cob & 0x7F
    if not NODE_ID_MIN <= node_id <= NODE_ID_MAX or len(msg.data) != 1:
        return None
    return node_id


class HeartbeatProducer(Service):
    """Sends ``[state]`` on 0x700 + node ID every 0x1017 ms.

    Heartbeats are due at ``start + k * period`` (integer ns, so they do not
    drift). The first ``process`` call starts the period, as does
    :meth:`start` (call it after the boot-up) and any change of 0x1017. No
    heartbeat is sent while the state source says INITIALISING (the boot-up
    message stands for it, CiA 301 7.3.2.2).
    """

    def __init__(self, od: ObjectDictionary, node_id: int,
                 state_source: Callable[[], NmtState]) -> None:
        super().__init__()
        self.od = od
        self.node_id = check_node_id(node_id)
        self.state_source = state_source
        self._var = od.find(PRODUCER_HEARTBEAT_TIME)
        self._var.change_hooks.append(self._on_period_written)
        self._restart = True
        self._period_ms = 0  # the value the schedule was built from
        self._next_ns: int | None = None
        self.has_deadline = True  # (Service.has_deadline) a restart pending, or a heartbeat due

    @property
    def period_s(self) -> float:
        return int(self._var.get()) / 1000.0

    def _on_period_written(self, var: Variable) -> None:
        self._restart = True
        self.has_deadline = True

    def start(self, now_ns: int) -> None:
        """Start the period at ``now_ns`` (after boot-up, or after the OD was reset)."""
        self._period_ms = int(self._var.get())
        self._restart = False
        self._next_ns = now_ns + self._period_ms * _NS_PER_MS if self._period_ms else None
        self.has_deadline = self._next_ns is not None

    def process(self, now_ns: int) -> list[can.Message]:
        # An OD reset restores 0x1017 without running hooks, so compare as well.
        if self._restart or int(self._var.get()) != self._period_ms:
            self.start(now_ns)
            return []
        if self._next_ns is None:
            return []
        if now_ns < self._next_ns:
            return []
        period_ns = self._period_ms * _NS_PER_MS
        # one heartbeat however late we are; the schedule stays on its grid
        missed = (now_ns - self._next_ns) // period_ns
        self._next_ns += (missed + 1) * period_ns
        state = NmtState(self.state_source())
        if not service_allowed(state, CommObject.ERROR_CONTROL):
            return []
        return [frame(FunctionCode.NMT_ERROR_CONTROL + self.node_id, bytes((int(state) & 0x7F,)))]

    def next_deadline_ns(self) -> int | None:
        if self._restart:
            return AT_ONCE_NS  # the period (re)starts at the next call
        return self._next_ns


@dataclass(frozen=True)
class HeartbeatTimeout(Event):
    """No heartbeat from ``node_id`` within its consumer time (EMCY 0x8130 on the device)."""

    node_id: int


@dataclass(frozen=True)
class HeartbeatResumed(Event):
    node_id: int


@dataclass(frozen=True)
class HeartbeatBootup(Event):
    """A watched node sent its boot-up message: it was reset (a heartbeat event, CiA 301)."""

    node_id: int


@dataclass(frozen=True)
class HeartbeatStateChanged(Event):
    """The NMT state a watched node reports in its heartbeat changed."""

    node_id: int
    state: NmtState


class _Monitor:
    __slots__ = ("time_ms", "deadline_ns", "timed_out", "state")

    def __init__(self, time_ms: int) -> None:
        self.time_ms = time_ms
        self.deadline_ns: int | None = None  # None: waiting for the first heartbeat
        self.timed_out = False
        self.state: NmtState | None = None


class HeartbeatConsumer(Service):
    """Watches the producers configured in 0x1016.

    Monitoring of a node starts with its first heartbeat (CiA 301, 7.2.8.3.2.2).
    A boot-up message counts as a heartbeat (it restarts the node's time) and is
    reported as :class:`HeartbeatBootup`. A timeout is reported once; the next
    heartbeat gives :class:`HeartbeatResumed`. The deadline is reached at
    exactly last heartbeat + consumer time.
    """

    def __init__(self, od: ObjectDictionary) -> None:
        super().__init__()
        self.od = od
        self._entry = od[CONSUMER_HEARTBEAT_TIME]
        self._config: tuple[int, ...] = ()
        self._monitors: dict[int, _Monitor] = {}
        # 0x1016 is followed by change hooks (SDO writes and OD resets both run them), so the
        # hot path (every frame, every deadline query) does not re-read the array.
        self._dirty = True
        # (Service.has_deadline) 0x1016 to be read again, or a node watched
        self.has_deadline = True
        # The earliest deadline, kept until a monitor's deadline or state changes (here only:
        # a heartbeat, a timeout, 0x1016): asked after every frame, it changes a few times a second.
        self._earliest_ns: int | None = None
        self._earliest_valid = False
        for var in self._entry:
            var.change_hooks.append(self._mark_dirty)
        self._sync_config()

    def _mark_dirty(self, var: Variable) -> None:
        self._dirty = True
        self.has_deadline = True

    def _sync_config(self) -> None:
        """Follow 0x1016, keeping running monitors of nodes that stay configured."""
        if not self._dirty:
            return
        self._dirty = False
        self._earliest_valid = False
        raw = tuple(int(v.get()) for v in self._entry if v.subindex)
        if raw == self._config:
            self.has_deadline = bool(self._monitors)
            return
        self._config = raw
        wanted: dict[int, int] = {}
        for value in raw:
            node_id, time_ms = split_consumer_entry(value)
            if _entry_active(node_id, time_ms):
                wanted.setdefault(node_id, time_ms)
        monitors: dict[int, _Monitor] = {}
        for node_id, time_ms in wanted.items():
            mon = self._monitors.get(node_id)
            if mon is None:
                mon = _Monitor(time_ms)
            elif mon.time_ms != time_ms:
                if mon.deadline_ns is not None:
                    mon.deadline_ns += (time_ms - mon.time_ms) * _NS_PER_MS
                mon.time_ms = time_ms
            monitors[node_id] = mon
        self._monitors = monitors
        self.has_deadline = bool(monitors)

    def monitored(self) -> list[int]:
        """Node IDs configured for monitoring."""
        self._sync_config()
        return sorted(self._monitors)

    def state_of(self, node_id: int) -> NmtState | None:
        mon = self._monitors.get(node_id)
        return None if mon is None else mon.state

    def is_timed_out(self, node_id: int) -> bool:
        mon = self._monitors.get(node_id)
        return mon is not None and mon.timed_out

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        node_id = _heartbeat_node(msg)
        if node_id is None:
            return []
        self._sync_config()
        mon = self._monitors.get(node_id)
        if mon is None:
            return []
        try:
            state = NmtState(msg.data[0] & 0x7F)
        except ValueError:
            return []  # not a state CiA 301 defines: not a heartbeat
        mon.deadline_ns = now_ns + mon.time_ms * _NS_PER_MS
        self._earliest_valid = False
        if mon.timed_out:
            mon.timed_out = False
            self.events.append(HeartbeatResumed(node_id))
        if state is NmtState.INITIALISING:
            self.events.append(HeartbeatBootup(node_id))
            state = NmtState.PRE_OPERATIONAL
        if mon.state is not state:
            mon.state = state
            self.events.append(HeartbeatStateChanged(node_id, state))
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        if self._dirty:
            self._sync_config()
        if not self._monitors:
            return []
        for node_id, mon in self._monitors.items():
            if mon.deadline_ns is not None and not mon.timed_out and now_ns >= mon.deadline_ns:
                mon.timed_out = True
                self._earliest_valid = False
                self.events.append(HeartbeatTimeout(node_id))
        return []

    def next_deadline_ns(self) -> int | None:
        if self._dirty:
            self._sync_config()
        if self._earliest_valid:
            return self._earliest_ns
        if not self._monitors:
            return None
        deadlines = [m.deadline_ns for m in self._monitors.values()
                     if m.deadline_ns is not None and not m.timed_out]
        self._earliest_ns = min(deadlines) if deadlines else None
        self._earliest_valid = True
        return self._earliest_ns
