"""The CANopen object dictionary (CiA 301, 7.4).

Entries are typed (the CiA 301 static data types), carry an access type,
optional limits, a default, and a PDO-mappable flag. Values are held as Python
values (int, float, bool, str, bytes) in SI-free raw CiA units; the encoding to
and from the little-endian bytes the bus carries lives here so that the SDO
server, the PDOs and the EDS reader agree on it.

Errors the bus can cause are :class:`SdoAbortError` with the CiA 301 code, so
the SDO server answers them; errors a programmer causes are ``ValueError``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError


class DataType(IntEnum):
    """CiA 301 static data types (table 44), by their object index."""

    BOOLEAN = 0x0001
    INTEGER8 = 0x0002
    INTEGER16 = 0x0003
    INTEGER32 = 0x0004
    UNSIGNED8 = 0x0005
    UNSIGNED16 = 0x0006
    UNSIGNED32 = 0x0007
    REAL32 = 0x0008
    VISIBLE_STRING = 0x0009
    OCTET_STRING = 0x000A
    UNICODE_STRING = 0x000B
    DOMAIN = 0x000F
    REAL64 = 0x0011
    INTEGER64 = 0x0015
    UNSIGNED64 = 0x001B

    @property
    def struct_format(self) -> str | None:
        return _STRUCT.get(self)

    @property
    def size(self) -> int | None:
        """Encoded size in bytes, or None for variable-length types."""
        fmt = _STRUCT.get(self)
        return None if fmt is None else struct.calcsize(fmt)

    @property
    def is_integer(self) -> bool:
        return self in _INT_RANGE

    @property
    def is_float(self) -> bool:
        return self in (DataType.REAL32, DataType.REAL64)

    @property
    def is_variable_length(self) -> bool:
        return self.size is None

    @property
    def range(self) -> tuple[int, int] | None:
        return _INT_RANGE.get(self)


_STRUCT: dict[DataType, str] = {
    DataType.BOOLEAN: "<B",
    DataType.INTEGER8: "<b",
    DataType.INTEGER16: "<h",
    DataType.INTEGER32: "<i",
    DataType.INTEGER64: "<q",
    DataType.UNSIGNED8: "<B",
    DataType.UNSIGNED16: "<H",
    DataType.UNSIGNED32: "<I",
    DataType.UNSIGNED64: "<Q",
    DataType.REAL32: "<f",
    DataType.REAL64: "<d",
}

_INT_RANGE: dict[DataType, tuple[int, int]] = {
    DataType.BOOLEAN: (0, 1),
    DataType.INTEGER8: (-(2**7), 2**7 - 1),
    DataType.INTEGER16: (-(2**15), 2**15 - 1),
    DataType.INTEGER32: (-(2**31), 2**31 - 1),
    DataType.INTEGER64: (-(2**63), 2**63 - 1),
    DataType.UNSIGNED8: (0, 2**8 - 1),
    DataType.UNSIGNED16: (0, 2**16 - 1),
    DataType.UNSIGNED32: (0, 2**32 - 1),
    DataType.UNSIGNED64: (0, 2**64 - 1),
}


class AccessType(StrEnum):
    """Access types as CiA 306 spells them in an EDS."""

    RO = "ro"
    WO = "wo"
    RW = "rw"
    RWR = "rwr"  # rw, mapped in TPDOs
    RWW = "rww"  # rw, mapped in RPDOs
    CONST = "const"

    @property
    def readable(self) -> bool:
        return self is not AccessType.WO

    @property
    def writable(self) -> bool:
        return self in (AccessType.WO, AccessType.RW, AccessType.RWR, AccessType.RWW)


class ObjectType(IntEnum):
    """Object codes (CiA 301, table 42; CiA 306 ObjectType)."""

    NULL = 0x0
    DOMAIN = 0x2
    DEFTYPE = 0x5
    DEFSTRUCT = 0x6
    VAR = 0x7
    ARRAY = 0x8
    RECORD = 0x9


Value = int | float | bool | str | bytes

WriteHook = Callable[["Variable", Any], None]
ChangeHook = Callable[["Variable"], None]
ReadHook = Callable[["Variable"], Any]


@dataclass(eq=False)
class Variable:
    """One addressable value: an index and sub-index with a type."""

    index: int
    subindex: int
    name: str
    data_type: DataType
    access: AccessType = AccessType.RW
    default: Value = 0
    low_limit: int | float | None = None
    high_limit: int | float | None = None
    pdo_mappable: bool = False
    #: The default is ``default + node ID`` (an EDS ``$NODEID+...`` default).
    node_id_relative: bool = False
    unit: str = ""
    description: str = ""
    value: Any = field(default=None)
    #: Called with the new value before it is stored; may raise SdoAbortError to refuse it.
    write_hooks: list[WriteHook] = field(default_factory=list, repr=False)
    #: Called after a value has been stored.
    change_hooks: list[ChangeHook] = field(default_factory=list, repr=False)
    #: If set, supplies the value on every read (a live process value).
    read_hook: ReadHook | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.data_type = DataType(self.data_type)
        self.access = AccessType(self.access)
        if self.value is None:
            self.value = self.default

    # --- encoding -----------------------------------------------------------
    @property
    def size(self) -> int | None:
        return self.data_type.size

    @property
    def bit_length(self) -> int:
        """Length as mapped into a PDO (CiA 301, 7.4.7.1): 8 x size; BOOLEAN maps as 8 bits here."""
        size = self.size
        if size is None:
            raw = self.encode(self.get())
            return 8 * len(raw)
        return 8 * size

    def encode(self, value: Any) -> bytes:
        dt = self.data_type
        fmt = dt.struct_format
        if fmt is not None:
            if dt.is_float:
                return struct.pack(fmt, float(value))
            return struct.pack(fmt, int(value))
        if dt is DataType.VISIBLE_STRING:
            return str(value).encode("latin-1")
        if dt is DataType.UNICODE_STRING:
            return str(value).encode("utf-16-le")
        return bytes(value)

    def decode(self, data: bytes) -> Any:
        """Bytes from the bus to a value; a wrong length is an SDO abort (0x0607001x)."""
        dt = self.data_type
        fmt = dt.struct_format
        if fmt is not None:
            size = struct.calcsize(fmt)
            if len(data) != size:
                if len(data) > size:
                    raise SdoAbortError(SdoAbortCode.LENGTH_TOO_HIGH, f"{self.ref()} takes {size} bytes")
                raise SdoAbortError(SdoAbortCode.LENGTH_TOO_LOW, f"{self.ref()} takes {size} bytes")
            (v,) = struct.unpack(fmt, data)
            if dt is DataType.BOOLEAN:
                if v > 1:
                    raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{self.ref()} is BOOLEAN: 0 or 1")
                return bool(v)
            return v
        if dt is DataType.VISIBLE_STRING:
            return data.decode("latin-1")
        if dt is DataType.UNICODE_STRING:
            if len(data) % 2:
                raise SdoAbortError(SdoAbortCode.LENGTH_MISMATCH, f"{self.ref()} holds UTF-16 units")
            return data.decode("utf-16-le")
        return bytes(data)

    # --- checks -------------------------------------------------------------
    def check_value(self, value: Any) -> None:
        """Range check against the type and the limits (0x06090030/31/32)."""
        dt = self.data_type
        if dt is DataType.BOOLEAN:
            if int(value) not in (0, 1):
                raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{self.ref()} is BOOLEAN")
            return
        # The module tables directly, not the DataType properties: every RPDO value passes here.
        int_range = _INT_RANGE.get(dt)
        if int_range is not None:
            lo, hi = int_range
            if not lo <= int(value) <= hi:
                raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{value} does not fit {dt.name}")
        elif dt is DataType.REAL32 or dt is DataType.REAL64:
            if isinstance(value, float) and math.isnan(value):
                return
        else:
            return
        if self.high_limit is not None and value > self.high_limit:
            raise SdoAbortError(SdoAbortCode.VALUE_TOO_HIGH, f"{self.ref()} max is {self.high_limit}")
        if self.low_limit is not None and value < self.low_limit:
            raise SdoAbortError(SdoAbortCode.VALUE_TOO_LOW, f"{self.ref()} min is {self.low_limit}")

    # --- access -------------------------------------------------------------
    def get(self) -> Any:
        """The current value, as the application sees it (no access check)."""
        if self.read_hook is not None:
            return self.read_hook(self)
        return self.value

    def set(self, value: Any, *, check: bool = True) -> None:
        """Store a value as the application does (no access-type check, hooks run)."""
        if check:
            self.check_value(value)
        for hook in self.write_hooks:
            hook(self, value)
        self.value = value
        for on_change in self.change_hooks:
            on_change(self)

    def read_bytes(self) -> bytes:
        """An SDO upload: access-checked and encoded."""
        if not self.access.readable:
            raise SdoAbortError(SdoAbortCode.READ_OF_WRITE_ONLY, self.ref())
        return self.encode(self.get())

    def write_bytes(self, data: bytes) -> None:
        """An SDO download or RPDO: access, length and range checked, then hooks, then stored."""
        if not self.access.writable:
            raise SdoAbortError(SdoAbortCode.WRITE_OF_READ_ONLY, self.ref())
        value = self.decode(bytes(data))
        self.set(value)

    def reset(self, node_id: int | None = None) -> None:
        """Back to the default (node-relative defaults need the node ID)."""
        v = self.default
        if self.node_id_relative and node_id is not None:
            v = int(v) + node_id
        self.value = v

    def ref(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X} {self.name}"


@dataclass(eq=False)
class ObjectEntry:
    """A dictionary entry: one VAR, or an ARRAY/RECORD of sub-entries."""

    index: int
    name: str
    object_type: ObjectType = ObjectType.VAR
    subs: dict[int, Variable] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        self.object_type = ObjectType(self.object_type)

    def __getitem__(self, subindex: int) -> Variable:
        try:
            return self.subs[subindex]
        except KeyError:
            raise SdoAbortError(
                SdoAbortCode.SUBINDEX_DOES_NOT_EXIST, f"0x{self.index:04X}:{subindex:02X}"
            ) from None

    def __contains__(self, subindex: int) -> bool:
        return subindex in self.subs

    def __iter__(self) -> Iterator[Variable]:
        return iter(self.subs[k] for k in sorted(self.subs))

    def add(self, var: Variable) -> Variable:
        if var.index != self.index:
            raise ValueError(f"{var.ref()} does not belong to 0x{self.index:04X}")
        if var.subindex in self.subs:
            raise ValueError(f"{var.ref()} is defined twice")
        self.subs[var.subindex] = var
        return var

    @property
    def variable(self) -> Variable:
        """The value of a VAR entry (sub-index 0)."""
        return self.subs[0]


class ObjectDictionary:
    """All entries of one device, by index."""

    def __init__(self, node_id: int | None = None) -> None:
        self.node_id = node_id
        self.entries: dict[int, ObjectEntry] = {}
        #: CiA 306 [DeviceInfo] keys (VendorName, ProductName, ...), kept for EDS export.
        self.device_info: dict[str, str] = {}
        self.comments: list[str] = []

    # --- building -----------------------------------------------------------
    def add_entry(self, entry: ObjectEntry) -> ObjectEntry:
        if entry.index in self.entries:
            raise ValueError(f"object 0x{entry.index:04X} is defined twice")
        self.entries[entry.index] = entry
        return entry

    def add_variable(self, index: int, name: str, data_type: DataType, **kw: Any) -> Variable:
        """A VAR object at sub-index 0."""
        entry = self.add_entry(ObjectEntry(index, name, ObjectType.VAR))
        var = Variable(index, 0, name, data_type, **kw)
        entry.add(var)
        if self.node_id is not None:
            var.reset(self.node_id)
        return var

    def add_record(self, index: int, name: str, object_type: ObjectType = ObjectType.RECORD) -> ObjectEntry:
        """A RECORD or ARRAY; add sub-index 0 and the rest with :meth:`add_sub`."""
        return self.add_entry(ObjectEntry(index, name, object_type))

    def add_array(
        self,
        index: int,
        name: str,
        data_type: DataType,
        length: int,
        *,
        sub0_access: AccessType = AccessType.RO,
        **kw: Any,
    ) -> ObjectEntry:
        """An ARRAY with sub-index 0 = number of entries and ``length`` elements of one type."""
        entry = self.add_record(index, name, ObjectType.ARRAY)
        self.add_sub(index, 0, "Highest sub-index supported", DataType.UNSIGNED8,
                     access=sub0_access, default=length)
        for sub in range(1, length + 1):
            self.add_sub(index, sub, f"{name} {sub}", data_type, **kw)
        return entry

    def add_sub(self, index: int, subindex: int, name: str, data_type: DataType, **kw: Any) -> Variable:
        var = Variable(index, subindex, name, data_type, **kw)
        self.entries[index].add(var)
        if self.node_id is not None:
            var.reset(self.node_id)
        return var

    # --- lookup -------------------------------------------------------------
    def __contains__(self, index: int) -> bool:
        return index in self.entries

    def __getitem__(self, index: int) -> ObjectEntry:
        try:
            return self.entries[index]
        except KeyError:
            raise SdoAbortError(SdoAbortCode.OBJECT_DOES_NOT_EXIST, f"0x{index:04X}") from None

    def __iter__(self) -> Iterator[ObjectEntry]:
        return iter(self.entries[k] for k in sorted(self.entries))

    def find(self, index: int, subindex: int = 0) -> Variable:
        """The variable at index:sub, or the SDO abort that names what is missing."""
        # Plain dict lookups first: services and drives call this per frame and per cycle.
        entry = self.entries.get(index)
        if entry is not None:
            var = entry.subs.get(subindex)
            if var is not None:
                return var
        return self[index][subindex]

    def get(self, index: int, subindex: int = 0) -> Any:
        return self.find(index, subindex).get()

    def set(self, index: int, subindex: int, value: Any) -> None:
        self.find(index, subindex).set(value)

    def variables(self) -> Iterator[Variable]:
        for entry in self:
            yield from entry

    # --- lifecycle ----------------------------------------------------------
    def reset(self, lo: int = 0x0000, hi: int = 0xFFFF) -> None:
        """Restore defaults of every entry in [lo, hi] (NMT reset node / reset communication).

        The change hooks of every variable whose value changed run afterwards, once the
        whole range is restored, so a service that follows its objects by hooks sees a
        consistent dictionary (write hooks do not run: defaults are valid by definition).
        """
        changed: list[Variable] = []
        for entry in self.entries.values():
            if lo <= entry.index <= hi:
                for var in entry.subs.values():
                    before = var.value
                    var.reset(self.node_id)
                    if var.change_hooks and var.value != before:
                        changed.append(var)
        for var in changed:
            for hook in var.change_hooks:
                hook(var)

    def set_node_id(self, node_id: int) -> None:
        """Re-apply node-relative defaults for a new node ID (values of other entries are kept)."""
        self.node_id = node_id
        for var in self.variables():
            if var.node_id_relative:
                var.reset(node_id)

    def reset_communication(self) -> None:
        """CiA 301 7.3.2.2.1: reset communication restores 0x1000..0x1FFF."""
        self.reset(0x1000, 0x1FFF)

    def reset_application(self) -> None:
        """Reset node restores the manufacturer (0x2000..0x5FFF) and profile (0x6000..0x9FFF) areas too."""
        self.reset(0x2000, 0x9FFF)
