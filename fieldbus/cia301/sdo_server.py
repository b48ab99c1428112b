"""The SDO server (CiA 301, 7.2.4): expedited, segmented and block transfers.

One server channel, the default SDO of the pre-defined connection set, whose
COB-IDs live in 0x1200 (CiA 301, 7.5.2.33). The server is a plain state
machine: a request frame in, the response frames out; ``process(now_ns)``
aborts a transfer that has stalled for ``timeout_s`` (0x05040000).

Everything a frame can provoke ends as an SDO abort with the CiA code; no
exception escapes ``on_frame``. A download is buffered and written through
:meth:`Variable.write_bytes` only once it is complete and checked, so the
object dictionary never holds a partially written value.

Why not ``canopen.SdoServer``: it is bound to ``canopen.LocalNode`` and its own
object dictionary, answers through a ``Network``, and supports neither block
transfers nor timeouts; servonet's node needs the frame-and-time shape of a
``Service`` over its own OD.
"""

from __future__ import annotations

import binascii
import struct
from enum import Enum, auto

import can

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.cobid import COB_ID_INVALID, FunctionCode, check_node_id
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType, Variable
from fieldbus.cia301.service import Service, frame
from fieldbus.clock import s_to_ns

SDO_SERVER_PARAMETER = 0x1200
BLOCK_SIZE_MAX = 127  # sequence numbers are 7 bits (CiA 301, 7.2.4.3.11)
SEGMENT_BYTES = 7

# Client command specifiers (ccs, bits 7..5 of byte 0), CiA 301 7.2.4.3.
CCS_DOWNLOAD_SEGMENT = 0
CCS_INITIATE_DOWNLOAD = 1
CCS_INITIATE_UPLOAD = 2
CCS_UPLOAD_SEGMENT = 3
CS_ABORT = 4
CCS_BLOCK_UPLOAD = 5
CCS_BLOCK_DOWNLOAD = 6

# Server command specifiers.
SCS_UPLOAD_SEGMENT = 0
SCS_DOWNLOAD_SEGMENT = 1
SCS_INITIATE_UPLOAD = 2
SCS_INITIATE_DOWNLOAD = 3
SCS_BLOCK_DOWNLOAD = 5
SCS_BLOCK_UPLOAD = 6

# Sub-commands of the block protocols (cs / ss, bits 1..0).
BLOCK_INITIATE = 0
BLOCK_END = 1
BLOCK_ACK = 2
BLOCK_UPLOAD_START = 3

_MUX = struct.Struct("<BHB")
_ABORT = struct.Struct("<BHBI")


def block_sub_block(data: bytes | bytearray, pos: int, blksize: int) -> list[bytes]:
    """The segments of one block-transfer sub-block from ``pos`` (CiA 301, 7.2.4.3.9/.14).

    Each is ``[c | seqno] + 7 bytes``, seqno 1..blksize, with c (0x80) on the segment that
    carries the last byte of ``data``; the sub-block ends there or at ``blksize``. Client
    (block download) and server (block upload) send sub-blocks alike.
    """
    segments: list[bytes] = []
    seqno = 0
    while seqno < blksize:
        seqno += 1
        chunk = data[pos:pos + SEGMENT_BYTES]
        pos += SEGMENT_BYTES
        last = pos >= len(data)
        segments.append(bytes([(0x80 if last else 0) | seqno]) + chunk)
        if last:
            break
    return segments


def sdo_crc(data: bytes | bytearray) -> int:
    """The block-transfer CRC of CiA 301 7.2.4.3.16: CRC-16 CCITT, polynomial
    x^16 + x^12 + x^5 + 1 (0x1021), initial value 0, no reflection.

    The standard library's ``binascii.crc_hqx(data, 0)`` computes exactly this
    CRC (the XMODEM variant), so no hand-written table is needed.
    """
    return binascii.crc_hqx(bytes(data), 0)


