"""Emergency: the EMCY object (CiA 301, 7.2.7; objects 0x1001, 0x1003, 0x1014, 0x1015).

An EMCY frame is 8 bytes: the error code (UNSIGNED16, little-endian), the
error register 0x1001, and 5 manufacturer-specific bytes. It is sent when an
error occurs, and once more with code 0x0000 ("error reset / no error") when
the last active error has gone.

The producer keeps the set of active errors; 0x1001 is a live view of it, so
it is never stale, even after an NMT reset restores the OD. 0x1003 keeps the
history, newest at sub-index 1. 0x1015 spaces EMCY frames at least that many
100 us apart; frames that come sooner wait in a queue for ``process``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import can

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.cobid import COB_ID_EXTENDED, COB_ID_INVALID, FunctionCode, check_node_id
from fieldbus.cia301.nmt import CommObject, NmtState, service_allowed
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType, Variable
from fieldbus.cia301.service import AT_ONCE_NS, Event, Service

ERROR_REGISTER = 0x1001
PRE_DEFINED_ERROR_FIELD = 0x1003
COB_ID_EMCY = 0x1014
INHIBIT_TIME_EMCY = 0x1015

_NS_PER_100_US = 100_000
#: Frames waiting out the inhibit time beyond this are dropped (a bounded FIFO, as in firmware).
EMCY_QUEUE_LENGTH = 32


class ErrorRegister(IntFlag):
    """Bits of 0x1001 (CiA 301, 7.5.2.2)."""

    GENERIC = 0x01
    CURRENT = 0x02
    VOLTAGE = 0x04
    TEMPERATURE = 0x08
    COMMUNICATION = 0x10
    DEVICE_PROFILE = 0x20
    MANUFACTURER = 0x80


class EmcyCode(IntEnum):
    """Emergency error codes used in servonet (CiA 301 table 21; CiA 402 drive codes)."""

    NO_ERROR = 0x0000  # error reset / no error
    GENERIC = 0x1000
    CONTINUOUS_OVER_CURRENT = 0x2310  # CiA 402, device output side
    DC_LINK_OVER_VOLTAGE = 0x3210
    DC_LINK_UNDER_VOLTAGE = 0x3220
    EXCESS_TEMPERATURE_DEVICE = 0x4210
    EXCESS_TEMPERATURE_DRIVE = 0x4310  # CiA 402: the motor
    DEVICE_HARDWARE = 0x5000
    INTERNAL_SOFTWARE = 0x6100
    SENSOR = 0x7300  # CiA 402 position/velocity sensor (encoder) fault
    CAN_OVERRUN = 0x8110
    CAN_ERROR_PASSIVE = 0x8120
    HEARTBEAT_ERROR = 0x8130  # life guard or heartbeat consumer timeout
    RECOVERED_FROM_BUS_OFF = 0x8140
    PDO_LENGTH_ERROR = 0x8210  # PDO not processed due to length error
    PDO_LENGTH_EXCEEDED = 0x8220
    UNEXPECTED_SYNC_LENGTH = 0x8240
    RPDO_TIMEOUT = 0x8250
    FOLLOWING_ERROR = 0x8611  # CiA 402 position control
    #: Manufacturer-specific (0xFF00..0xFFFF): a hardware limit switch is active.
    #: CiA 402 has no code of its own for it, so servonet uses this one.
    LIMIT_SWITCH_ACTIVE = 0xFF01
    #: Manufacturer-specific: the set-point is beyond a software position limit (0x607D).
    SOFTWARE_POSITION_LIMIT = 0xFF02


def _check_emcy_cob_id(var: Variable, value: int) -> None:
    # CiA 301 7.5.2.20 (as for PDOs): the identifier of a valid EMCY may not change.
    old, new = int(var.get()), int(value)
    if not old & COB_ID_INVALID and not new & COB_ID_INVALID and (old & 0x3FFFFFFF) != (new & 0x3FFFFFFF):
        raise SdoAbortError(SdoAbortCode.INVALID_VALUE,
                            "0x1014: set bit 31 (not valid) before changing the EMCY identifier")


def add_emcy_objects(od: ObjectDictionary, history: int = 8) -> None:
    """Add 0x1001 Error register, 0x1003 Pre-defined error field (``history`` entries),
    0x1014 COB-ID EMCY (0x80 + node ID) and 0x1015 Inhibit time EMCY."""
    if not 1 <= history <= 254:
        raise ValueError(f"0x1003 history={history} must be 1..254")
    od.add_variable(
        ERROR_REGISTER, "Error register", DataType.UNSIGNED8, access=AccessType.RO,
        default=0, pdo_mappable=True,
        description="Bit 0 generic error, 1 current, 2 voltage, 3 temperature, 4 communication, "
                    "5 device profile, 7 manufacturer (CiA 301, 7.5.2.2).",
    )
    entry = od.add_record(PRE_DEFINED_ERROR_FIELD, "Pre-defined error field", ObjectType.ARRAY)
    count = od.add_sub(
        PRE_DEFINED_ERROR_FIELD, 0, "Number of errors", DataType.UNSIGNED8, access=AccessType.RW,
        default=0, description="Write 0 to clear the history; other values are refused (CiA 301, 7.5.2.4).",
    )
    for sub in range(1, history + 1):
        od.add_sub(PRE_DEFINED_ERROR_FIELD, sub, f"Standard error field {sub}", DataType.UNSIGNED32,
                   access=AccessType.RO, default=0,
                   description="Bits 0..15 error code, 16..31 additional information; sub 1 is the newest.")

    def only_zero(var: Variable, value: int) -> None:
        if int(value) != 0:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, "0x1003:00 can only be written with 0")

    def clear_history(var: Variable) -> None:
        for v in entry:
            if v.subindex:
                v.value = 0

    count.write_hooks.append(only_zero)
    count.change_hooks.append(clear_history)
    cob = od.add_variable(
        COB_ID_EMCY, "COB-ID EMCY", DataType.UNSIGNED32, access=AccessType.RW,
        default=FunctionCode.EMCY, node_id_relative=True,
        description="Bit 31: EMCY not valid; bits 0..10 CAN-ID, default 0x80 + node ID (CiA 301, 7.5.2.20).",
    )
    cob.write_hooks.append(_check_emcy_cob_id)
    od.add_variable(
        INHIBIT_TIME_EMCY, "Inhibit time EMCY", DataType.UNSIGNED16, access=AccessType.RW,
        default=0, unit="100 us",
        description="Minimum time between two EMCY frames, in multiples of 100 us (CiA 301, 7.5.2.21).",
    )


def emcy_data(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    """The 8 data bytes of an EMCY frame."""
    if len(manufacturer) > 5:
        raise ValueError(f"EMCY 0x{code:04X}: manufacturer-specific field is 5 bytes, got {len(manufacturer)}")
    if not 0 <= code <= 0xFFFF:
        raise ValueError(f"EMCY code 0x{code:X} does not fit 16 bits")
    return bytes((code & 0xFF, code >> 8, register & 0xFF)) + bytes(manufacturer).ljust(5, b"\x00")


class EmcyProducer(Service):
    """Raises and clears this device's errors, keeping 0x1001 and 0x1003 and sending EMCY.

    Raising an error that is already active updates its register bits but sends
    nothing. ``state_source``, if given, holds EMCY frames back outside
    pre-operational and operational (CiA 301, 7.3.2.2); 0x1001 and 0x1003 are
    kept regardless, so the master can read them later.
    """

    def __init__(self, od: ObjectDictionary, node_id: int,
                 state_source: Callable[[], NmtState] | None = None) -> None:
        super().__init__()
        self.node_id = check_node_id(node_id)
        if od.node_id is None:
            od.set_node_id(node_id)  # gives 0x1014 its 0x80 + node ID default
        elif od.node_id != node_id:
            raise ValueError(f"EMCY producer for node {node_id} on the OD of node {od.node_id}")
        self.od = od
        self.state_source = state_source
        self._active: dict[int, int] = {}
        od.find(ERROR_REGISTER).read_hook = lambda var: self.error_register
        self._history = od[PRE_DEFINED_ERROR_FIELD]
        self._queue: deque[can.Message] = deque()
        self._last_sent_ns: int | None = None
        self.has_deadline = False  # (Service.has_deadline) an EMCY waits in the queue

    # --- the error state ----------------------------------------------------
    @property
    def error_register(self) -> int:
        """0x1001: the OR of the active errors' bits, with bit 0 whenever any error is active."""
        reg = 0
        for bits in self._active.values():
            reg |= bits
        return (reg | ErrorRegister.GENERIC) & 0xFF if self._active else 0

    @property
    def active_errors(self) -> list[int]:
        """Codes of the active errors, oldest first."""
        return list(self._active)

    def _push_history(self, code: int) -> None:
        subs = [v for v in self._history if v.subindex]
        for newer, older in zip(reversed(subs[:-1]), reversed(subs[1:]), strict=True):
            older.value = newer.value
        subs[0].value = code & 0xFFFF
        count = self._history[0]
        # set directly: the SDO-side hook refuses anything but 0
        count.value = min(int(count.value) + 1, len(subs))

    # --- frames -------------------------------------------------------------
    def _inhibit_ns(self) -> int:
        return int(self.od.get(INHIBIT_TIME_EMCY)) * _NS_PER_100_US

    def _emit(self, data: bytes, now_ns: int) -> list[can.Message]:
        cob = int(self.od.get(COB_ID_EMCY))
        if cob & COB_ID_INVALID:
            return []
        if self.state_source is not None and not service_allowed(self.state_source(), CommObject.EMCY):
            return []
        if cob & COB_ID_EXTENDED:
            msg = can.Message(arbitration_id=cob & 0x1FFFFFFF, data=data, is_extended_id=True)
        else:
            msg = can.Message(arbitration_id=cob & 0x7FF, data=data, is_extended_id=False)
        if len(self._queue) < EMCY_QUEUE_LENGTH:
            self._queue.append(msg)
            self.has_deadline = True
        return self.process(now_ns)

    def raise_error(self, code: int, register_bits: int = 0, manufacturer: bytes = b"", *,
                    now_ns: int) -> list[can.Message]:
        """Error ``code`` occurred: set its bits in 0x1001, log it in 0x1003, send EMCY."""
        code = int(code)
        if code == EmcyCode.NO_ERROR:
            raise ValueError("EMCY 0x0000 is the error reset; use clear_error() or reset()")
        data = emcy_data(code, 0, manufacturer)  # checks the arguments first
        if code in self._active:
            self._active[code] |= int(register_bits)
            return []
        self._active[code] = int(register_bits)
        self._push_history(code)
        return self._emit(data[:2] + bytes((self.error_register,)) + data[3:], now_ns)

    def clear_error(self, code: int, now_ns: int) -> list[can.Message]:
        """Error ``code`` has gone; when none is left, send the error reset (0x0000)."""
        if self._active.pop(int(code), None) is None or self._active:
            return []
        return self._emit(emcy_data(EmcyCode.NO_ERROR, 0), now_ns)

    def reset(self, now_ns: int) -> list[can.Message]:
        """Clear every error (a fault reset); sends the error reset if any was active."""
        if not self._active:
            return []
        self._active.clear()
        return self._emit(emcy_data(EmcyCode.NO_ERROR, 0), now_ns)

    def process(self, now_ns: int) -> list[can.Message]:
        if not self._queue:
            return []
        if self._last_sent_ns is not None and now_ns < self._last_sent_ns + self._inhibit_ns():
            return []
        self._last_sent_ns = now_ns
        msg = self._queue.popleft()
        self.has_deadline = bool(self._queue)
        return [msg]

    def next_deadline_ns(self) -> int | None:
        if not self._queue:
            return None
        if self._last_sent_ns is None:
            return AT_ONCE_NS
        return self._last_sent_ns + self._inhibit_ns()


@dataclass(frozen=True)
class EmcyReceived(Event):
    node_id: int
    code: int
    register: int
    data: bytes  # the 5 manufacturer-specific bytes

    @property
    def is_reset(self) -> bool:
        """The "error reset / no error" message."""
        return self.code == EmcyCode.NO_ERROR


@dataclass(frozen=True)
class MalformedEmcy(Event):
    """A frame on an EMCY identifier that is not 8 bytes long; it is not acted on."""

    node_id: int
    data: bytes


class EmcyConsumer(Service):
    """Hears the EMCY frames of the pre-defined connection set, 0x081..0x0FF."""

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        cob = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or not 0x081 <= cob <= 0x0FF:
            return []
        node_id = cob - FunctionCode.EMCY
        data = bytes(msg.data)
        if len(data) != 8:
            self.events.append(MalformedEmcy(node_id, data))
            return []
        self.events.append(EmcyReceived(node_id, data[0] | data[1] << 8, data[2], data[3:]))
        return []
