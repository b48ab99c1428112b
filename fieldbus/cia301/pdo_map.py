"""PDO mapping: the mapping entries, their rules, and the compiled pack/unpack (CiA 301, 7.2.2.4, 7.5.2.36).

A mapping entry is the UNSIGNED32 ``index << 16 | subindex << 8 | bit_length``
held in 0x1600.. (RPDO) and 0x1A00.. (TPDO). :func:`check_entry` applies the
rules an SDO write of one entry must pass, :func:`compile_map` turns the list
of entries into a :class:`PdoMap` that packs or unpacks a whole PDO payload.

The map is compiled once, when the mapping record changes, so the per-frame
cost is one ``struct`` call when every object is byte-aligned (the usual case)
and a shift-and-mask per object otherwise (e.g. a BOOLEAN mapped as 1 bit).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import DataType, ObjectDictionary, Variable

#: A CAN classic frame carries at most 8 bytes (CiA 301, 7.2.2.1).
PDO_MAX_BITS = 64
#: Mapping entries per PDO in this implementation (sub-indices 1..8 of 0x1600../0x1A00..).
MAX_MAPPED_OBJECTS = 8
#: The standard's value range of mapping sub-index 0 (CiA 301, 7.5.2.36: 0 disabled, 1..64).
MAPPING_SUB0_MAX = 64

#: Data-type indices that may be mapped as dummies into an RPDO (CiA 301, 7.4.7.1).
DUMMY_INDICES = range(0x0001, 0x0008)

# struct codes for the byte-aligned fast path; '?' keeps a BOOLEAN a bool both ways.
_STRUCT_CODE: dict[DataType, str] = {
    DataType.BOOLEAN: "?",
    DataType.INTEGER8: "b",
    DataType.INTEGER16: "h",
    DataType.INTEGER32: "i",
    DataType.INTEGER64: "q",
    DataType.UNSIGNED8: "B",
    DataType.UNSIGNED16: "H",
    DataType.UNSIGNED32: "I",
    DataType.UNSIGNED64: "Q",
    DataType.REAL32: "f",
    DataType.REAL64: "d",
}


def mapping_entry(index: int, subindex: int, bit_length: int) -> int:
    """The UNSIGNED32 mapping value of one object."""
    return (index & 0xFFFF) << 16 | (subindex & 0xFF) << 8 | (bit_length & 0xFF)


def split_entry(value: int) -> tuple[int, int, int]:
    """(index, subindex, bit length) of a mapping value."""
    return (value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF


@dataclass(frozen=True)
class MappedObject:
    """One object of a PDO: where it sits in the payload, in bits."""

    index: int
    subindex: int
    bit_length: int
    bit_offset: int
    data_type: DataType
    #: None for a dummy entry (an RPDO gap that is received and dropped).
    variable: Variable | None


def _natural_bits(dt: DataType) -> int | None:
    size = dt.size
    return None if size is None or dt not in _STRUCT_CODE else 8 * size


def _length_fits(dt: DataType, bits: int) -> bool:
    # The mapped length is the object's own length; a BOOLEAN may also be packed as one bit.
    return bits == _natural_bits(dt) or (dt is DataType.BOOLEAN and bits == 1)


def check_entry(od: ObjectDictionary, value: int, *, rpdo: bool) -> tuple[DataType, Variable | None, int]:
    """Check one mapping value; returns (data type, variable or None for a dummy, bit length).

    Raises SdoAbortError with the CiA 301 code (7.2.2.4 step 3): 0x06020000 if the
    object does not exist, 0x06040041 if it cannot be mapped (flag, access
    direction, length, dummy in a TPDO), 0x06040042 if it alone is longer than a PDO.
    """
    index, sub, bits = split_entry(int(value))
    where = f"0x{index:04X}:{sub:02X}/{bits} bits"
    if bits > PDO_MAX_BITS:
        raise SdoAbortError(SdoAbortCode.PDO_LENGTH_EXCEEDED, f"{where} is longer than a PDO")
    if index in DUMMY_INDICES and sub == 0:
        dt = DataType(index)
        if not rpdo:
            raise SdoAbortError(SdoAbortCode.OBJECT_NOT_MAPPABLE, f"{where}: dummy mapping is for RPDOs")
        if not _length_fits(dt, bits):
            raise SdoAbortError(SdoAbortCode.OBJECT_NOT_MAPPABLE, f"{where}: {dt.name} has another length")
        return dt, None, bits
    # CiA 301 names only 0x06020000 for an application object that does not exist,
    # so a missing sub-index gets it too (CANopenNode answers 0x06090011 there).
    if index not in od or sub not in od[index]:
        raise SdoAbortError(SdoAbortCode.OBJECT_DOES_NOT_EXIST, f"{where} is not in the dictionary")
    var = od[index][sub]
    if not var.pdo_mappable:
        raise SdoAbortError(SdoAbortCode.OBJECT_NOT_MAPPABLE, f"{var.ref()} is not PDO-mappable")
    if rpdo and not var.access.writable:
        raise SdoAbortError(SdoAbortCode.OBJECT_NOT_MAPPABLE, f"{var.ref()} is not writable (RPDO)")
    if not rpdo and not var.access.readable:
        raise SdoAbortError(SdoAbortCode.OBJECT_NOT_MAPPABLE, f"{var.ref()} is not readable (TPDO)")
    if not _length_fits(var.data_type, bits):
        raise SdoAbortError(
            SdoAbortCode.OBJECT_NOT_MAPPABLE, f"{var.ref()} is {var.data_type.name}, not {bits} bits"
        )
    return var.data_type, var, bits


def compile_map(od: ObjectDictionary, entries: Sequence[int], *, rpdo: bool) -> PdoMap:
    """The compiled map of the first ``len(entries)`` mapping values (the step 4 check).

    Raises SdoAbortError: entry rules as :func:`check_entry`; total length over
    64 bits, or more entries than this device holds, is 0x06040042 (its text:
    "number and length of the objects to be mapped would exceed the PDO length").
    """
    if len(entries) > MAX_MAPPED_OBJECTS:
        raise SdoAbortError(
            SdoAbortCode.PDO_LENGTH_EXCEEDED, f"{len(entries)} objects; at most {MAX_MAPPED_OBJECTS}"
        )
    objects: list[MappedObject] = []
    offset = 0
    for value in entries:
        dt, var, bits = check_entry(od, value, rpdo=rpdo)
        index, sub, _ = split_entry(int(value))
        objects.append(MappedObject(index, sub, bits, offset, dt, var))
        offset += bits
        if offset > PDO_MAX_BITS:
            raise SdoAbortError(SdoAbortCode.PDO_LENGTH_EXCEEDED, f"mapping is {offset} bits, over 64")
    return PdoMap(objects)


def _coerce(dt: DataType) -> Callable[[Any], Any]:
    if dt is DataType.BOOLEAN:
        return bool
    if dt.is_float:
        return float
    return int


class PdoMap:
    """A compiled mapping: packs the mapped variables into a payload, unpacks a payload into values."""

    def __init__(self, objects: Sequence[MappedObject] = ()) -> None:
        self.objects: tuple[MappedObject, ...] = tuple(objects)
        self.bit_length = sum(o.bit_length for o in self.objects)
        self.byte_length = (self.bit_length + 7) // 8
        #: The mapped variables in payload order (dummies left out).
        self.variables: tuple[Variable, ...] = tuple(
            o.variable for o in self.objects if o.variable is not None
        )
        self._coercers = tuple(_coerce(o.data_type) for o in self.objects if o.variable is not None)
        self._struct: struct.Struct | None = None
        if all(o.bit_length % 8 == 0 for o in self.objects):
            codes = "".join(
                _STRUCT_CODE[o.data_type] if o.variable is not None else f"{o.bit_length // 8}x"
                for o in self.objects
            )
            self._struct = struct.Struct("<" + codes)

    @property
    def byte_aligned(self) -> bool:
        return self._struct is not None

    def entries(self) -> list[int]:
        return [mapping_entry(o.index, o.subindex, o.bit_length) for o in self.objects]

    # --- TPDO side ------------------------------------------------------------
    def pack(self) -> bytes:
        """The payload from the variables' current values (``Variable.get``, so read hooks run)."""
        # Variable.get, inline (a TPDO is packed every cycle)
        values = [v.value if v.read_hook is None else v.read_hook(v) for v in self.variables]
        if self._struct is not None:
            try:
                return self._struct.pack(*values)
            except struct.error:
                # An application hook returned e.g. a float for an integer object.
                values = self._coerced(values)
                return self._struct.pack(*values)
        return self._pack_bits(values)

    def _coerced(self, values: list[Any]) -> list[Any]:
        try:
            return [c(v) for c, v in zip(self._coercers, values, strict=True)]
        except (TypeError, ValueError) as err:
            raise ValueError(f"a mapped value cannot be packed: {err}") from err

    def _pack_bits(self, values: list[Any]) -> bytes:
        acc = 0
        it = iter(values)
        for o in self.objects:
            if o.variable is None:
                continue
            raw = int.from_bytes(o.variable.encode(next(it)), "little")
            acc |= (raw & ((1 << o.bit_length) - 1)) << o.bit_offset
        return acc.to_bytes(self.byte_length, "little")

    # --- RPDO side ------------------------------------------------------------
    def unpack(self, data: bytes | bytearray) -> tuple[Any, ...]:
        """Values for :attr:`variables` from a payload of at least :attr:`byte_length` bytes."""
        if self._struct is not None:
            return self._struct.unpack_from(data)
        acc = int.from_bytes(bytes(data[: self.byte_length]), "little")
        out: list[Any] = []
        for o in self.objects:
            if o.variable is None:
                continue
            raw = (acc >> o.bit_offset) & ((1 << o.bit_length) - 1)
            if o.data_type is DataType.BOOLEAN:
                out.append(bool(raw))
                continue
            size = o.data_type.size or 0
            out.append(o.variable.decode(raw.to_bytes(size, "little")))
        return tuple(out)