def abort_frame(cob_id: int, index: int, subindex: int, code: int) -> can.Message:
    """An abort SDO transfer frame (CiA 301, 7.2.4.3.17)."""
    return frame(cob_id, _ABORT.pack(CS_ABORT << 5, index & 0xFFFF, subindex & 0xFF, code & 0xFFFFFFFF))


def add_sdo_server_objects(od: ObjectDictionary, node_id: int) -> None:
    """0x1200, the parameter record of the default SDO server (CiA 301, 7.5.2.33).

    Its COB-IDs are node-relative (0x600 + node, 0x580 + node) and read-only:
    the default server channel is fixed by the pre-defined connection set.
    """
    check_node_id(node_id)
    od.add_record(SDO_SERVER_PARAMETER, "SDO server parameter", ObjectType.RECORD)
    od.add_sub(SDO_SERVER_PARAMETER, 0, "Highest sub-index supported", DataType.UNSIGNED8,
               access=AccessType.CONST, default=2)
    rx = od.add_sub(SDO_SERVER_PARAMETER, 1, "COB-ID client to server", DataType.UNSIGNED32,
                    access=AccessType.RO, default=int(FunctionCode.SDO_RX), node_id_relative=True)
    tx = od.add_sub(SDO_SERVER_PARAMETER, 2, "COB-ID server to client", DataType.UNSIGNED32,
                    access=AccessType.RO, default=int(FunctionCode.SDO_TX), node_id_relative=True)
    rx.reset(node_id)
    tx.reset(node_id)


def _write(var: Variable, data: bytes) -> None:
    """A complete download into the OD, through ``Variable.write_bytes``.

    ``Variable.decode`` maps any non-zero BOOLEAN byte to True; CiA 301 defines
    BOOLEAN as 0 or 1 only, so other values are refused here (0x06090030).
    """
    if var.data_type is DataType.BOOLEAN and len(data) == 1 and data[0] > 1:
        if not var.access.writable:
            raise SdoAbortError(SdoAbortCode.WRITE_OF_READ_ONLY, var.ref())
        raise SdoAbortError(SdoAbortCode.INVALID_VALUE, f"{var.ref()} is BOOLEAN")
    var.write_bytes(data)


class _State(Enum):
    IDLE = auto()
    DOWNLOAD_SEGMENTED = auto()
    UPLOAD_SEGMENTED = auto()
    BLOCK_DOWNLOAD = auto()  # receiving sub-blocks
    BLOCK_DOWNLOAD_END = auto()  # last segment seen, waiting for the end request
    BLOCK_UPLOAD_INITIATED = auto()  # waiting for the start request
    BLOCK_UPLOAD_SENDING = auto()  # sub-block sent, waiting for its acknowledge
    BLOCK_UPLOAD_END = auto()  # end sent, waiting for the client's end response


