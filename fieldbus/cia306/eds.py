"""CiA 306 electronic data sheets (EDS): export an ObjectDictionary and import one back.

The writer produces the sections CiA 306 (v1.3, clause 4) asks for:
``[FileInfo]``, ``[DeviceInfo]``, ``[DummyUsage]``, ``[Comments]``, the three
object lists ``[MandatoryObjects]`` / ``[OptionalObjects]`` /
``[ManufacturerObjects]``, one ``[XXXX]`` section per object and one
``[XXXXsubN]`` section per sub-index of an ARRAY or RECORD. A node-relative
default (``Variable.node_id_relative``) is written as ``$NODEID+0x180``.

Two keys beyond CiA 306 carry what the standard has no place for: ``Unit``
and ``Description``. The ``canopen`` package reads the same two keys, and
tools that do not know them skip them.

The reader accepts what other tools write: numbers in decimal, hex (``0x``)
or octal (a leading ``0``, as CiA 306 defines it); signed values written as
two's-complement hex (``LowLimit=0x80000000`` for an INTEGER32);
``$NODEID+X``, ``X+$NODEID`` and bare ``$NODEID``; ``;`` comment lines and
trailing ``;`` comments on numeric keys; case-insensitive section and key
names; ``CompactSubObj`` arrays with their ``[XXXXName]`` / ``[XXXXValue]``
sections. Any error names the section and the key.

The INI parser is hand-written rather than ``configparser`` so that an error
can name its line, so that duplicate sections and keys are errors and not
silent overrides, and so that a ``;`` inside a VISIBLE_STRING default is kept
while a trailing ``; comment`` on a number is dropped.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from fieldbus.cia301.od import (
    AccessType,
    DataType,
    ObjectDictionary,
    ObjectEntry,
    ObjectType,
    Value,
    Variable,
)

__all__ = ["EDS_FIELDS", "eds_from_text", "eds_text", "export_eds", "import_eds", "variables_equal"]

#: CiA 306 4.6.2: objects every device has.
MANDATORY_INDICES = frozenset({0x1000, 0x1001, 0x1018})
#: CiA 301 7.4.1: the manufacturer-specific profile area.
MANUFACTURER_RANGE = range(0x2000, 0x6000)
RPDO_COMMUNICATION_RANGE = range(0x1400, 0x1600)
TPDO_COMMUNICATION_RANGE = range(0x1800, 0x1A00)

_BAUD_RATES_KBIT = (10, 20, 50, 125, 250, 500, 800, 1000)

_STRING_TYPES = (DataType.VISIBLE_STRING, DataType.UNICODE_STRING)
_BYTE_TYPES = (DataType.OCTET_STRING, DataType.DOMAIN)
_SUB_OBJECT_TYPES = (ObjectType.ARRAY, ObjectType.RECORD, ObjectType.DEFSTRUCT)

_INDEX_SECTION = re.compile(r"^[0-9a-f]{4}$")
_SUB_SECTION = re.compile(r"^([0-9a-f]{4})sub([0-9a-f]{1,2})$")
_NODEID_FIRST = re.compile(r"^\$NODEID(?:\+(.+))?$")
_NODEID_LAST = re.compile(r"^(.+)\+\$NODEID$")


# --------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------


def export_eds(
    od: ObjectDictionary,
    dest: str | os.PathLike[str] | TextIO,
    *,
    file_info: dict[str, Any] | None = None,
) -> None:
    """Write ``od`` as a CiA 306 EDS to a path or an open text file."""
    if not isinstance(dest, (str, os.PathLike)):
        file_name = Path(getattr(dest, "name", "servonet.eds")).name
        dest.write(eds_text(od, file_info=file_info, file_name=file_name))
        return
    path = Path(dest)
    path.write_text(eds_text(od, file_info=file_info, file_name=path.name), encoding="utf-8")


def eds_text(
    od: ObjectDictionary,
    *,
    file_info: dict[str, Any] | None = None,
    file_name: str = "servonet.eds",
) -> str:
    """The EDS of ``od`` as text.

    No dates are written unless ``file_info`` gives them (``CreationDate`` ...),
    so exporting the same dictionary twice gives the same file.
    """
    w = _Writer()

    info: dict[str, Any] = {
        "FileName": file_name,
        "FileVersion": 1,
        "FileRevision": 0,
        "EDSVersion": "4.0",
        "Description": od.device_info.get("ProductName", "servonet device"),
        "CreatedBy": "servonet",
    }
    info.update(file_info or {})
    w.section("FileInfo", info.items())

    w.section("DeviceInfo", _device_info(od).items())

    w.section("DummyUsage", [(f"Dummy{i:04X}", int(i in od)) for i in range(1, 8)])

    lines = [line for comment in od.comments for line in str(comment).splitlines()]
    w.section("Comments", [("Lines", len(lines))] + [(f"Line{i}", s) for i, s in enumerate(lines, 1)])

    entries = list(od)
    mandatory = [e for e in entries if e.index in MANDATORY_INDICES]
    manufacturer = [e for e in entries if e.index in MANUFACTURER_RANGE]
    optional = [e for e in entries if e not in mandatory and e not in manufacturer]
    for list_name, group in (
        ("MandatoryObjects", mandatory),
        ("OptionalObjects", optional),
        ("ManufacturerObjects", manufacturer),
    ):
        w.section(
            list_name,
            [("SupportedObjects", len(group))] + [(str(i), f"0x{e.index:04X}") for i, e in enumerate(group, 1)],
        )
        for entry in group:
            _write_entry(w, entry)
    return w.text()


def _device_info(od: ObjectDictionary) -> dict[str, Any]:
    info: dict[str, Any] = {
        "VendorName": "servonet",
        "VendorNumber": "0x00000000",
        "ProductName": "servonet device",
        "ProductNumber": "0x00000000",
        "RevisionNumber": "0x00000000",
        "OrderCode": "",
    }
    info.update({f"BaudRate_{rate}": 1 for rate in _BAUD_RATES_KBIT})
    info.update(
        {
            "SimpleBootUpMaster": 0,
            "SimpleBootUpSlave": 1,
            "Granularity": 8,
            "DynamicChannelsSupported": 0,
            "GroupMessaging": 0,
            "NrOfRXPDO": 0,
            "NrOfTXPDO": 0,
            "LSS_Supported": 0,
        }
    )
    info.update(od.device_info)
    # The PDO counts describe the dictionary itself, so they are computed, never taken on trust.
    info["NrOfRXPDO"] = sum(1 for i in od.entries if i in RPDO_COMMUNICATION_RANGE)
    info["NrOfTXPDO"] = sum(1 for i in od.entries if i in TPDO_COMMUNICATION_RANGE)
    return info


def _write_entry(w: _Writer, entry: ObjectEntry) -> None:
    section = f"{entry.index:04X}"
    if entry.object_type in _SUB_OBJECT_TYPES:
        keys: list[tuple[str, Any]] = [
            ("ParameterName", _one_line(entry.name, section, "ParameterName")),
            ("ObjectType", f"0x{int(entry.object_type):X}"),
            ("SubNumber", f"0x{len(entry.subs):X}"),
        ]
        if entry.description:
            keys.append(("Description", _escape(entry.description)))
        w.section(section, keys)
        for var in entry:
            _write_variable(w, f"{section}sub{var.subindex:X}", var, ObjectType.VAR)
        return
    if set(entry.subs) != {0}:
        raise ValueError(
            f"object 0x{entry.index:04X} {entry.name!r} is a {entry.object_type.name} "
            f"but has sub-indices {sorted(entry.subs)}; only ARRAY/RECORD have sub-objects"
        )
    var = entry.variable
    _write_variable(w, section, var, entry.object_type, name=entry.name, entry_description=entry.description)


def _write_variable(
    w: _Writer,
    section: str,
    var: Variable,
    object_type: ObjectType,
    *,
    name: str | None = None,
    entry_description: str = "",
) -> None:
    dt = var.data_type
    keys: list[tuple[str, Any]] = [
        ("ParameterName", _one_line(var.name if name is None else name, section, "ParameterName")),
        ("ObjectType", f"0x{int(object_type):X}"),
        ("DataType", f"0x{int(dt):04X}"),
        ("AccessType", var.access.value),
        ("DefaultValue", _format_default(var, section)),
        ("PDOMapping", int(bool(var.pdo_mappable))),
    ]
    for key, limit in (("LowLimit", var.low_limit), ("HighLimit", var.high_limit)):
        if limit is not None:
            if not (dt.is_integer or dt.is_float):
                raise ValueError(f"[{section}] {key}: {var.ref()} of type {dt.name} cannot have limits")
            keys.append((key, _format_number(dt, limit, section, key)))
    if var.unit:
        keys.append(("Unit", _one_line(var.unit, section, "Unit")))
    description = var.description or entry_description
    if description:
        keys.append(("Description", _escape(description)))
    w.section(section, keys)


def _format_default(var: Variable, section: str) -> str:
    dt = var.data_type
    value = var.default
    if var.node_id_relative:
        if not dt.is_integer or dt is DataType.BOOLEAN:
            raise ValueError(f"[{section}] DefaultValue: {var.ref()} of type {dt.name} cannot be node-relative")
        offset = int(value)
        return "$NODEID" if offset == 0 else f"$NODEID+0x{offset:X}"
    if dt in _STRING_TYPES:
        text = str(value)
        if text != text.strip() or "\n" in text or "\r" in text or re.search(r"\s;", text):
            raise ValueError(
                f"[{section}] DefaultValue: {var.ref()} default {text!r} cannot be written in an EDS "
                "(no line breaks, no leading/trailing blanks, no ' ;')"
            )
        return text
    if dt in _BYTE_TYPES:
        return var.encode(value).hex().upper()
    return _format_number(dt, value, section, "DefaultValue")


def _int_range(dt: DataType) -> tuple[int, int]:
    rng = dt.range
    if rng is None:
        raise ValueError(f"{dt.name} is not an integer type")
    return rng


def _format_number(dt: DataType, value: Any, section: str, key: str) -> str:
    if dt.is_float:
        return repr(float(value))
    if dt is DataType.BOOLEAN:
        return str(int(bool(value)))
    if dt.is_integer:
        v = int(value)
        lo, hi = _int_range(dt)
        if not lo <= v <= hi:
            raise ValueError(f"[{section}] {key}: {v} does not fit {dt.name}")
        # Unsigned values in hex as most tools write them; signed ones in decimal, with their sign.
        return str(v) if lo < 0 else f"0x{v:X}"
    raise ValueError(f"[{section}] {key}: {dt.name} is not a number type")


def _one_line(text: str, section: str, key: str) -> str:
    if "\n" in text or "\r" in text:
        raise ValueError(f"[{section}] {key}: {text!r} must be one line")
    return text.strip()


def _escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace("\r", "").replace("\n", "\\n").strip()


def _unescape(text: str) -> str:
    return re.sub(r"\\(\\|n)", lambda m: "\n" if m.group(1) == "n" else "\\", text)


class _Writer:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def section(self, name: str, keys: Iterable[tuple[str, Any]]) -> None:
        if self.lines:
            self.lines.append("")
        self.lines.append(f"[{name}]")
        for k, v in keys:
            text = str(v)
            if "\n" in text or "\r" in text:
                raise ValueError(f"[{name}] {k}: {text!r} must be one line in an EDS")
            self.lines.append(f"{k}={text}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


# --------------------------------------------------------------------------
# Import
# --------------------------------------------------------------------------


def import_eds(source: str | os.PathLike[str] | TextIO, *, node_id: int | None = None) -> ObjectDictionary:
    """Read a CiA 306 EDS (or DCF) from a path or an open text file.

    With ``node_id``, node-relative defaults are resolved into the values (the
    defaults themselves stay relative, as the EDS says); a DCF's
    ``[DeviceComissioning] NodeID`` is used when no ``node_id`` is given.
    """
    if not isinstance(source, (str, os.PathLike)):
        text = source.read()
        origin = str(getattr(source, "name", "<eds>"))
    else:
        raw = Path(source).read_bytes()
        origin = str(source)
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError:
            text = raw.decode("latin-1")  # older tools write their ANSI code page
    return eds_from_text(text, node_id=node_id, origin=origin)


def eds_from_text(text: str, *, node_id: int | None = None, origin: str = "<eds>") -> ObjectDictionary:
    """Parse EDS text; see :func:`import_eds`."""
    return _Reader(_parse_ini(text, origin), origin).read(node_id)


@dataclass
class _Key:
    name: str  # as written
    value: str
    line: int


@dataclass
class _Section:
    name: str  # as written
    line: int
    keys: dict[str, _Key] = field(default_factory=dict)  # by lower-case key


def _parse_ini(text: str, origin: str) -> dict[str, _Section]:
    sections: dict[str, _Section] = {}
    current: _Section | None = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(";") or line.startswith("#"):
            continue
        if line.startswith("["):
            name, bracket, rest = line[1:].partition("]")
            if not bracket or rest.strip()[:1] not in ("", ";"):
                raise ValueError(f"{origin}:{lineno}: section header {line!r} is not '[name]'")
            name = name.strip()
            if name.lower() in sections:
                raise ValueError(f"{origin}:{lineno}: section [{name}] is defined twice")
            current = sections[name.lower()] = _Section(name, lineno)
            continue
        if "=" not in line:
            where = f"in [{current.name}]" if current else "before any section"
            raise ValueError(f"{origin}:{lineno}: {line!r} {where} is not 'key=value'")
        key, value = (part.strip() for part in line.split("=", 1))
        if current is None:
            raise ValueError(f"{origin}:{lineno}: key {key!r} comes before any section")
        if key.lower() in current.keys:
            raise ValueError(f"{origin}:{lineno}: [{current.name}] {key} is given twice")
        current.keys[key.lower()] = _Key(key, value, lineno)
    return sections


def _parse_int(text: str) -> int:
    """CiA 306 integer syntax: decimal, 0x hex, or octal with a leading 0."""
    t = text.replace(" ", "")
    sign = 1
    if t[:1] in "+-" and t:
        sign = -1 if t[0] == "-" else 1
        t = t[1:]
    if t[:2].lower() == "0x":
        return sign * int(t[2:], 16)
    if len(t) > 1 and t[0] == "0":
        return sign * int(t, 8)
    if not t.isdigit():
        raise ValueError(f"{text!r} is not an integer")
    return sign * int(t, 10)


class _Reader:
    def __init__(self, sections: dict[str, _Section], origin: str) -> None:
        self.sections = sections
        self.origin = origin

    # --- errors and raw access ----------------------------------------------
    def error(self, section: _Section, key: str | None, problem: str) -> ValueError:
        if key is None:
            return ValueError(f"{self.origin}:{section.line}: [{section.name}] {problem}")
        k = section.keys.get(key.lower())
        line = k.line if k else section.line
        return ValueError(f"{self.origin}:{line}: [{section.name}] {k.name if k else key}: {problem}")

    def raw(self, section: _Section, key: str, default: str | None = None) -> str:
        k = section.keys.get(key.lower())
        if k is None:
            if default is None:
                raise self.error(section, key, "is missing")
            return default
        return k.value

    def number_text(self, section: _Section, key: str, default: str | None = None) -> str:
        text = self.raw(section, key, default).split(";", 1)[0].strip()
        if not text:
            raise self.error(section, key, "is empty")
        return text

    def integer(self, section: _Section, key: str, default: str | None = None) -> int:
        text = self.number_text(section, key, default)
        try:
            return _parse_int(text)
        except ValueError:
            raise self.error(section, key, f"{text!r} is not an integer") from None

    # --- the file -------------------------------------------------------------
    def read(self, node_id: int | None) -> ObjectDictionary:
        od = ObjectDictionary()
        if "deviceinfo" in self.sections:
            od.device_info = {k.name: k.value for k in self.sections["deviceinfo"].keys.values()}
        if "comments" in self.sections:
            comments = self.sections["comments"]
            n = self.integer(comments, "Lines", "0")
            od.comments = [self.raw(comments, f"Line{i}") for i in range(1, n + 1)]
        if node_id is None and "devicecomissioning" in self.sections:
            commissioning = self.sections["devicecomissioning"]
            if "nodeid" in commissioning.keys:
                node_id = self.integer(commissioning, "NodeID")

        for index in self.object_indices():
            od.add_entry(self.read_entry(index))
        self.check_orphan_subs(od)
        if node_id is not None:
            od.set_node_id(node_id)
        self.apply_parameter_values(od, node_id)
        return od

    def object_indices(self) -> list[int]:
        listed: list[int] = []
        for list_name in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
            sec = self.sections.get(list_name.lower())
            if sec is None:
                continue
            for i in range(1, self.integer(sec, "SupportedObjects") + 1):
                index = self.integer(sec, str(i))
                if f"{index:04x}" not in self.sections:
                    raise self.error(sec, str(i), f"object 0x{index:04X} has no [{index:04X}] section")
                listed.append(index)
        # Object sections missing from the lists are still read: several tools forget to list them.
        found = [int(name, 16) for name in self.sections if _INDEX_SECTION.match(name)]
        return sorted(set(listed) | set(found))

    def read_entry(self, index: int) -> ObjectEntry:
        sec = self.sections[f"{index:04x}"]
        name = self.raw(sec, "ParameterName")
        code = self.integer(sec, "ObjectType", "0x7")  # CiA 306 4.6.3.2: a missing ObjectType means VAR
        try:
            object_type = ObjectType(code)
        except ValueError:
            raise self.error(sec, "ObjectType", f"0x{code:X} is not an object code") from None
        entry = ObjectEntry(index, name, object_type, description=_unescape(self.raw(sec, "Description", "")))
        if object_type not in _SUB_OBJECT_TYPES:
            entry.description = ""
            entry.add(self.read_variable(sec, index, 0, object_type))
            return entry
        if "compactsubobj" in sec.keys:
            self.read_compact_array(sec, entry)
            return entry
        subs = self.sub_sections(index)
        for sub in sorted(subs):
            entry.add(self.read_variable(subs[sub], index, sub, ObjectType.VAR))
        if "subnumber" in sec.keys:
            declared = self.integer(sec, "SubNumber")
            if declared != len(subs):
                raise self.error(sec, "SubNumber", f"says {declared} sub-indices, the file has {len(subs)}")
        return entry

    def sub_sections(self, index: int) -> dict[int, _Section]:
        prefix = f"{index:04x}"
        out: dict[int, _Section] = {}
        for name, sec in self.sections.items():
            m = _SUB_SECTION.match(name)
            if m and m.group(1) == prefix:
                sub = int(m.group(2), 16)
                if sub in out:
                    raise self.error(sec, None, f"sub-index {sub} is defined twice")
                out[sub] = sec
        return out

    def check_orphan_subs(self, od: ObjectDictionary) -> None:
        for name, sec in self.sections.items():
            m = _SUB_SECTION.match(name)
            if not m:
                continue
            index = int(m.group(1), 16)
            if index not in od.entries:
                raise self.error(sec, None, f"has no parent object [{index:04X}]")
            entry = od.entries[index]
            if entry.object_type not in _SUB_OBJECT_TYPES:
                raise self.error(sec, None, f"belongs to 0x{index:04X}, a {entry.object_type.name} without sub-objects")

    def read_compact_array(self, sec: _Section, entry: ObjectEntry) -> None:
        """CiA 306 4.6.3.3: an ARRAY given by one section, sub-index 0 implied."""
        n = self.integer(sec, "CompactSubObj")
        if not 1 <= n <= 254:
            raise self.error(sec, "CompactSubObj", f"{n} is outside 1..254")
        entry.add(Variable(entry.index, 0, "Highest sub-index supported", DataType.UNSIGNED8,
                           access=AccessType.RO, default=n))
        names = self.sections.get(f"{entry.index:04x}name")
        for sub in range(1, n + 1):
            var = self.read_variable(sec, entry.index, sub, ObjectType.VAR)
            var.name = f"{entry.name}{sub}"
            if names is not None and str(sub) in names.keys:
                var.name = self.raw(names, str(sub))
            entry.add(var)

    def read_variable(self, sec: _Section, index: int, sub: int, object_type: ObjectType) -> Variable:
        name = self.raw(sec, "ParameterName")
        dt_default = "0x000F" if object_type is ObjectType.DOMAIN else None
        dt_code = self.integer(sec, "DataType", dt_default)
        try:
            dt = DataType(dt_code)
        except ValueError:
            raise self.error(sec, "DataType", f"0x{dt_code:04X} is not a supported CiA 301 data type") from None
        access_text = self.raw(sec, "AccessType", "rw" if object_type is ObjectType.DOMAIN else None)
        try:
            access = AccessType(access_text.split(";", 1)[0].strip().lower())
        except ValueError:
            raise self.error(sec, "AccessType", f"{access_text!r} is not ro/wo/rw/rwr/rww/const") from None
        default: Value
        relative = False
        given = self.raw(sec, "DefaultValue", "")
        if dt not in _STRING_TYPES and not given.split(";", 1)[0].strip():
            default = _empty_value(dt)  # absent or "DefaultValue=", as several tools write it
        else:
            default, relative = self.value(sec, "DefaultValue", dt)
        pdo = self.integer(sec, "PDOMapping", "0")
        if pdo not in (0, 1):
            raise self.error(sec, "PDOMapping", f"{pdo} is not 0 or 1")
        limits: list[int | float | None] = []
        for key in ("LowLimit", "HighLimit"):
            if key.lower() in sec.keys and self.raw(sec, key).split(";", 1)[0].strip():
                if not (dt.is_integer or dt.is_float):
                    raise self.error(sec, key, f"a {dt.name} cannot have limits")
                limit, rel = self.value(sec, key, dt)
                if rel:
                    raise self.error(sec, key, "$NODEID in a limit is not supported")
                if not isinstance(limit, (int, float)):  # a number type reads as a number (or bool)
                    raise self.error(sec, key, f"{limit!r} is not a number")
                limits.append(limit)
            else:
                limits.append(None)
        return Variable(
            index,
            sub,
            name,
            dt,
            access=access,
            default=default,
            low_limit=limits[0],
            high_limit=limits[1],
            pdo_mappable=bool(pdo),
            node_id_relative=relative,
            unit=self.raw(sec, "Unit", ""),
            description=_unescape(self.raw(sec, "Description", "")),
        )

    def value(self, sec: _Section, key: str, dt: DataType) -> tuple[Value, bool]:
        """A DefaultValue, ParameterValue or limit of type ``dt``; and whether it is node-relative."""
        if dt in _STRING_TYPES:
            return self.raw(sec, key), False
        if dt in _BYTE_TYPES:
            text = self.raw(sec, key).split(";", 1)[0].replace(" ", "")
            if text[:2].lower() == "0x":
                text = text[2:]
            try:
                return bytes.fromhex(text), False
            except ValueError:
                raise self.error(sec, key, f"{text!r} is not hex bytes") from None
        text = self.number_text(sec, key).replace(" ", "")
        upper = text.upper()
        if "$NODEID" in upper:
            if not dt.is_integer or dt is DataType.BOOLEAN:
                raise self.error(sec, key, f"$NODEID makes no sense for a {dt.name}")
            m = _NODEID_FIRST.match(upper) or _NODEID_LAST.match(upper)
            if m is None:
                raise self.error(sec, key, f"{text!r} is not $NODEID+X or X+$NODEID")
            offset_text = m.group(1) or "0"
            try:
                offset = _parse_int(offset_text)
            except ValueError:
                raise self.error(sec, key, f"{offset_text!r} is not an integer") from None
            return self.fit(sec, key, dt, offset, offset_text), True
        if dt.is_float:
            try:
                return float(text), False
            except ValueError:
                pass
            try:
                return float(_parse_int(text)), False
            except ValueError:
                raise self.error(sec, key, f"{text!r} is not a number") from None
        if dt is DataType.BOOLEAN and upper in ("TRUE", "FALSE"):
            return upper == "TRUE", False
        try:
            v = _parse_int(text)
        except ValueError:
            raise self.error(sec, key, f"{text!r} is not an integer") from None
        v = self.fit(sec, key, dt, v, text)
        return (bool(v) if dt is DataType.BOOLEAN else v), False

    def fit(self, sec: _Section, key: str, dt: DataType, v: int, text: str) -> int:
        lo, hi = _int_range(dt)
        bits = 8 * (dt.size or 0)
        # Signed values are often written as their two's-complement bit pattern (0xFFFF for -1).
        if lo < 0 and hi < v < (1 << bits) and text.lower().lstrip("+").startswith("0x"):
            v -= 1 << bits
        if not lo <= v <= hi:
            raise self.error(sec, key, f"{text} does not fit {dt.name} ({lo}..{hi})")
        return v

    def apply_parameter_values(self, od: ObjectDictionary, node_id: int | None) -> None:
        """DCF ``ParameterValue`` keys and ``[XXXXValue]`` sections set the values, not the defaults."""
        for var in od.variables():
            name = f"{var.index:04x}" if od.entries[var.index].object_type not in _SUB_OBJECT_TYPES \
                else f"{var.index:04x}sub{var.subindex:x}"
            sec = self.sections.get(name)
            if sec is None or "parametervalue" not in sec.keys:
                continue
            if var.data_type not in _STRING_TYPES and not self.raw(sec, "ParameterValue").split(";", 1)[0].strip():
                continue
            value, relative = self.value(sec, "ParameterValue", var.data_type)
            if relative and node_id is not None:
                value = int(value) + node_id
            var.value = value
        for entry in od:
            sec = self.sections.get(f"{entry.index:04x}value")
            if sec is None:
                continue
            for key in sec.keys.values():
                if key.name.lower() == "nrofentries":
                    continue
                try:
                    sub = int(key.name, 10)
                except ValueError:
                    raise self.error(sec, key.name, "is not a sub-index") from None
                if sub not in entry.subs:
                    raise self.error(sec, key.name, f"0x{entry.index:04X} has no sub-index {sub}")
                var = entry.subs[sub]
                value, relative = self.value(sec, key.name, var.data_type)
                if relative and node_id is not None:
                    value = int(value) + node_id
                var.value = value


def _empty_value(dt: DataType) -> Value:
    if dt in _STRING_TYPES:
        return ""
    if dt in _BYTE_TYPES:
        return b""
    if dt.is_float:
        return 0.0
    if dt is DataType.BOOLEAN:
        return False
    return 0


def variables_equal(a: Variable, b: Variable) -> bool:
    """Every field an EDS carries, compared (NaN equals NaN)."""
    return all(getattr(a, f) == getattr(b, f) or _both_nan(getattr(a, f), getattr(b, f)) for f in EDS_FIELDS)


EDS_FIELDS = (
    "index",
    "subindex",
    "name",
    "data_type",
    "access",
    "default",
    "low_limit",
    "high_limit",
    "pdo_mappable",
    "node_id_relative",
    "unit",
    "description",
)


def _both_nan(a: Any, b: Any) -> bool:
    return isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)
