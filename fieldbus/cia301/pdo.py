"""Process data objects: RPDOs and TPDOs with their communication and mapping records (CiA 301, 7.2.2, 7.5.2.33-36).

The objects:

- 0x1400+n RPDO communication: 1 COB-ID, 2 transmission type, 5 event timer (deadline) ms;
- 0x1600+n RPDO mapping: 0 number of mapped objects, 1..8 ``index<<16 | sub<<8 | bits``;
- 0x1800+n TPDO communication: 1 COB-ID, 2 transmission type, 3 inhibit time (100 us),
  4 compatibility entry, 5 event timer ms, 6 SYNC start value;
- 0x1A00+n TPDO mapping.

:func:`add_pdo_objects` adds them together with the write rules of the re-mapping
procedure (7.2.2.4: invalidate the PDO, mapping sub-index 0 := 0, write the
entries, sub-index 0 := n, validate the PDO), so an SDO write that breaks the
procedure is answered with the abort code the standard names. The rules follow
CiA 301 and, where it is silent, CANopenNode (301/CO_PDO.c).

:class:`PdoService` holds every :class:`Rpdo` and :class:`Tpdo` of a device. Each
reads its configuration from the dictionary and compiles its map once; change
hooks on its records recompile it, never a frame. The device feeds it the PDO
frames (``on_frame``), the SYNC (``on_sync``) and time (``process``), in NMT
OPERATIONAL only, and calls :meth:`PdoService.reset` on entering OPERATIONAL
(event timers start) or leaving it, and after restoring the dictionary (an NMT
reset restores values without running hooks). A record changed between calls (an
SDO write) restarts its PDO's event timer at the next ``process``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import can

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.cobid import COB_ID_EXTENDED, COB_ID_INVALID, COB_ID_NO_RTR, FunctionCode
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectEntry, Variable
from fieldbus.cia301.pdo_map import (
    MAPPING_SUB0_MAX,
    MAX_MAPPED_OBJECTS,
    PdoMap,
    check_entry,
    compile_map,
    mapping_entry,
)
from fieldbus.cia301.service import AT_ONCE_NS, Event, Service
from fieldbus.clock import NS_PER_S

RPDO_COMMUNICATION = 0x1400
RPDO_MAPPING = 0x1600
TPDO_COMMUNICATION = 0x1800
TPDO_MAPPING = 0x1A00
#: 0x1400..0x15FF hold up to 512 PDOs of each direction.
PDO_COUNT_MAX = 512

# EMCY error codes the PDOs give cause for (CiA 301, table 21).
EMCY_PROTOCOL_ERROR = 0x8200
EMCY_PDO_LENGTH_ERROR = 0x8210
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_RPDO_TIMEOUT = 0x8250

_PREDEFINED_RPDO = (FunctionCode.RPDO1, FunctionCode.RPDO2, FunctionCode.RPDO3, FunctionCode.RPDO4)
_PREDEFINED_TPDO = (FunctionCode.TPDO1, FunctionCode.TPDO2, FunctionCode.TPDO3, FunctionCode.TPDO4)
_CAN_ID_MASK = 0x7FF
# 11-bit COB-ID entry: bits 11..28 are zero; bit 29 would select a 29-bit identifier.
_COB_ID_RESERVED = 0x1FFFF800
_NS_PER_MS = 1_000_000
_NS_PER_100_US = 100_000


class TransmissionType(IntEnum):
    """PDO transmission types (CiA 301, 7.2.2.5, table 71)."""

    SYNC_ACYCLIC = 0
    SYNC_EVERY_SYNC = 1
    SYNC_EVERY_240TH = 240
    RTR_SYNC = 252  # TPDO: sampled at SYNC, sent on RTR
    RTR_EVENT = 253  # TPDO: sampled and sent on RTR
    EVENT_MANUFACTURER = 254
    EVENT_PROFILE = 255


def is_synchronous(tt: int) -> bool:
    return 0 <= tt <= 240


def is_event_driven(tt: int) -> bool:
    return tt >= TransmissionType.EVENT_MANUFACTURER


def is_restricted_can_id(can_id: int) -> bool:
    """CAN-IDs no PDO may use (CiA 301, 7.3.5, "restricted CAN-IDs")."""
    return (
        can_id <= 0x07F
        or 0x101 <= can_id <= 0x180
        or 0x581 <= can_id <= 0x5FF
        or 0x601 <= can_id <= 0x67F
        or 0x6E0 <= can_id <= 0x6FF
        or can_id >= 0x701
    )


# --- events ------------------------------------------------------------------------


@dataclass(frozen=True)
class RpdoLengthError(Event):
    """An RPDO with a DLC other than its mapped length (CiA 301 table 21: 0x8210 short, 0x8220 long).

    A short RPDO is not processed; a long one is, the excess ignored. Reported on
    the change into the error, not for every frame.
    """

    pdo: int
    expected_bytes: int
    got_bytes: int
    emcy_code: int


@dataclass(frozen=True)
class RpdoLengthOk(Event):
    """RPDO ``pdo`` arrived with the right length again after an :class:`RpdoLengthError`."""

    pdo: int


@dataclass(frozen=True)
class RpdoTimeout(Event):
    """No RPDO within its event timer 0x1400+n:05 (deadline monitoring, EMCY 0x8250)."""

    pdo: int
    timeout_ns: int
    emcy_code: int = EMCY_RPDO_TIMEOUT


@dataclass(frozen=True)
class RpdoTimeoutCleared(Event):
    """RPDO ``pdo`` arrived again after an :class:`RpdoTimeout`."""

    pdo: int


@dataclass(frozen=True)
class RpdoWriteRefused(Event):
    """A received value was refused by the mapped object (range, limits, a write hook)."""

    pdo: int
    index: int
    subindex: int
    abort_code: int


@dataclass(frozen=True)
class PdoMappingError(Event):
    """The dictionary holds a mapping that cannot be used (e.g. restored defaults); the PDO stays off."""

    kind: str  # "rpdo" | "tpdo"
    pdo: int
    abort_code: int
    emcy_code: int = EMCY_PROTOCOL_ERROR


# --- the objects and their write rules ---------------------------------------------


def _indices(kind: str, number: int) -> tuple[int, int]:
    if kind == "rpdo":
        return RPDO_COMMUNICATION + number - 1, RPDO_MAPPING + number - 1
    if kind == "tpdo":
        return TPDO_COMMUNICATION + number - 1, TPDO_MAPPING + number - 1
    raise ValueError(f"PDO kind {kind!r} is neither 'rpdo' nor 'tpdo'")


def _is_valid(comm: ObjectEntry) -> bool:
    return not int(comm[1].value) & COB_ID_INVALID


def _mapped_entries(mapping: ObjectEntry, count: int | None = None) -> list[int]:
    n = int(mapping[0].value) if count is None else count
    return [int(mapping[i].value) if i in mapping else 0 for i in range(1, n + 1)]


def _install_rules(od: ObjectDictionary, comm_index: int, map_index: int, *, rpdo: bool) -> None:
    """Write hooks that answer a write breaking the PDO rules with its abort code.

    - mapping sub 0 or entries while the PDO is valid, entries while sub 0 != 0: 0x06010000;
    - an entry naming no object: 0x06020000; not mappable (flag, direction, length): 0x06040041;
    - sub 0 > 8 entries held, or more than 64 bits mapped: 0x06040042; sub 0 > 64: 0x06090031;
    - COB-ID: CAN-ID change while valid, restricted CAN-ID, 29-bit or bits 11..28 set,
      valid without mapping; transmission type reserved (241..251, RPDO also 252/253);
      TPDO inhibit time or SYNC start value changed while valid, start value > 240: 0x06090030.
    """
    comm = od[comm_index]
    mapping = od[map_index]
    label = f"{'RPDO' if rpdo else 'TPDO'} 0x{comm_index:04X}"

    def cob_id_rule(var: Variable, new: Any) -> None:
        new = int(new)
        if new & COB_ID_EXTENDED or new & _COB_ID_RESERVED:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{label}: only 11-bit COB-IDs (0x{new:08X})")
        becomes_valid = not new & COB_ID_INVALID
        if not becomes_valid:
            return
        can_id = new & _CAN_ID_MASK
        if _is_valid(comm):
            if can_id != int(var.value) & _CAN_ID_MASK:
                raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{label}: set bit 31 before changing the CAN-ID")
            return
        if is_restricted_can_id(can_id):
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{label}: CAN-ID 0x{can_id:03X} is restricted")
        count = int(mapping[0].value)
        if count == 0:
            # As CANopenNode: a PDO without mapping cannot be made valid.
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{label}: no objects mapped")
        compile_map(od, _mapped_entries(mapping), rpdo=rpdo)

    def transmission_type_rule(var: Variable, new: Any) -> None:
        tt = int(new)
        reserved = range(241, 254) if rpdo else range(241, 252)
        if tt in reserved:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{label}: transmission type {tt} is reserved")

    def while_invalid_rule(var: Variable, new: Any) -> None:
        if _is_valid(comm) and new != var.value:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{var.ref()} may change only while the PDO is invalid")

    def sync_start_rule(var: Variable, new: Any) -> None:
        while_invalid_rule(var, new)
        if int(new) > 240:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{var.ref()}: SYNC start value {new} > 240")

    def count_rule(var: Variable, new: Any) -> None:
        if _is_valid(comm):
            raise SdoAbortError(SdoAbortCode.UNSUPPORTED_ACCESS, f"{label} is valid: set COB-ID bit 31 first")
        n = int(new)
        if n > MAPPING_SUB0_MAX:
            raise SdoAbortError(SdoAbortCode.VALUE_TOO_HIGH, f"{var.ref()}: {n} > {MAPPING_SUB0_MAX}")
        if n > MAX_MAPPED_OBJECTS:
            raise SdoAbortError(SdoAbortCode.PDO_LENGTH_EXCEEDED, f"{var.ref()}: at most {MAX_MAPPED_OBJECTS}")
        compile_map(od, _mapped_entries(mapping, n), rpdo=rpdo)

    def entry_rule(var: Variable, new: Any) -> None:
        if _is_valid(comm):
            raise SdoAbortError(SdoAbortCode.UNSUPPORTED_ACCESS, f"{label} is valid: set COB-ID bit 31 first")
        if int(mapping[0].value) != 0:
            raise SdoAbortError(SdoAbortCode.UNSUPPORTED_ACCESS, f"0x{map_index:04X}:00 must be 0 while re-mapping")
        if int(new) != 0:  # 0 clears an entry
            check_entry(od, int(new), rpdo=rpdo)

    comm[1].write_hooks.append(cob_id_rule)
    comm[2].write_hooks.append(transmission_type_rule)
    if not rpdo:
        comm[3].write_hooks.append(while_invalid_rule)
        comm[6].write_hooks.append(sync_start_rule)
    mapping[0].write_hooks.append(count_rule)
    for sub in range(1, MAX_MAPPED_OBJECTS + 1):
        mapping[sub].write_hooks.append(entry_rule)


def _predefined_cob_id(kind: str, number: int) -> tuple[int, bool]:
    """(default COB-ID, node-relative?) of PDO ``number``; all start invalid (bit 31)."""
    table = _PREDEFINED_RPDO if kind == "rpdo" else _PREDEFINED_TPDO
    if number <= len(table):
        return COB_ID_INVALID | int(table[number - 1]), True
    return COB_ID_INVALID, False


def add_pdo_objects(od: ObjectDictionary, node_id: int | None = None, n_rpdo: int = 4, n_tpdo: int = 4) -> None:
    """Add 0x1400/0x1600 (``n_rpdo``) and 0x1800/0x1A00 (``n_tpdo``) records, with the re-mapping rules.

    PDOs 1..4 get the pre-defined connection set's COB-IDs (0x200/0x180.. + node ID,
    node-relative); all start invalid with nothing mapped. Give a profile's defaults
    with :func:`configure_pdo`.
    """
    for count, what in ((n_rpdo, "n_rpdo"), (n_tpdo, "n_tpdo")):
        if not 0 <= count <= PDO_COUNT_MAX:
            raise ValueError(f"{what}={count} is outside 0..{PDO_COUNT_MAX}")
    node = od.node_id if node_id is None else node_id
    for kind, count in (("rpdo", n_rpdo), ("tpdo", n_tpdo)):
        rpdo = kind == "rpdo"
        for number in range(1, count + 1):
            comm_index, map_index = _indices(kind, number)
            name = f"{kind.upper()} {number}"
            od.add_record(comm_index, f"{name} communication parameter")
            od.add_sub(comm_index, 0, "Highest sub-index supported", DataType.UNSIGNED8,
                       access=AccessType.CONST, default=5 if rpdo else 6)
            cob, relative = _predefined_cob_id(kind, number)
            od.add_sub(comm_index, 1, "COB-ID used by PDO", DataType.UNSIGNED32,
                       default=cob, node_id_relative=relative)
            od.add_sub(comm_index, 2, "Transmission type", DataType.UNSIGNED8,
                       default=TransmissionType.EVENT_MANUFACTURER)
            if not rpdo:
                od.add_sub(comm_index, 3, "Inhibit time", DataType.UNSIGNED16, default=0, unit="100 us")
                od.add_sub(comm_index, 4, "Compatibility entry", DataType.UNSIGNED8, default=0)
            od.add_sub(comm_index, 5, "Event timer", DataType.UNSIGNED16, default=0, unit="ms")
            if not rpdo:
                od.add_sub(comm_index, 6, "SYNC start value", DataType.UNSIGNED8, default=0)
            od.add_record(map_index, f"{name} mapping parameter")
            od.add_sub(map_index, 0, "Number of mapped application objects in PDO", DataType.UNSIGNED8,
                       default=0)
            for sub in range(1, MAX_MAPPED_OBJECTS + 1):
                od.add_sub(map_index, sub, f"Application object {sub}", DataType.UNSIGNED32, default=0)
            if node is not None and od.node_id is None:
                for var in od[comm_index]:
                    var.reset(node)
            _install_rules(od, comm_index, map_index, rpdo=rpdo)


MappingSpec = Sequence[tuple[int, int, int]]


def configure_pdo(
    od: ObjectDictionary,
    kind: str,
    number: int,
    mapping: MappingSpec,
    *,
    transmission_type: int | None = None,
    enabled: bool = True,
    event_timer_ms: int | None = None,
    inhibit_time_100us: int | None = None,
    sync_start_value: int | None = None,
    cob_id: int | None = None,
    as_default: bool = True,
) -> None:
    """Map PDO ``number`` (1-based) of ``kind`` "rpdo"/"tpdo" to ``[(index, sub, bits), ...]``.

    Walks the CiA 301 re-mapping procedure, so every rule a master meets applies
    here too. With ``as_default`` the values also become the entries' defaults, so
    an NMT reset communication restores the profile's mapping. ``cob_id`` replaces
    the node-relative pre-defined COB-ID with a fixed one (bits 0..10).
    """
    kind = kind.lower()
    comm_index, map_index = _indices(kind, number)
    label = f"{kind.upper()}{number}"
    if comm_index not in od or map_index not in od:
        raise ValueError(f"{label}: 0x{comm_index:04X}/0x{map_index:04X} are not in the dictionary")
    if len(mapping) > MAX_MAPPED_OBJECTS:
        raise ValueError(f"{label}: {len(mapping)} objects, at most {MAX_MAPPED_OBJECTS}")
    comm = od[comm_index]
    maps = od[map_index]
    cob_var = comm[1]

    def put(var: Variable, value: int, *, is_default: bool = True) -> None:
        try:
            var.set(value)
        except SdoAbortError as err:
            raise ValueError(f"{label}: writing 0x{value:X} to {var.ref()}: {err}") from err
        if as_default and is_default:
            var.default = value

    put(cob_var, int(cob_var.value) | COB_ID_INVALID, is_default=False)
    put(maps[0], 0, is_default=False)
    entries = [mapping_entry(i, s, b) for i, s, b in mapping]
    for sub in range(1, MAX_MAPPED_OBJECTS + 1):
        put(maps[sub], entries[sub - 1] if sub <= len(entries) else 0)
    put(maps[0], len(entries))
    if transmission_type is not None:
        put(comm[2], int(transmission_type))
    if event_timer_ms is not None:
        put(comm[5], int(event_timer_ms))
    if inhibit_time_100us is not None:
        if kind != "tpdo":
            raise ValueError(f"{label}: an inhibit time is a TPDO parameter")
        put(comm[3], int(inhibit_time_100us))
    if sync_start_value is not None:
        if kind != "tpdo":
            raise ValueError(f"{label}: a SYNC start value is a TPDO parameter")
        put(comm[6], int(sync_start_value))
    if cob_id is not None:
        cob_var.node_id_relative = False
        put(cob_var, (int(cob_id) & _CAN_ID_MASK) | COB_ID_INVALID, is_default=False)
    final = int(cob_var.value) & ~COB_ID_INVALID
    if not enabled:
        final |= COB_ID_INVALID
    put(cob_var, final, is_default=False)
    if as_default:
        if cob_var.node_id_relative:
            # A node-relative default is held without the node ID (Variable.reset adds it).
            base = int(cob_var.default) & ~COB_ID_INVALID
            cob_var.default = base if enabled else base | COB_ID_INVALID
        else:
            cob_var.default = final


# --- runtime -----------------------------------------------------------------------

RpdoCallback = Callable[[int, int], None]  # (pdo number, now_ns)


class _Pdo:
    kind = ""

    def __init__(self, service: PdoService, number: int) -> None:
        self.service = service
        self.number = number
        comm_index, map_index = _indices(self.kind, number)
        self.communication = service.od[comm_index]
        self.mapping_record = service.od[map_index]
        self.valid = False
        self.can_id = 0
        #: The COB-ID entry as held (bit 31 invalid, bit 30 no RTR).
        self.cob_flags = COB_ID_INVALID
        self.transmission_type = int(TransmissionType.EVENT_MANUFACTURER)
        self.map = PdoMap()
        for var in self._record_variables():
            var.change_hooks.append(self._on_record_changed)
        self.load()

    def _record_variables(self) -> tuple[Variable, ...]:
        return (*self.communication, *self.mapping_record)

    def detach(self) -> None:
        """Stop following the dictionary (remove the change hooks)."""
        for var in self._record_variables():
            if self._on_record_changed in var.change_hooks:
                var.change_hooks.remove(self._on_record_changed)

    @property
    def name(self) -> str:
        return f"{self.kind.upper()}{self.number}"

    def _on_record_changed(self, var: Variable) -> None:
        self.load()
        self.service._rebuild_dispatch()

    def load(self, now_ns: int | None = None) -> None:
        """Read the communication and mapping records; compile the map; restart the timers at
        ``now_ns`` (None: at the next ``process``)."""
        cob = int(self.communication[1].value)
        self.can_id = cob & _CAN_ID_MASK
        self.cob_flags = cob
        self.transmission_type = int(self.communication[2].value)
        valid = not cob & COB_ID_INVALID
        try:
            self.map = compile_map(self.service.od, _mapped_entries(self.mapping_record), rpdo=self.kind == "rpdo")
        except SdoAbortError as err:
            self.map = PdoMap()
            if valid:
                self.service.events.append(PdoMappingError(self.kind, self.number, err.code))
            valid = False
        self.valid = valid and bool(self.map.objects)
        self._load_timing()
        self.restart(now_ns)

    def _load_timing(self) -> None:
        pass

    def restart(self, now_ns: int | None) -> None:
        pass


class Rpdo(_Pdo):
    """A receive PDO: unpacks frames into the mapped variables, at once or at the next SYNC."""

    kind = "rpdo"

    def __init__(self, service: PdoService, number: int) -> None:
        self.callbacks: list[RpdoCallback] = []
        self.synchronous = False
        #: Event timer 0x1400+n:05 as a deadline, ns (0: no monitoring).
        self.timeout_ns = 0
        #: The latest synchronous RPDO payload, applied at the next SYNC.
        self.buffered: bytes | None = None
        #: When the RPDO times out (None: not monitored yet).
        self.deadline_ns: int | None = None
        self.timed_out = False
        #: 0 while lengths are right, else the EMCY code last reported.
        self.length_error = 0
        super().__init__(service, number)

    def _load_timing(self) -> None:
        self.synchronous = is_synchronous(self.transmission_type)
        self.timeout_ns = int(self.communication[5].value) * _NS_PER_MS

    def restart(self, now_ns: int | None) -> None:
        self.buffered = None
        # Deadline monitoring starts with the first RPDO received (CiA 301, 7.5.2.35 sub 5).
        self.deadline_ns = None
        self.timed_out = False
        self.length_error = 0

    def receive(self, data: bytes | bytearray, now_ns: int) -> None:
        expected = self.map.byte_length
        got = len(data)
        events = self.service.events
        if got != expected:
            code = EMCY_PDO_LENGTH_ERROR if got < expected else EMCY_PDO_LENGTH_EXCEEDED
            if self.length_error != code:
                self.length_error = code
                events.append(RpdoLengthError(self.number, expected, got, code))
            if got < expected:
                return
        elif self.length_error:
            self.length_error = 0
            events.append(RpdoLengthOk(self.number))
        if self.timeout_ns > 0:
            if self.timed_out:
                self.timed_out = False
                events.append(RpdoTimeoutCleared(self.number))
            self.deadline_ns = now_ns + self.timeout_ns
        if self.synchronous:
            self.buffered = bytes(data)
        else:
            self.apply(data, now_ns)

    def apply(self, data: bytes | bytearray, now_ns: int) -> None:
        pdo_map = self.map
        values = pdo_map.unpack(data)
        # A value the map's struct unpacked is in its data type's range by construction: of
        # Variable.check_value only the object's own limits are left to check.
        in_type_range = pdo_map.byte_aligned
        written: list[Variable] = []
        for var, value in zip(pdo_map.variables, values, strict=True):
            try:
                # Variable.set, inline (three or four values per RPDO, every cycle)
                if not in_type_range or var.high_limit is not None or var.low_limit is not None:
                    var.check_value(value)
                for hook in var.write_hooks:
                    hook(var, value)
                var.value = value
                written.append(var)
            except SdoAbortError as err:
                self.service.events.append(RpdoWriteRefused(self.number, var.index, var.subindex, err.code))
        # The device acts on a PDO as one: every mapped object holds its new value before any
        # reacts (CiA 402 PP's RPDO carries the controlword's new-set-point bit and 0x607A together).
        for var in written:
            for on_change in var.change_hooks:
                on_change(var)
        for callback in self.callbacks:
            callback(self.number, now_ns)

    def on_sync(self, now_ns: int) -> None:
        if self.buffered is not None:
            data, self.buffered = self.buffered, None
            self.apply(data, now_ns)

    def check_deadline(self, now_ns: int) -> None:
        deadline = self.deadline_ns
        if not self.timed_out and deadline is not None and now_ns >= deadline:
            self.timed_out = True
            self.service.events.append(RpdoTimeout(self.number, self.timeout_ns))


class Tpdo(_Pdo):
    """A transmit PDO: samples the mapped variables and sends them by its transmission type."""

    kind = "tpdo"

    def __init__(self, service: PdoService, number: int) -> None:
        #: Inhibit time 0x1800+n:03 and event timer 0x1800+n:05, ns (0: none).
        self.inhibit_ns = 0
        self.event_time_ns = 0
        self.sync_start = 0
        self.rtr_allowed = True
        #: An application event or the event timer asks for a transmission.
        self.pending = False
        #: The end of the inhibit time after the last transmission (None: none sent since restart).
        self.inhibit_until_ns: int | None = None
        #: When the event timer next asks for a transmission (None: it starts at the next
        #: ``process``; unused without an event timer).
        self.event_due_ns: int | None = None
        self.sync_countdown = 0
        self.waiting_for_start = False
        #: Type 252: the payload sampled at the last SYNC, sent on RTR.
        self.sampled: bytes | None = None
        super().__init__(service, number)

    def _load_timing(self) -> None:
        comm = self.communication
        self.inhibit_ns = int(comm[3].value) * _NS_PER_100_US
        self.event_time_ns = int(comm[5].value) * _NS_PER_MS
        self.sync_start = int(comm[6].value)
        self.rtr_allowed = not self.cob_flags & COB_ID_NO_RTR

    def restart(self, now_ns: int | None) -> None:
        self.pending = False
        self.inhibit_until_ns = None
        self.event_due_ns = None if now_ns is None or not self.event_time_ns else now_ns + self.event_time_ns
        tt = self.transmission_type
        self.sync_countdown = tt if 1 <= tt <= 240 else 0
        self.waiting_for_start = self.sync_start != 0
        self.sampled = None

    def build(self, now_ns: int, data: bytes | None = None) -> can.Message:
        if data is None:
            data = self.map.pack()
        # frame(), with the timestamp (python-can's, in seconds), positionally (one per TPDO sent):
        # (timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel, dlc, data)
        return can.Message(now_ns / NS_PER_S, self.can_id, False, False, False, None, len(data), data)

    def trigger(self) -> None:
        tt = self.transmission_type
        if tt == TransmissionType.SYNC_ACYCLIC or is_event_driven(tt):
            self.pending = True

    def on_sync(self, counter: int | None, now_ns: int, out: list[can.Message],
                data: bytes | None = None) -> None:
        """The SYNC's part of the transmission type; ``data``: the payload packed already (the
        drive's compiled SYNC packs it from its process image), else packed here."""
        tt = self.transmission_type
        if tt == TransmissionType.SYNC_ACYCLIC:
            if self.pending:
                self.pending = False
                out.append(self.build(now_ns, data))
        elif tt <= 240:
            if self.waiting_for_start and counter is not None:
                # CiA 301 7.5.2.35 sub 6: the first transmission waits for this SYNC counter.
                if counter != self.sync_start:
                    return
                self.waiting_for_start = False
                self.sync_countdown = tt
                out.append(self.build(now_ns, data))
                return
            self.sync_countdown -= 1
            if self.sync_countdown <= 0:
                self.sync_countdown = tt
                out.append(self.build(now_ns, data))
        elif tt == TransmissionType.RTR_SYNC:
            self.sampled = self.map.pack() if data is None else data

    def on_rtr(self, now_ns: int) -> can.Message | None:
        tt = self.transmission_type
        if not self.rtr_allowed:
            return None
        if tt == TransmissionType.RTR_EVENT:
            return self.build(now_ns)
        if tt == TransmissionType.RTR_SYNC:
            return self.build(now_ns, self.sampled)
        return None

    def process(self, now_ns: int, out: list[can.Message]) -> None:
        event_time = self.event_time_ns
        if event_time:
            due = self.event_due_ns
            if due is None:
                self.event_due_ns = now_ns + event_time  # (re)started by a change of the records
            elif now_ns >= due:
                self.pending = True
        if self.pending and (self.inhibit_until_ns is None or now_ns >= self.inhibit_until_ns):
            self.pending = False
            self.inhibit_until_ns = now_ns + self.inhibit_ns
            if event_time:
                self.event_due_ns = now_ns + event_time
            out.append(self.build(now_ns))

    def next_deadline_ns(self) -> int | None:
        if self.pending:
            until = self.inhibit_until_ns
            return AT_ONCE_NS if until is None else until
        if not self.event_time_ns:
            return None
        due = self.event_due_ns
        return AT_ONCE_NS if due is None else due


