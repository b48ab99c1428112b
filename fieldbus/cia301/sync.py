"""The SYNC object (CiA 301, 7.2.5; objects 0x1005, 0x1006, 0x1019).

0x1005 COB-ID SYNC: bits 0..10 (or 0..28 with bit 29) the identifier, bit 30
set when this device is the SYNC producer. 0x1006 is the communication cycle
period in microseconds (0 = not used). 0x1019 is the synchronous counter
overflow value: 0 means the SYNC carries no data; 2..240 means it carries a
counter byte that runs 1..overflow.

Producer and consumer read these from the OD; a write takes effect at the
next call (for the producer, the cycle restarts at the next call after the write, since a
``next_deadline_ns`` of :data:`~fieldbus.cia301.service.AT_ONCE_NS` makes a host call
``process`` at once).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import can

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.cobid import COB_ID_EXTENDED, COB_ID_NO_RTR, COB_ID_SYNC
from fieldbus.cia301.nmt import CommObject, NmtState, service_allowed
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, Variable
from fieldbus.cia301.service import AT_ONCE_NS, Event, Service

COB_ID_SYNC_MESSAGE = 0x1005
COMMUNICATION_CYCLE_PERIOD = 0x1006
SYNC_COUNTER_OVERFLOW = 0x1019

#: 0x1005 bit 30: this device generates the SYNC.
SYNC_PRODUCER_BIT = COB_ID_NO_RTR
SYNC_COUNTER_MIN = 2
SYNC_COUNTER_MAX = 240
_NS_PER_US = 1_000
_OPERATIONAL = NmtState.OPERATIONAL
_PRE_OPERATIONAL = NmtState.PRE_OPERATIONAL


def _id_of(cob_value: int) -> tuple[int, bool]:
    """(CAN identifier, is extended) of a 0x1005 value."""
    if cob_value & COB_ID_EXTENDED:
        return cob_value & 0x1FFFFFFF, True
    return cob_value & 0x7FF, False


def _check_cob_id(var: Variable, value: int) -> None:
    # CiA 301 7.5.2.5: the identifier may not change while this device produces SYNC.
    old, new = int(var.get()), int(value)
    if old & SYNC_PRODUCER_BIT and new & SYNC_PRODUCER_BIT and _id_of(old) != _id_of(new):
        raise SdoAbortError(SdoAbortCode.INVALID_VALUE,
                            "0x1005 identifier cannot change while this node produces SYNC")


def add_sync_objects(od: ObjectDictionary) -> None:
    """Add 0x1005 COB-ID SYNC, 0x1006 Communication cycle period and 0x1019 Synchronous counter overflow value."""
    cob = od.add_variable(
        COB_ID_SYNC_MESSAGE, "COB-ID SYNC message", DataType.UNSIGNED32,
        access=AccessType.RW, default=COB_ID_SYNC,
        description="Bit 30: this device generates SYNC; bits 0..10: CAN-ID (CiA 301, 7.5.2.5).",
    )
    cob.write_hooks.append(_check_cob_id)
    od.add_variable(
        COMMUNICATION_CYCLE_PERIOD, "Communication cycle period", DataType.UNSIGNED32,
        access=AccessType.RW, default=0, unit="us",
        description="SYNC interval in microseconds; 0 = not used (CiA 301, 7.5.2.6).",
    )
    overflow = od.add_variable(
        SYNC_COUNTER_OVERFLOW, "Synchronous counter overflow value", DataType.UNSIGNED8,
        access=AccessType.RW, default=0,
        description="0: SYNC without counter; 2..240: counter runs 1..value (CiA 301, 7.5.2.21).",
    )

    def check_overflow(var: Variable, value: int) -> None:
        value = int(value)
        if value == 1 or value > SYNC_COUNTER_MAX:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE,
                                f"0x1019 must be 0 or {SYNC_COUNTER_MIN}..{SYNC_COUNTER_MAX}, got {value}")
        if int(od.get(COMMUNICATION_CYCLE_PERIOD)) != 0:
            raise SdoAbortError(SdoAbortCode.CANNOT_TRANSFER_DEVICE_STATE,
                                "0x1019 can only be changed while 0x1006 is 0")

    overflow.write_hooks.append(check_overflow)


class _SyncObjects:
    """0x1005, 0x1006 and 0x1019 of one dictionary, each looked up once, on first use.

    Producer and consumer read them at every SYNC; holding the ``Variable`` saves the
    dictionary lookups while every read still goes through ``Variable.get`` (so a write
    by any path, hook or not, is seen). A missing 0x1005/0x1006 raises the SDO abort
    ``od.get`` would. 0x1019 is optional in CiA 301 (without it the SYNC has no
    counter): a missing one reads as 0 and is looked for again next time.
    """

    __slots__ = ("od", "_cob", "_period", "_overflow")

    def __init__(self, od: ObjectDictionary) -> None:
        self.od = od
        self._cob: Variable | None = None
        self._period: Variable | None = None
        self._overflow: Variable | None = None

    def cob_id(self) -> int:
        var = self._cob
        if var is None:
            var = self._cob = self.od.find(COB_ID_SYNC_MESSAGE)
        return int(var.get())

    def period_us(self) -> int:
        var = self._period
        if var is None:
            var = self._period = self.od.find(COMMUNICATION_CYCLE_PERIOD)
        return int(var.get())

    def overflow(self) -> int:
        var = self._overflow
        if var is None:
            if SYNC_COUNTER_OVERFLOW not in self.od:
                return 0
            var = self._overflow = self.od.find(SYNC_COUNTER_OVERFLOW)
        return int(var.get())


@dataclass(frozen=True)
class SyncSent(Event):
    """This device sent a SYNC (its own PDOs act on it as on a received one)."""

    counter: int | None
    now_ns: int


@dataclass(frozen=True)
class SyncReceived(Event):
    counter: int | None
    now_ns: int


@dataclass(frozen=True)
class SyncLengthError(Event):
    """A SYNC whose length does not match 0x1019 (the device raises EMCY 0x8240)."""

    expected_length: int
    length: int
    now_ns: int


@dataclass(frozen=True)
class SyncLost(Event):
    """No SYNC within the configured number of cycle periods."""

    now_ns: int


class SyncProducer(Service):
    """Sends SYNC on 0x1005's identifier every 0x1006 us while 0x1005 bit 30 is set.

    SYNC ``k`` (k = 1, 2, ...) is due at ``start + k * period``, in integer ns,
    so the cycle does not drift. A late ``process`` sends one SYNC and keeps the
    grid. With 0x1019 > 1 each SYNC carries a counter 1..overflow.

    Without an ``od`` (a master with no dictionary of its own) the producer
    keeps a private one, set from ``period_s``, ``cob_id`` and ``overflow``.
    ``state_source``, if given, holds SYNC back outside pre-operational and
    operational (CiA 301, 7.3.2.2). With ``report_sent`` each SYNC sent is also
    an event :class:`SyncSent` (off by default: at 1 kHz an owner that never
    drains would pile them up).
    """

    def __init__(self, od: ObjectDictionary | None = None, *, period_s: float | None = None,
                 cob_id: int = COB_ID_SYNC, overflow: int = 0,
                 state_source: Callable[[], NmtState] | None = None,
                 report_sent: bool = False) -> None:
        super().__init__()
        self.report_sent = report_sent
        if od is None:
            if period_s is None:
                raise ValueError("a SyncProducer without an object dictionary needs period_s")
            period_us = round(period_s * 1e6)
            if period_us <= 0 or period_us > 0xFFFFFFFF:
                raise ValueError(f"SYNC period_s={period_s} must be 1 us .. 4294 s")
            if overflow == 1 or not 0 <= overflow <= SYNC_COUNTER_MAX:
                raise ValueError(f"SYNC overflow={overflow} must be 0 or 2..240")
            od = ObjectDictionary()
            add_sync_objects(od)
            od.set(SYNC_COUNTER_OVERFLOW, 0, overflow)
            od.set(COB_ID_SYNC_MESSAGE, 0, cob_id | SYNC_PRODUCER_BIT)
            od.set(COMMUNICATION_CYCLE_PERIOD, 0, period_us)
        elif period_s is not None:
            raise ValueError("give the SYNC period in 0x1006 of the od, or period_s without an od")
        self.od = od
        self._objects = _SyncObjects(od)
        self.state_source = state_source
        for index in (COB_ID_SYNC_MESSAGE, COMMUNICATION_CYCLE_PERIOD, SYNC_COUNTER_OVERFLOW):
            if index in od:
                od.find(index).change_hooks.append(self._on_config_written)
        self._restart = True
        self._config: tuple[int, int, int] = (0, 0, 0)
        self._start_ns = 0
        self._k = 0
        self._counter = 0

    def accepts(self, cob_id: int) -> bool:
        return False  # a producer listens to nothing

    def _read_config(self) -> tuple[int, int, int]:
        objects = self._objects
        cob, period, overflow = objects._cob, objects._period, objects._overflow
        if (cob is None or period is None or overflow is None or cob.read_hook is not None
                or period.read_hook is not None or overflow.read_hook is not None):
            return objects.cob_id(), objects.period_us(), objects.overflow()
        # the three reads of plain variables, inline (the producer checks them every call)
        return int(cob.value), int(period.value), int(overflow.value)

    def _on_config_written(self, var: Variable) -> None:
        self._restart = True

    @property
    def active(self) -> bool:
        cob, period_us, _ = self._config
        return bool(cob & SYNC_PRODUCER_BIT) and period_us > 0

    @property
    def period_s(self) -> float:
        return int(self.od.get(COMMUNICATION_CYCLE_PERIOD)) / 1e6

    def start(self, now_ns: int) -> None:
        """Restart the cycle at ``now_ns``; the counter starts again at 1."""
        self._config = self._read_config()
        self._restart = False
        self._start_ns = now_ns
        self._k = 1
        self._counter = 0

    def _due_ns(self) -> int:
        return self._start_ns + self._k * self._config[1] * _NS_PER_US

    def process(self, now_ns: int) -> list[can.Message]:
        config = self._config
        if self._restart or self._read_config() != config:
            self.start(now_ns)
            return []
        cob, period_us, overflow = config
        if not (cob & SYNC_PRODUCER_BIT and period_us > 0):  # self.active
            return []
        period_ns = period_us * _NS_PER_US
        due = self._start_ns + self._k * period_ns  # _due_ns()
        if now_ns < due:
            return []
        self._k += (now_ns - due) // period_ns + 1
        if self.state_source is not None and not service_allowed(self.state_source(), CommObject.SYNC):
            return []
        counter: int | None = None
        data = b""
        if overflow >= SYNC_COUNTER_MIN:
            self._counter = self._counter % overflow + 1
            counter = self._counter
            data = bytes((counter,))
        ident, extended = _id_of(cob)
        if self.report_sent:
            self.events.append(SyncSent(counter, now_ns))
        # (timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel, dlc, data)
        return [can.Message(0.0, ident, extended, False, False, None, len(data), data)]

    def next_deadline_ns(self) -> int | None:
        if self._restart:
            return AT_ONCE_NS  # the cycle (re)starts at the next call
        if not self.active:
            return None
        return self._due_ns()


class SyncConsumer(Service):
    """Receives SYNC on 0x1005's identifier.

    A SYNC's length must match 0x1019: one counter byte when it is 2..240,
    none when it is 0 (CiA 301, 7.2.5.3.2). A mismatch is reported as
    :class:`SyncLengthError` and the SYNC is not acted on.

    With ``loss_periods`` = k, no valid SYNC for k x 0x1006 after the last one
    gives one :class:`SyncLost` (until SYNC returns). Watching starts with the
    first SYNC; it is off while 0x1006 is 0.
    """

    def __init__(self, od: ObjectDictionary, *, loss_periods: float | None = None,
                 state_source: Callable[[], NmtState] | None = None) -> None:
        super().__init__()
        self.od = od
        self._objects = _SyncObjects(od)
        self.loss_periods = loss_periods
        self.state_source = state_source
        self._last_sync_ns: int | None = None
        self._lost = False

    @property
    def loss_periods(self) -> float | None:
        """SYNC loss after this many 0x1006 periods without SYNC (None: not watched)."""
        return self._loss_periods

    @loss_periods.setter
    def loss_periods(self, value: float | None) -> None:
        if value is not None and value <= 0:
            raise ValueError(f"SYNC loss_periods={value} must be > 0")
        self._loss_periods = value
        self.has_deadline = value is not None  # (Service.has_deadline) only a watch is timed

    def _loss_deadline_ns(self) -> int | None:
        if self.loss_periods is None or self._last_sync_ns is None or self._lost:
            return None
        period_us = self._objects.period_us()
        if period_us == 0:
            return None
        return self._last_sync_ns + round(self.loss_periods * period_us * _NS_PER_US)

    @property
    def can_id(self) -> int:
        """The identifier SYNC is received on (0x1005 bits 0..10, or 0..28 with bit 29)."""
        return _id_of(self._objects.cob_id())[0]

    def accepts(self, cob_id: int) -> bool:
        return cob_id == self.can_id

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        objects = self._objects
        # _SyncObjects.cob_id() and _id_of, inline for a plain variable (every SYNC received)
        var = objects._cob
        cob = int(var.value) if var is not None and var.read_hook is None else objects.cob_id()
        if cob & COB_ID_EXTENDED:
            ident, extended = cob & 0x1FFFFFFF, True
        else:
            ident, extended = cob & 0x7FF, False
        if msg.arbitration_id != ident or bool(msg.is_extended_id) != extended or msg.is_remote_frame:
            return []
        state_source = self.state_source
        if state_source is not None:
            state = state_source()
            # (operational and pre-operational, where SYNC is always allowed, without the table)
            if (state is not _OPERATIONAL and state is not _PRE_OPERATIONAL
                    and not service_allowed(state, CommObject.SYNC)):
                return []
        var = objects._overflow
        overflow = int(var.value) if var is not None and var.read_hook is None else objects.overflow()
        expected = 1 if overflow >= SYNC_COUNTER_MIN else 0
        length = len(msg.data)
        if length != expected:
            self.events.append(SyncLengthError(expected, length, now_ns))
            return []
        self._last_sync_ns = now_ns
        self._lost = False
        self.events.append(SyncReceived(msg.data[0] if expected else None, now_ns))
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        if self.loss_periods is None:
            return []
        deadline = self._loss_deadline_ns()
        if deadline is not None and now_ns >= deadline:
            self._lost = True
            self.events.append(SyncLost(now_ns))
        return []

    def next_deadline_ns(self) -> int | None:
        if self.loss_periods is None:
            return None  # not watching (the usual case): no need to read 0x1006
        return self._loss_deadline_ns()