class SdoServer(Service):
    """The default SDO server channel of one node.

    ``block_size`` is the number of segments per sub-block the server asks for
    in a block download (1..127). ``max_transfer_bytes`` bounds what a download
    may buffer; beyond it the server aborts with out of memory (0x05040005).
    """

    def __init__(
        self,
        od: ObjectDictionary,
        node_id: int,
        timeout_s: float = 1.0,
        *,
        block_size: int = BLOCK_SIZE_MAX,
        max_transfer_bytes: int = 1 << 20,
    ) -> None:
        super().__init__()
        self.od = od
        self.node_id = check_node_id(node_id)
        if SDO_SERVER_PARAMETER not in od:
            raise ValueError(
                f"node {node_id}: the SDO server needs object 0x1200 in its OD "
                "(call add_sdo_server_objects first)"
            )
        if not 1 <= block_size <= BLOCK_SIZE_MAX:
            raise ValueError(f"SDO block size {block_size} is outside 1..{BLOCK_SIZE_MAX}")
        self.timeout_s = timeout_s
        self.block_size = block_size
        self.max_transfer_bytes = max_transfer_bytes
        self._reset_transfer()

    # --- configuration from the OD ------------------------------------------
    @property
    def cob_id_rx(self) -> int | None:
        """COB-ID the server listens on (0x1200:01), or None while it is not valid."""
        return self._cob_id(1)

    @property
    def cob_id_tx(self) -> int | None:
        """COB-ID the server answers on (0x1200:02), or None while it is not valid."""
        return self._cob_id(2)

    def _cob_id(self, sub: int) -> int | None:
        # Read for every request, so the entry is looked up by plain dict access; it is
        # still read each time, so any write to 0x1200 takes effect.
        entry = self.od.entries.get(SDO_SERVER_PARAMETER)
        var = None if entry is None else entry.subs.get(sub)
        if var is None:
            return None  # a dismantled 0x1200 disables the channel rather than crash the node
        try:
            value = int(var.get())
        except (SdoAbortError, TypeError, ValueError):
            return None
        if value & COB_ID_INVALID:
            return None
        return value & 0x7FF

    # --- transfer state -----------------------------------------------------
    def _reset_transfer(self) -> None:
        self._state = _State.IDLE
        self._index = 0
        self._sub = 0
        self._var: Variable | None = None
        self._buf = bytearray()
        self._size: int | None = None  # size indicated by the client (downloads)
        self._toggle = 0
        self._last_activity_ns = 0
        # block transfers
        self._crc = False
        self._blksize = 0
        self._seq = 0  # download: last in-order sequence number of the current sub-block
        self._stall_acked = False
        self._last_segment_seen = False
        self._pos = 0  # upload: offset of the first byte of the current sub-block
        self._sent_in_block = 0
        self._data = b""  # upload: the snapshot being sent

    @property
    def _state(self) -> _State:
        return self._protocol_state

    @_state.setter
    def _state(self, state: _State) -> None:
        self._protocol_state = state
        # (Service.has_deadline) only a transfer under way has a timeout
        self.has_deadline = state is not _State.IDLE

    @property
    def busy(self) -> bool:
        return self._state is not _State.IDLE

    @property
    def state(self) -> str:
        """The protocol state (IDLE, DOWNLOAD_SEGMENTED, BLOCK_UPLOAD_SENDING, ...), for diagnostics."""
        return self._state.name

    def _sub_block_deadline_ns(self) -> int | None:
        if self._state is _State.BLOCK_DOWNLOAD and self._seq > 0 and not self._stall_acked:
            return self._last_activity_ns + s_to_ns(self.timeout_s / 2)
        return None

    def _timeout_deadline_ns(self) -> int:
        return self._last_activity_ns + s_to_ns(self.timeout_s)

    def next_deadline_ns(self) -> int | None:
        if self._state is _State.IDLE:
            return None
        sub_block = self._sub_block_deadline_ns()
        return sub_block if sub_block is not None else self._timeout_deadline_ns()

    def process(self, now_ns: int) -> list[can.Message]:
        if self._state is _State.IDLE:
            return []
        if now_ns >= self._timeout_deadline_ns():
            return self._abort(SdoAbortCode.SDO_PROTOCOL_TIMED_OUT)
        sub_block = self._sub_block_deadline_ns()
        if sub_block is not None and now_ns >= sub_block:
            # The end of a sub-block was lost, so the client waits for an acknowledge that
            # would never come. As CANopenNode does, acknowledge what arrived in order
            # after half the timeout; the client retransmits the rest.
            self._stall_acked = True
            ackseq, self._seq = self._seq, 0
            return self._send(bytes([(SCS_BLOCK_DOWNLOAD << 5) | BLOCK_ACK, ackseq, self._blksize]))
        return []

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        rx = self.cob_id_rx
        if rx is None or self.cob_id_tx is None:
            return []
        if msg.arbitration_id != rx or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return []
        # CiA 301 7.2.4.3 defines every SDO message with eight data bytes. A frame
        # with another DLC is ignored, as CANopenNode does, rather than aborted: its
        # multiplexer may be missing, so an abort could not name the object, and a
        # stray short frame on a noisy bus should not kill a transfer in progress.
        # The client notices through its own timeout.
        if msg.dlc != 8 or len(msg.data) != 8:
            return []
        data = bytes(msg.data)
        try:
            out = self._dispatch(data)
        except SdoAbortError as exc:
            out = self._abort(exc.code)
        except Exception:  # a hook's bug must not take the node down
            # Errors the bus can cause end as abort codes; an unexpected failure of an
            # application hook is reported as a general error (0x08000000).
            out = self._abort(SdoAbortCode.GENERAL_ERROR)
        if self._state is not _State.IDLE:
            self._last_activity_ns = now_ns
        return out

    # --- helpers ------------------------------------------------------------
    def _send(self, payload: bytes | bytearray) -> list[can.Message]:
        tx = self.cob_id_tx
        assert tx is not None
        return [frame(tx, bytes(payload).ljust(8, b"\x00"))]

    def _abort(self, code: int) -> list[can.Message]:
        tx = self.cob_id_tx
        index, sub = self._index, self._sub
        self._reset_transfer()
        if tx is None:
            return []
        return [abort_frame(tx, index, sub, code)]

    def _take_mux(self, data: bytes) -> None:
        _, self._index, self._sub = _MUX.unpack_from(data)

    def _find(self) -> Variable:
        return self.od.find(self._index, self._sub)

    def _check_download_size(self, var: Variable, size: int) -> None:
        """Early length checks on the size a client indicates (CiA 301 7.2.4.3.3)."""
        fixed = var.size
        if fixed is not None:
            if size > fixed:
                raise SdoAbortError(SdoAbortCode.LENGTH_TOO_HIGH, f"{var.ref()} takes {fixed} bytes")
            if size < fixed:
                raise SdoAbortError(SdoAbortCode.LENGTH_TOO_LOW, f"{var.ref()} takes {fixed} bytes")
        if size > self.max_transfer_bytes:
            raise SdoAbortError(SdoAbortCode.OUT_OF_MEMORY, f"{size} bytes for {var.ref()}")

    def _append(self, chunk: bytes, padded: bool = False) -> None:
        """Buffer downloaded bytes, checking them against the indicated size and the buffer.

        ``padded``: block segments always carry seven bytes, so the last one may hold
        up to six bytes of padding beyond the indicated size until the end request
        says how many (n).
        """
        self._buf += chunk
        limit = self._size
        if limit is not None and padded:
            limit = SEGMENT_BYTES * max(1, -(-limit // SEGMENT_BYTES))
        if limit is not None and len(self._buf) > limit:
            raise SdoAbortError(SdoAbortCode.LENGTH_TOO_HIGH, f"more than the {self._size} bytes indicated")
        if len(self._buf) > self.max_transfer_bytes:
            raise SdoAbortError(SdoAbortCode.OUT_OF_MEMORY, f"more than {self.max_transfer_bytes} bytes")

    def _finish_download(self) -> None:
        """Check the complete download against the indicated size, then write it."""
        if self._size is not None and len(self._buf) != self._size:
            raise SdoAbortError(
                SdoAbortCode.LENGTH_MISMATCH, f"{len(self._buf)} bytes received, {self._size} indicated"
            )
        assert self._var is not None
        _write(self._var, bytes(self._buf))

    # --- the protocol -------------------------------------------------------
    def _dispatch(self, data: bytes) -> list[can.Message]:
        cmd = data[0]
        if cmd == CS_ABORT << 5:
            # CiA 301 7.2.4.3.17: an abort received ends the transfer; it is never answered.
            # In a block download 0x80 would be segment 0 with c set, which is not a valid
            # sequence number, so it is unambiguous in every state.
            self._reset_transfer()
            return []
        state = self._state
        if state is _State.BLOCK_DOWNLOAD:
            return self._block_download_segment(data)
        ccs = cmd >> 5
        if state is _State.IDLE:
            return self._initiate(ccs, data)
        if state is _State.DOWNLOAD_SEGMENTED and ccs == CCS_DOWNLOAD_SEGMENT:
            return self._download_segment(data)
        if state is _State.UPLOAD_SEGMENTED and ccs == CCS_UPLOAD_SEGMENT:
            return self._upload_segment(data)
        if state is _State.BLOCK_DOWNLOAD_END and ccs == CCS_BLOCK_DOWNLOAD and cmd & 0x01 == BLOCK_END:
            return self._block_download_end(data)
        if ccs == CCS_BLOCK_UPLOAD:
            cs = cmd & 0x03
            if state is _State.BLOCK_UPLOAD_INITIATED and cs == BLOCK_UPLOAD_START:
                return self._block_upload_sub_block()
            if state is _State.BLOCK_UPLOAD_SENDING and cs == BLOCK_ACK:
                return self._block_upload_ack(data)
            if state is _State.BLOCK_UPLOAD_END and cs == BLOCK_END:
                self._reset_transfer()
                return []
        # Any other request in the middle of a transfer (including a new initiate from
        # a client that forgot the old one) is a protocol error, as in CANopenNode.
        raise SdoAbortError(SdoAbortCode.COMMAND_SPECIFIER_INVALID, f"0x{cmd:02X} in {state.name}")

    def _initiate(self, ccs: int, data: bytes) -> list[can.Message]:
        cmd = data[0]
        if ccs in (CCS_INITIATE_DOWNLOAD, CCS_INITIATE_UPLOAD, CCS_BLOCK_UPLOAD, CCS_BLOCK_DOWNLOAD):
            self._take_mux(data)
        if ccs == CCS_INITIATE_DOWNLOAD:
            return self._initiate_download(data)
        if ccs == CCS_INITIATE_UPLOAD:
            return self._initiate_upload()
        if ccs == CCS_BLOCK_UPLOAD and cmd & 0x03 == BLOCK_INITIATE:
            return self._initiate_block_upload(data)
        if ccs == CCS_BLOCK_DOWNLOAD and cmd & 0x01 == BLOCK_INITIATE:
            return self._initiate_block_download(data)
        # Unknown specifiers (7), segments without a transfer, block sub-commands out of turn.
        raise SdoAbortError(SdoAbortCode.COMMAND_SPECIFIER_INVALID, f"0x{cmd:02X} with no transfer")

    # expedited and segmented download (7.2.4.3.3 .. 7.2.4.3.5)
    def _initiate_download(self, data: bytes) -> list[can.Message]:
        cmd = data[0]
        var = self._find()
        if not var.access.writable:
            raise SdoAbortError(SdoAbortCode.WRITE_OF_READ_ONLY, var.ref())
        expedited = bool(cmd & 0x02)
        size_indicated = bool(cmd & 0x01)
        if expedited:
            if size_indicated:
                n = 4 - ((cmd >> 2) & 0x03)
            else:
                # Unspecified size: a fixed-size object takes its own length, others all four.
                n = var.size if var.size is not None and var.size <= 4 else 4
            _write(var, data[4:4 + n])
            self._reset_transfer()
            return self._send(_MUX.pack(SCS_INITIATE_DOWNLOAD << 5, var.index, var.subindex))
        self._var = var
        self._buf = bytearray()
        self._size = None
        if size_indicated:
            (size,) = struct.unpack_from("<I", data, 4)
            self._check_download_size(var, size)
            self._size = size
        self._toggle = 0
        self._state = _State.DOWNLOAD_SEGMENTED
        return self._send(_MUX.pack(SCS_INITIATE_DOWNLOAD << 5, var.index, var.subindex))

    def _download_segment(self, data: bytes) -> list[can.Message]:
        cmd = data[0]
        toggle = (cmd >> 4) & 0x01
        if toggle != self._toggle:
            raise SdoAbortError(SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED)
        n = (cmd >> 1) & 0x07
        self._append(data[1:8 - n])
        reply = self._send(bytes([(SCS_DOWNLOAD_SEGMENT << 5) | (toggle << 4)]))
        if cmd & 0x01:
            self._finish_download()
            self._reset_transfer()
        else:
            self._toggle ^= 1
        return reply

    # expedited and segmented upload (7.2.4.3.6 .. 7.2.4.3.8)
    def _read(self) -> bytes:
        data = self._find().read_bytes()
        return data

    def _initiate_upload(self) -> list[can.Message]:
        self._data = self._read()
        return self._upload_response()

    def _upload_response(self) -> list[can.Message]:
        data = self._data
        size = len(data)
        head = SCS_INITIATE_UPLOAD << 5
        if 0 < size <= 4:
            cmd = head | ((4 - size) << 2) | 0x02 | 0x01
            self._reset_transfer_keep_mux()
            return self._send(_MUX.pack(cmd, self._index, self._sub) + data)
        # Segmented, with the size indicated; an empty value is one empty last segment.
        self._toggle = 0
        self._pos = 0
        self._state = _State.UPLOAD_SEGMENTED
        return self._send(_MUX.pack(head | 0x01, self._index, self._sub) + struct.pack("<I", size))

    def _reset_transfer_keep_mux(self) -> None:
        index, sub = self._index, self._sub
        self._reset_transfer()
        self._index, self._sub = index, sub

    def _upload_segment(self, data: bytes) -> list[can.Message]:
        toggle = (data[0] >> 4) & 0x01
        if toggle != self._toggle:
            raise SdoAbortError(SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED)
        chunk = self._data[self._pos:self._pos + SEGMENT_BYTES]
        self._pos += len(chunk)
        last = self._pos >= len(self._data)
        cmd = (SCS_UPLOAD_SEGMENT << 5) | (toggle << 4) | ((SEGMENT_BYTES - len(chunk)) << 1) | int(last)
        reply = self._send(bytes([cmd]) + chunk)
        if last:
            self._reset_transfer()
        else:
            self._toggle ^= 1
        return reply

    # block download (7.2.4.3.9 .. 7.2.4.3.11)
    def _initiate_block_download(self, data: bytes) -> list[can.Message]:
        cmd = data[0]
        var = self._find()
        if not var.access.writable:
            raise SdoAbortError(SdoAbortCode.WRITE_OF_READ_ONLY, var.ref())
        self._size = None
        if cmd & 0x02:
            (size,) = struct.unpack_from("<I", data, 4)
            self._check_download_size(var, size)
            self._size = size
        self._var = var
        self._buf = bytearray()
        self._crc = bool(cmd & 0x04)
        self._blksize = self.block_size
        self._seq = 0
        self._last_segment_seen = False
        self._state = _State.BLOCK_DOWNLOAD
        # sc says the server supports the CRC; it is checked only if the client's cc says so too.
        cmd_out = (SCS_BLOCK_DOWNLOAD << 5) | 0x04 | BLOCK_INITIATE
        return self._send(_MUX.pack(cmd_out, var.index, var.subindex) + bytes([self._blksize]))

    def _block_download_segment(self, data: bytes) -> list[can.Message]:
        seqno = data[0] & 0x7F
        last = bool(data[0] & 0x80)
        if not 1 <= seqno <= self._blksize:
            raise SdoAbortError(SdoAbortCode.INVALID_SEQUENCE_NUMBER, f"segment {seqno} of {self._blksize}")
        if seqno == self._seq + 1:
            self._seq = seqno
            self._stall_acked = False
            self._append(data[1:8], padded=True)
            self._last_segment_seen = last
        # A segment out of order means one was lost: it is dropped, and the acknowledge
        # at the end of the sub-block names the last one received in order, from which
        # the client retransmits (CiA 301 7.2.4.3.10).
        if not (last or seqno == self._blksize):
            return []
        ackseq = self._seq
        self._seq = 0
        if self._last_segment_seen and ackseq > 0:
            self._state = _State.BLOCK_DOWNLOAD_END
        return self._send(bytes([(SCS_BLOCK_DOWNLOAD << 5) | BLOCK_ACK, ackseq, self._blksize]))

    def _block_download_end(self, data: bytes) -> list[can.Message]:
        n = (data[0] >> 2) & 0x07
        if n > len(self._buf):
            raise SdoAbortError(SdoAbortCode.LENGTH_MISMATCH, f"{n} unused bytes in the last segment")
        # The last segment always carries 7 bytes on the bus; n of them were padding.
        if n:
            del self._buf[-n:]
        if self._crc:
            (crc,) = struct.unpack_from("<H", data, 1)
            if crc != sdo_crc(self._buf):
                raise SdoAbortError(SdoAbortCode.CRC_ERROR)
        self._finish_download()
        self._reset_transfer()
        return self._send(bytes([(SCS_BLOCK_DOWNLOAD << 5) | BLOCK_END]))

    # block upload (7.2.4.3.12 .. 7.2.4.3.15)
    def _initiate_block_upload(self, data: bytes) -> list[can.Message]:
        cmd = data[0]
        blksize = data[4]
        pst = data[5]
        if not 1 <= blksize <= BLOCK_SIZE_MAX:
            raise SdoAbortError(SdoAbortCode.INVALID_BLOCK_SIZE, f"{blksize}")
        self._data = self._read()
        if pst and len(self._data) <= pst:
            # Protocol switch threshold (7.2.4.3.12): few enough bytes that the
            # expedited or segmented upload is cheaper; the server answers as for
            # an initiate upload and the client follows that protocol.
            return self._upload_response()
        self._crc = bool(cmd & 0x04)
        self._blksize = blksize
        self._pos = 0
        self._state = _State.BLOCK_UPLOAD_INITIATED
        cmd_out = (SCS_BLOCK_UPLOAD << 5) | 0x04 | 0x02 | BLOCK_INITIATE  # CRC supported, size indicated
        return self._send(_MUX.pack(cmd_out, self._index, self._sub) + struct.pack("<I", len(self._data)))

    def _block_upload_sub_block(self) -> list[can.Message]:
        out: list[can.Message] = []
        segments = block_sub_block(self._data, self._pos, self._blksize)
        for segment in segments:
            out += self._send(segment)
        self._sent_in_block = len(segments)
        self._state = _State.BLOCK_UPLOAD_SENDING
        return out

    def _block_upload_ack(self, data: bytes) -> list[can.Message]:
        ackseq, blksize = data[1], data[2]
        if ackseq > self._sent_in_block:
            raise SdoAbortError(SdoAbortCode.INVALID_SEQUENCE_NUMBER, f"ack of {ackseq} of {self._sent_in_block}")
        if not 1 <= blksize <= BLOCK_SIZE_MAX:
            raise SdoAbortError(SdoAbortCode.INVALID_BLOCK_SIZE, f"{blksize}")
        # The next sub-block starts after the last segment acknowledged, so lost
        # segments are retransmitted from there (CiA 301 7.2.4.3.13).
        self._pos += SEGMENT_BYTES * ackseq
        self._blksize = blksize
        total = len(self._data)
        if self._pos >= total and (total > 0 or ackseq > 0):
            segments = max(1, -(-total // SEGMENT_BYTES))
            n = SEGMENT_BYTES * segments - total
            # The CRC is sent even if the client's cc did not ask for it: it costs nothing,
            # and clients such as canopen's decide from the server's sc bit alone.
            crc = sdo_crc(self._data)
            self._state = _State.BLOCK_UPLOAD_END
            return self._send(bytes([(SCS_BLOCK_UPLOAD << 5) | (n << 2) | BLOCK_END]) + struct.pack("<H", crc))
        return self._block_upload_sub_block()