class PdoService(Service):
    """All PDOs of one device. The device routes only OPERATIONAL traffic here."""

    def __init__(self, od: ObjectDictionary, node_id: int | None = None) -> None:
        super().__init__()
        self.od = od
        self.node_id = node_id if node_id is not None else od.node_id
        self._rpdo_by_id: dict[int, Rpdo] = {}
        self._tpdo_by_id: dict[int, Tpdo] = {}
        self._sync_rpdos: list[Rpdo] = []
        self._sync_tpdos: list[Tpdo] = []
        self._event_tpdos: list[Tpdo] = []
        self._monitored_rpdos: list[Rpdo] = []
        #: CAN-IDs of the valid RPDOs / TPDOs (what rpdo_cob_ids()/tpdo_cob_ids() return): a new
        #: set whenever the PDOs change, never changed in place, so a dispatcher may read it as is.
        self.rpdo_ids: frozenset[int] = frozenset()
        self.tpdo_ids: frozenset[int] = frozenset()
        #: Called after the CAN-IDs in use may have changed (a device's acceptance filter follows them).
        self.dispatch_listeners: list[Callable[[], None]] = []
        #: False: the synchronous TPDOs are not built at a SYNC. A device behind an EtherCAT ESC
        #: (fieldbus.ethercat.node_host) has its process data carried in the ESC's image, which
        #: packs the mapped objects itself; its PDO frames would only be dropped.
        self.sync_tpdo_frames = True
        self.rpdos: dict[int, Rpdo] = {}
        self.tpdos: dict[int, Tpdo] = {}
        for number in range(1, PDO_COUNT_MAX + 1):
            if RPDO_COMMUNICATION + number - 1 in od and RPDO_MAPPING + number - 1 in od:
                self.rpdos[number] = Rpdo(self, number)
            if TPDO_COMMUNICATION + number - 1 in od and TPDO_MAPPING + number - 1 in od:
                self.tpdos[number] = Tpdo(self, number)
        self._rebuild_dispatch()

    # --- configuration ------------------------------------------------------------
    def reset(self, now_ns: int) -> None:
        """Re-read every record and restart timers (NMT entering/leaving OPERATIONAL, after a reset)."""
        for pdo in (*self.rpdos.values(), *self.tpdos.values()):
            pdo.load(now_ns)
        self._rebuild_dispatch()

    def _rebuild_dispatch(self) -> None:
        rx: dict[int, Rpdo] = {}
        for pdo in self.rpdos.values():
            if pdo.valid:
                rx.setdefault(pdo.can_id, pdo)
        self._rpdo_by_id = rx
        self.rpdo_ids = frozenset(rx)
        self._tpdo_by_id = {}
        for tpdo in self.tpdos.values():
            if tpdo.valid:
                self._tpdo_by_id.setdefault(tpdo.can_id, tpdo)
        self.tpdo_ids = frozenset(self._tpdo_by_id)
        valid_rx = [p for p in self.rpdos.values() if p.valid]
        valid_tx = [p for p in self.tpdos.values() if p.valid]
        self._sync_rpdos = [p for p in valid_rx if p.synchronous]
        self._monitored_rpdos = [p for p in valid_rx if p.timeout_ns > 0]
        self._sync_tpdos = [p for p in valid_tx if p.transmission_type <= 240
                            or p.transmission_type == TransmissionType.RTR_SYNC]
        self._event_tpdos = [p for p in valid_tx if is_event_driven(p.transmission_type)]
        # (Service.has_deadline) only event-driven TPDOs and monitored RPDOs are timed; with
        # none, process() has nothing to do.
        self.has_deadline = bool(self._event_tpdos or self._monitored_rpdos)
        for listener in self.dispatch_listeners:
            listener()

    def rpdo_cob_ids(self) -> frozenset[int]:
        """CAN-IDs of the valid RPDOs, for the device's dispatch."""
        return self.rpdo_ids

    def tpdo_cob_ids(self) -> frozenset[int]:
        """CAN-IDs of the valid TPDOs (a remote frame there asks for an RTR-only TPDO)."""
        return self.tpdo_ids

    def on_rpdo(self, number: int, callback: RpdoCallback) -> None:
        """Call ``callback(pdo_number, now_ns)`` whenever RPDO ``number``'s data took effect."""
        if number not in self.rpdos:
            raise ValueError(f"RPDO{number} is not in the dictionary (0x{RPDO_COMMUNICATION + number - 1:04X})")
        self.rpdos[number].callbacks.append(callback)

    # --- traffic --------------------------------------------------------------------
    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if msg.is_extended_id or msg.is_error_frame:
            return []
        cob = msg.arbitration_id
        if msg.is_remote_frame:
            tpdo = self._tpdo_by_id.get(cob)
            if tpdo is not None:
                reply = tpdo.on_rtr(now_ns)
                if reply is not None:
                    return [reply]
            return []
        rpdo = self._rpdo_by_id.get(cob)
        if rpdo is not None:
            rpdo.receive(msg.data, now_ns)
        return []

    def on_sync(self, counter: int | None, now_ns: int) -> list[can.Message]:
        """Apply the buffered synchronous RPDOs, then send the synchronous TPDOs due at this SYNC."""
        for rpdo in self._sync_rpdos:
            rpdo.on_sync(now_ns)
        if not self.sync_tpdo_frames:
            return []
        out: list[can.Message] = []
        for tpdo in self._sync_tpdos:
            tpdo.on_sync(counter, now_ns, out)
        return out

    def trigger_tpdo(self, number: int) -> None:
        """An application event for TPDO ``number`` (sent by ``process``, or at the next SYNC for type 0)."""
        try:
            self.tpdos[number].trigger()
        except KeyError:
            raise ValueError(f"TPDO{number} is not in the dictionary") from None

    def process(self, now_ns: int) -> list[can.Message]:
        out: list[can.Message] = []
        for tpdo in self._event_tpdos:
            tpdo.process(now_ns, out)
        for rpdo in self._monitored_rpdos:
            rpdo.check_deadline(now_ns)
        return out

    def next_deadline_ns(self) -> int | None:
        """The earliest deadline of a timed PDO (one in the past: due at once)."""
        best: int | None = None
        for tpdo in self._event_tpdos:
            d = tpdo.next_deadline_ns()
            if d is not None and (best is None or d < best):
                best = d
        for rpdo in self._monitored_rpdos:
            d = rpdo.deadline_ns
            if d is not None and not rpdo.timed_out and (best is None or d < best):
                best = d
        return best

    def pdos(self) -> Iterable[_Pdo]:
        yield from self.rpdos.values()
        yield from self.tpdos.values()

    def detach(self) -> None:
        """Remove this service's change hooks from the dictionary (a replaced service)."""
        for pdo in self.pdos():
            pdo.detach()
