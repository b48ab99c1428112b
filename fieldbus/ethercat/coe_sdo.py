"""The CoE SDO server and the SDO information service (ETG.1000.6 5.6.2, 5.6.3).

CoE carries the CiA 301 SDO protocol in the mailbox, with what a mailbox allows and a CAN frame
does not (ETG.1000.6 5.6.2):

* **normal** transfers: an upload response or a download request that is not expedited carries
  the size *and* the first data in the same mailbox (up to the mailbox size less 16 bytes);
* **segmented** transfers: only what does not fit there follows in segments, each as long as the
  mailbox allows (mailbox size less 9 bytes); a segment of fewer than 7 bytes is padded to 7 and
  says how many are unused (bits 1..3), as on CAN;
* **complete access** (command bit 4): the whole object in one transfer, sub-index 0 as 16 bits
  (its UNSIGNED8 and a padding byte) followed by sub-indices 1..n; n is sub-index 0's value.
  SOEM reads the PDO assignment and mapping this way;
* no block transfers (abort 0x05040001).

Every request gets one response (or none, for an abort from the master); abort codes are the CiA
301 ones, from the same ``Variable`` access, length and range checks the CAN SDO server uses
(:meth:`Variable.read_bytes` / :meth:`Variable.write_bytes`), so a CAN node and its ESC refuse
the same writes with the same codes.

The **SDO information service** (CoE service 8) answers "get OD list", "get object description"
and "get entry description" from the same OD; a response longer than the mailbox goes out in
fragments (opcode bit 7 "incomplete", fragments left counting down). The CiA 301 CAN SDO frame
cannot express any of this, which is why the CoE endpoint is its own server on the device's OD
rather than a bridge to the CAN server's 8-byte frames.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from enum import Enum, IntEnum, auto

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import (
    AccessType,
    DataType,
    ObjectDictionary,
    ObjectEntry,
    ObjectType,
    Variable,
)
from fieldbus.clock import s_to_ns

#: An SDO request's fixed part: command, index, sub-index, 4 data bytes.
SDO_HEADER_BYTES = 8
SEGMENT_MIN_BYTES = 7

_MUX = struct.Struct("<BHB")

CCS_DOWNLOAD_SEGMENT = 0
CCS_INITIATE_DOWNLOAD = 1
CCS_INITIATE_UPLOAD = 2
CCS_UPLOAD_SEGMENT = 3
CS_ABORT = 4
COMPLETE_ACCESS = 0x10


class _State(Enum):
    IDLE = auto()
    UPLOAD = auto()
    DOWNLOAD = auto()


#: (object, sub-index) -> None, or raises SdoAbortError: refuses a write in the present device state.
WriteGuard = Callable[[Variable], None]


def abort_payload(index: int, subindex: int, code: int) -> bytes:
    return _MUX.pack(CS_ABORT << 5, index, subindex) + struct.pack("<I", int(code))


class CoeSdoServer:
    """CoE SDO on ``od``. :meth:`request` takes the SDO part of a mailbox (from the command byte) and
    ``capacity``, the SDO bytes the response mailbox holds (SM1 length - 6 - 2); it returns the SDO
    part of the response, or None (an abort from the master is not answered)."""

    def __init__(self, od: ObjectDictionary, *, timeout_s: float = 1.0, write_guard: WriteGuard | None = None) -> None:
        self.od = od
        self.timeout_s = timeout_s
        self.write_guard = write_guard
        self._reset()

    def _reset(self) -> None:
        self._state = _State.IDLE
        self._index = 0
        self._sub = 0
        self._complete = False
        self._data = b""
        self._pos = 0
        self._buf = bytearray()
        self._size = 0
        self._toggle = 0
        self._last_ns = 0

    @property
    def busy(self) -> bool:
        return self._state is not _State.IDLE

    def next_deadline_ns(self) -> int | None:
        return self._last_ns + s_to_ns(self.timeout_s) if self.busy else None

    def process(self, now_ns: int) -> bytes | None:
        """A transfer the master left hanging is aborted with 0x05040000 (CiA 301 SDO timeout)."""
        if self.busy and now_ns >= self._last_ns + s_to_ns(self.timeout_s):
            out = abort_payload(self._index, self._sub, SdoAbortCode.SDO_PROTOCOL_TIMED_OUT)
            self._reset()
            return out
        return None

    def request(self, payload: bytes, now_ns: int, *, capacity: int) -> bytes | None:
        if len(payload) < SDO_HEADER_BYTES:
            index, sub = (struct.unpack_from("<HB", payload, 1) if len(payload) >= 4 else (0, 0))
            self._reset()
            return abort_payload(index, sub, SdoAbortCode.COMMAND_SPECIFIER_INVALID)
        cmd = payload[0]
        ccs = cmd >> 5
        if ccs == CS_ABORT:
            self._reset()
            return None
        try:
            out = self._dispatch(ccs, payload, capacity)
        except SdoAbortError as exc:
            index, sub = self._index, self._sub
            self._reset()
            return abort_payload(index, sub, exc.code)
        self._last_ns = now_ns
        return out

    # --- dispatch ---------------------------------------------------------------------------
    def _dispatch(self, ccs: int, p: bytes, capacity: int) -> bytes:
        if ccs in (CCS_INITIATE_UPLOAD, CCS_INITIATE_DOWNLOAD):
            if self.busy:
                # a new initiate from a master that forgot the old transfer: the old one ends here
                self._reset()
            _, self._index, self._sub = _MUX.unpack_from(p)
            self._complete = bool(p[0] & COMPLETE_ACCESS)
            if ccs == CCS_INITIATE_UPLOAD:
                return self._initiate_upload(capacity)
            return self._initiate_download(p)
        if ccs == CCS_UPLOAD_SEGMENT and self._state is _State.UPLOAD:
            return self._upload_segment(p, capacity)
        if ccs == CCS_DOWNLOAD_SEGMENT and self._state is _State.DOWNLOAD:
            return self._download_segment(p)
        if not self.busy:
            _, self._index, self._sub = _MUX.unpack_from(p)
        raise SdoAbortError(SdoAbortCode.COMMAND_SPECIFIER_INVALID, f"0x{p[0]:02X} in {self._state.name}")

    # --- upload -------------------------------------------------------------------------------
    def _initiate_upload(self, capacity: int) -> bytes:
        data = self._read_complete() if self._complete else self.od.find(self._index, self._sub).read_bytes()
        ca = COMPLETE_ACCESS if self._complete else 0
        size = len(data)
        if 0 < size <= 4 and not self._complete:
            cmd = (CCS_INITIATE_UPLOAD << 5) | ((4 - size) << 2) | 0x02 | 0x01
            out = _MUX.pack(cmd, self._index, self._sub) + data.ljust(4, b"\x00")
            self._reset()
            return out
        room = max(0, capacity - SDO_HEADER_BYTES)
        head = _MUX.pack((CCS_INITIATE_UPLOAD << 5) | ca | 0x01, self._index, self._sub) + struct.pack("<I", size)
        first = data[:room]
        if len(first) == size:
            self._reset()
            return head + first
        self._data = data
        self._pos = len(first)
        self._toggle = 0
        self._state = _State.UPLOAD
        return head + first

    def _upload_segment(self, p: bytes, capacity: int) -> bytes:
        toggle = (p[0] >> 4) & 0x01
        if toggle != self._toggle:
            raise SdoAbortError(SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED)
        room = max(SEGMENT_MIN_BYTES, capacity - 1)
        chunk = self._data[self._pos:self._pos + room]
        self._pos += len(chunk)
        last = self._pos >= len(self._data)
        unused = max(0, SEGMENT_MIN_BYTES - len(chunk))
        cmd = (toggle << 4) | (unused << 1) | int(last)  # scs 0: upload segment response
        if last:
            self._reset()
        else:
            self._toggle ^= 1
        return bytes([cmd]) + chunk.ljust(SEGMENT_MIN_BYTES, b"\x00")

    def _entry(self) -> ObjectEntry:
        entry = self.od[self._index]
        if entry.object_type not in (ObjectType.ARRAY, ObjectType.RECORD):
            raise SdoAbortError(SdoAbortCode.UNSUPPORTED_ACCESS,
                                f"0x{self._index:04X} is a VAR: complete access is for arrays and records")
        if self._sub > 1:
            raise SdoAbortError(SdoAbortCode.UNSUPPORTED_ACCESS, "complete access starts at sub-index 0 or 1")
        return entry

    @staticmethod
    def _count(entry: ObjectEntry) -> int:
        highest = max(entry.subs)
        n = int(entry[0].get()) if 0 in entry else highest
        return min(max(n, 0), highest)

    def _read_complete(self) -> bytes:
        entry = self._entry()
        out = bytearray()
        if self._sub == 0:
            out += entry[0].read_bytes()[:1] + b"\x00"  # sub-index 0 travels as 16 bits
        for sub in range(1, self._count(entry) + 1):
            if sub in entry:
                out += entry[sub].read_bytes()
        return bytes(out)

    # --- download -----------------------------------------------------------------------------
    def _initiate_download(self, p: bytes) -> bytes:
        cmd = p[0]
        expedited = bool(cmd & 0x02)
        size_indicated = bool(cmd & 0x01)
        reply = _MUX.pack(3 << 5, self._index, self._sub) + bytes(4)  # scs 3: initiate download response
        if expedited:
            if self._complete:
                raise SdoAbortError(SdoAbortCode.UNSUPPORTED_ACCESS, "complete access is never expedited")
            var = self.od.find(self._index, self._sub)
            self._guard(var)
            n = 4 - ((cmd >> 2) & 0x03) if size_indicated else (var.size if var.size is not None and var.size <= 4
                                                                else 4)
            var.write_bytes(p[4:4 + n])
            self._reset()
            return reply
        size = struct.unpack_from("<I", p, 4)[0] if size_indicated else 0
        if self._complete:
            self._entry()
        else:
            var = self.od.find(self._index, self._sub)
            if not var.access.writable:
                raise SdoAbortError(SdoAbortCode.WRITE_OF_READ_ONLY, var.ref())
            self._guard(var)
            fixed = var.size
            if size_indicated and fixed is not None and size != fixed:
                code = SdoAbortCode.LENGTH_TOO_HIGH if size > fixed else SdoAbortCode.LENGTH_TOO_LOW
                raise SdoAbortError(code, f"{var.ref()} takes {fixed} bytes")
        self._buf = bytearray(p[SDO_HEADER_BYTES:])
        self._size = size
        if size_indicated and len(self._buf) >= size:
            del self._buf[size:]
            self._finish_download()
            self._reset()
            return reply
        self._toggle = 0
        self._state = _State.DOWNLOAD
        return reply

    def _download_segment(self, p: bytes) -> bytes:
        cmd = p[0]
        toggle = (cmd >> 4) & 0x01
        if toggle != self._toggle:
            raise SdoAbortError(SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED)
        if len(p) == SDO_HEADER_BYTES:  # a minimum-size segment: bits 1..3 say how many bytes are unused
            data = p[1:8 - ((cmd >> 1) & 0x07)]
        else:
            data = p[1:]
        self._buf += data
        if self._size and len(self._buf) > self._size:
            raise SdoAbortError(SdoAbortCode.LENGTH_TOO_HIGH, f"more than the {self._size} bytes indicated")
        reply = bytes([(1 << 5) | (toggle << 4)]) + bytes(7)  # scs 1: download segment response
        if cmd & 0x01:
            if self._size and len(self._buf) != self._size:
                raise SdoAbortError(SdoAbortCode.LENGTH_MISMATCH,
                                    f"{len(self._buf)} bytes received, {self._size} indicated")
            self._finish_download()
            self._reset()
        else:
            self._toggle ^= 1
        return reply

    def _finish_download(self) -> None:
        if self._complete:
            self._write_complete(bytes(self._buf))
            return
        var = self.od.find(self._index, self._sub)
        if var.data_type is DataType.BOOLEAN and len(self._buf) == 1 and self._buf[0] > 1:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{var.ref()} is BOOLEAN")
        var.write_bytes(bytes(self._buf))

    def _write_complete(self, data: bytes) -> None:
        """Sub-index 0 (16 bits, if the access starts there) then 1..n; a writable count is set to 0
        first and to n last, the order the PDO rules ask for (CiA 301 7.4.8 / ETG.1000.6 5.6.7.4)."""
        entry = self._entry()
        pos = 0
        n = self._count(entry)
        count_var = entry[0] if 0 in entry else None
        if self._sub == 0:
            if len(data) < 2:
                raise SdoAbortError(SdoAbortCode.LENGTH_TOO_LOW, "complete access without sub-index 0")
            n = data[0]
            pos = 2
            if count_var is not None and n > max(entry.subs):
                raise SdoAbortError(SdoAbortCode.VALUE_TOO_HIGH, f"0x{self._index:04X}:00 = {n}")
        values: list[tuple[Variable, bytes]] = []
        for sub in range(1, n + 1):
            if sub not in entry:
                continue
            var = entry[sub]
            size = var.size
            if size is None:
                raise SdoAbortError(SdoAbortCode.UNSUPPORTED_ACCESS, f"{var.ref()} has no fixed length")
            if pos + size > len(data):
                raise SdoAbortError(SdoAbortCode.LENGTH_TOO_LOW, f"complete access of 0x{self._index:04X}")
            values.append((var, data[pos:pos + size]))
            pos += size
        if pos != len(data):
            raise SdoAbortError(SdoAbortCode.LENGTH_TOO_HIGH, f"complete access of 0x{self._index:04X}")
        writes_count = self._sub == 0 and count_var is not None and count_var.access.writable
        if writes_count and count_var is not None:
            self._guard(count_var)
            if int(count_var.get()) != 0:
                count_var.write_bytes(count_var.encode(0))
        for var, raw in values:
            self._guard(var)
            var.write_bytes(raw)
        if writes_count and count_var is not None:
            count_var.write_bytes(count_var.encode(n))

    def _guard(self, var: Variable) -> None:
        if self.write_guard is not None:
            self.write_guard(var)


# --- SDO information (ETG.1000.6 5.6.3) ------------------------------------------------------------
class SdoInfoOpcode(IntEnum):
    GET_OD_LIST_REQUEST = 1
    GET_OD_LIST_RESPONSE = 2
    GET_OBJECT_DESCRIPTION_REQUEST = 3
    GET_OBJECT_DESCRIPTION_RESPONSE = 4
    GET_ENTRY_DESCRIPTION_REQUEST = 5
    GET_ENTRY_DESCRIPTION_RESPONSE = 6
    ERROR_REQUEST = 7


OD_LIST_LENGTHS = 0
OD_LIST_ALL = 1
OD_LIST_RXPDO_MAPPABLE = 2
OD_LIST_TXPDO_MAPPABLE = 3
OD_LIST_BACKUP = 4
OD_LIST_SETTINGS = 5

INFO_HEADER_BYTES = 4  # opcode (bit 7 incomplete), reserved, fragments left (16 bits)

# Object access of an entry description (ETG.1000.6 table "Object Access")
ACCESS_READ = 0x0007  # read in PRE-OP, SAFE-OP, OP
ACCESS_WRITE_PREOP = 0x0008
ACCESS_WRITE_ALL = 0x0038  # write in PRE-OP, SAFE-OP, OP
ACCESS_RXPDO = 0x0040
ACCESS_TXPDO = 0x0080
VALUE_INFO_UNIT = 0x08
VALUE_INFO_DEFAULT = 0x10
VALUE_INFO_MIN = 0x20
VALUE_INFO_MAX = 0x40


def _rx_mappable(var: Variable) -> bool:
    return var.pdo_mappable and var.access.writable and var.access is not AccessType.RWR


def _tx_mappable(var: Variable) -> bool:
    return var.pdo_mappable and var.access.readable and var.access is not AccessType.RWW


def object_access(var: Variable, *, write_preop_only: bool = False) -> int:
    bits = ACCESS_READ if var.access.readable else 0
    if var.access.writable:
        bits |= ACCESS_WRITE_PREOP if write_preop_only else ACCESS_WRITE_ALL
    if _rx_mappable(var):
        bits |= ACCESS_RXPDO
    if _tx_mappable(var):
        bits |= ACCESS_TXPDO
    return bits


def _entry_data_type(entry: ObjectEntry) -> int:
    if entry.object_type is ObjectType.VAR:
        return int(entry[0].data_type) if 0 in entry else 0
    if entry.object_type is ObjectType.ARRAY:
        subs = [v for v in entry if v.subindex > 0]
        return int(subs[0].data_type) if subs else 0
    return 0  # a record names no single type (its structure would need a DEFSTRUCT index)


class SdoInformation:
    """Answers SDO information requests from ``od``; ``preop_only`` names the objects whose writes
    the slave accepts in PRE-OP only (the PDO assignment and mapping)."""

    def __init__(self, od: ObjectDictionary, preop_only: Callable[[Variable], bool] | None = None) -> None:
        self.od = od
        self.preop_only = preop_only or (lambda _v: False)

    def request(self, data: bytes, *, capacity: int) -> list[bytes]:
        """The info part of one request (after the CoE header) -> the info parts of the response
        fragments (each at most ``capacity`` bytes, the mailbox's room after the CoE header)."""
        if len(data) < INFO_HEADER_BYTES:
            return [self._error(SdoAbortCode.COMMAND_SPECIFIER_INVALID)]
        opcode = data[0] & 0x7F
        body = data[INFO_HEADER_BYTES:]
        try:
            if opcode == SdoInfoOpcode.GET_OD_LIST_REQUEST:
                return self._od_list(body, capacity)
            if opcode == SdoInfoOpcode.GET_OBJECT_DESCRIPTION_REQUEST:
                return [self._object_description(body)[:capacity]]
            if opcode == SdoInfoOpcode.GET_ENTRY_DESCRIPTION_REQUEST:
                return [self._entry_description(body)[:capacity]]
        except SdoAbortError as exc:
            return [self._error(exc.code)]
        except struct.error:
            return [self._error(SdoAbortCode.LENGTH_TOO_LOW)]
        return [self._error(SdoAbortCode.COMMAND_SPECIFIER_INVALID)]

    @staticmethod
    def _header(opcode: SdoInfoOpcode, incomplete: bool = False, fragments_left: int = 0) -> bytes:
        return struct.pack("<BBH", int(opcode) | (0x80 if incomplete else 0), 0, fragments_left)

    def _error(self, code: int) -> bytes:
        return self._header(SdoInfoOpcode.ERROR_REQUEST) + struct.pack("<I", int(code))

    def _od_list(self, body: bytes, capacity: int) -> list[bytes]:
        (list_type,) = struct.unpack_from("<H", body)
        entries = list(self.od)
        selections = {
            OD_LIST_ALL: lambda e: True,
            OD_LIST_RXPDO_MAPPABLE: lambda e: any(_rx_mappable(v) for v in e),
            OD_LIST_TXPDO_MAPPABLE: lambda e: any(_tx_mappable(v) for v in e),
            OD_LIST_BACKUP: lambda e: False,
            OD_LIST_SETTINGS: lambda e: False,
        }
        if list_type == OD_LIST_LENGTHS:
            counts = [sum(1 for e in entries if selections[t](e)) for t in range(1, 6)]
            payload = struct.pack("<H5H", list_type, *counts)
        elif list_type in selections:
            indices = [e.index for e in entries if selections[list_type](e)]
            payload = struct.pack(f"<H{len(indices)}H", list_type, *indices)
        else:
            raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"OD list type {list_type}")
        room = max(2, (capacity - INFO_HEADER_BYTES) // 2 * 2)
        chunks = [payload[i:i + room] for i in range(0, len(payload), room)] or [b""]
        n = len(chunks)
        return [self._header(SdoInfoOpcode.GET_OD_LIST_RESPONSE, k + 1 < n, n - 1 - k) + c
                for k, c in enumerate(chunks)]

    def _object_description(self, body: bytes) -> bytes:
        (index,) = struct.unpack_from("<H", body)
        entry = self.od[index]
        max_sub = max(entry.subs) if entry.subs else 0
        return (self._header(SdoInfoOpcode.GET_OBJECT_DESCRIPTION_RESPONSE)
                + struct.pack("<HHBB", index, _entry_data_type(entry), max_sub, int(entry.object_type))
                + entry.name.encode("latin-1", "replace"))

    def _entry_description(self, body: bytes) -> bytes:
        index, sub, value_info = struct.unpack_from("<HBB", body)
        var = self.od.find(index, sub)
        out = (self._header(SdoInfoOpcode.GET_ENTRY_DESCRIPTION_RESPONSE)
               + struct.pack("<HBBHHH", index, sub, value_info & 0x78, int(var.data_type), var.bit_length,
                             object_access(var, write_preop_only=self.preop_only(var))))
        fixed = var.size is not None
        if value_info & VALUE_INFO_UNIT:
            out += struct.pack("<I", 0)
        if value_info & VALUE_INFO_DEFAULT:
            out += var.encode(var.default)
        if value_info & VALUE_INFO_MIN and fixed:
            out += var.encode(var.low_limit if var.low_limit is not None else _type_min(var))
        if value_info & VALUE_INFO_MAX and fixed:
            out += var.encode(var.high_limit if var.high_limit is not None else _type_max(var))
        return out + var.name.encode("latin-1", "replace")


def _type_min(var: Variable) -> int | float:
    r = var.data_type.range
    return r[0] if r is not None else 0


def _type_max(var: Variable) -> int | float:
    r = var.data_type.range
    return r[1] if r is not None else 0
