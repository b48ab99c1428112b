"""The SDO client (CiA 301, 7.2.4): the master's side of expedited, segmented and block transfers.

:class:`SdoClient` is a pure state machine in the ``Service`` shape: starting a
transfer returns the first frames to send, ``on_frame`` continues it, and
``process(now_ns)`` aborts it with 0x05040000 when the server stays silent for
``timeout_s``. The outcome is an event, :class:`SdoTransferDone` or
:class:`SdoTransferAborted`.

:class:`fieldbus.aio.AsyncSdoClient` wraps it for asyncio code (``await upload(...)``
on a clock), raising :class:`SdoClientError` on abort.

Why not ``canopen.SdoClient``: it blocks a thread on a queue with wall-clock
timeouts, so it cannot run on simulated time or inside the master's event loop.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import Enum, auto

import can

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.cobid import FunctionCode, check_node_id
from fieldbus.cia301.sdo_server import (
    BLOCK_ACK,
    BLOCK_END,
    BLOCK_INITIATE,
    BLOCK_SIZE_MAX,
    BLOCK_UPLOAD_START,
    CCS_BLOCK_DOWNLOAD,
    CCS_BLOCK_UPLOAD,
    CCS_DOWNLOAD_SEGMENT,
    CCS_INITIATE_DOWNLOAD,
    CCS_INITIATE_UPLOAD,
    CCS_UPLOAD_SEGMENT,
    CS_ABORT,
    SCS_BLOCK_DOWNLOAD,
    SCS_BLOCK_UPLOAD,
    SCS_DOWNLOAD_SEGMENT,
    SCS_INITIATE_DOWNLOAD,
    SCS_INITIATE_UPLOAD,
    SCS_UPLOAD_SEGMENT,
    SEGMENT_BYTES,
    abort_frame,
    block_sub_block,
    sdo_crc,
)
from fieldbus.cia301.service import Event, Service, frame
from fieldbus.clock import s_to_ns

_MUX = struct.Struct("<BHB")


@dataclass(frozen=True)
class SdoTransferDone(Event):
    """A transfer completed; ``data`` is what was uploaded (empty for a download)."""

    node_id: int
    index: int
    subindex: int
    upload: bool
    data: bytes = b""


@dataclass(frozen=True)
class SdoTransferAborted(Event):
    """A transfer ended with an abort code, sent by the server (``by_server``) or by us."""

    node_id: int
    index: int
    subindex: int
    upload: bool
    code: int
    by_server: bool


class SdoClientError(Exception):
    """An SDO transfer the master asked for was aborted (by either side)."""

    def __init__(self, code: int, node_id: int = 0, index: int = 0, subindex: int = 0) -> None:
        self.code = int(code)
        self.node_id = node_id
        self.index = index
        self.subindex = subindex
        try:
            name = SdoAbortCode(self.code).name
        except ValueError:
            name = "UNKNOWN"
        super().__init__(
            f"node {node_id}: SDO transfer of 0x{index:04X}:{subindex:02X} aborted "
            f"with 0x{self.code:08X} ({name})"
        )


class _State(Enum):
    IDLE = auto()
    UPLOAD_INITIATE = auto()
    UPLOAD_SEGMENT = auto()
    DOWNLOAD_INITIATE = auto()
    DOWNLOAD_SEGMENT = auto()
    BLOCK_UPLOAD_INITIATE = auto()
    BLOCK_UPLOAD_RECEIVING = auto()
    BLOCK_UPLOAD_END = auto()
    BLOCK_DOWNLOAD_INITIATE = auto()
    BLOCK_DOWNLOAD_ACK = auto()
    BLOCK_DOWNLOAD_END = auto()


class SdoClient(Service):
    """One SDO client channel to the default server of ``node_id``.

    ``block_size`` is the number of segments per sub-block asked for in a block
    upload (1..127); ``protocol_switch_threshold`` is the ``pst`` of the block
    upload request: a server may answer objects of at most that many bytes with
    an expedited or segmented upload instead (0 disables the switch).
    """

    def __init__(
        self,
        node_id: int,
        timeout_s: float = 1.0,
        *,
        block_size: int = BLOCK_SIZE_MAX,
        protocol_switch_threshold: int = 0,
        crc: bool = True,
        cob_id_tx: int | None = None,
        cob_id_rx: int | None = None,
    ) -> None:
        super().__init__()
        self.node_id = check_node_id(node_id)
        if not 1 <= block_size <= BLOCK_SIZE_MAX:
            raise ValueError(f"SDO block size {block_size} is outside 1..{BLOCK_SIZE_MAX}")
        if not 0 <= protocol_switch_threshold <= 0xFF:
            raise ValueError(f"SDO protocol switch threshold {protocol_switch_threshold} is outside 0..255")
        self.timeout_s = timeout_s
        self.block_size = block_size
        self.protocol_switch_threshold = protocol_switch_threshold
        self.crc = crc
        #: client -> server (0x600 + node) and server -> client (0x580 + node)
        self.cob_id_tx = int(FunctionCode.SDO_RX) + node_id if cob_id_tx is None else cob_id_tx
        self.cob_id_rx = int(FunctionCode.SDO_TX) + node_id if cob_id_rx is None else cob_id_rx
        self._reset()

    def _reset(self) -> None:
        self._state = _State.IDLE
        self._index = 0
        self._sub = 0
        self._upload = False
        self._data = b""  # download payload
        self._buf = bytearray()  # upload reception
        self._size: int | None = None
        self._toggle = 0
        self._pos = 0
        self._deadline_ns: int | None = None
        self._crc_used = False
        self._blksize = 0
        self._seq = 0
        self._sent_in_block = 0
        self._last_segment_seen = False

    @property
    def busy(self) -> bool:
        return self._state is not _State.IDLE

    def next_deadline_ns(self) -> int | None:
        return self._deadline_ns

    # --- starting transfers -------------------------------------------------
    def _start(self, index: int, sub: int, upload: bool, now_ns: int) -> None:
        if self.busy:
            raise RuntimeError(
                f"node {self.node_id}: SDO client is busy with 0x{self._index:04X}:{self._sub:02X}"
            )
        if not (0 <= index <= 0xFFFF and 0 <= sub <= 0xFF):
            raise ValueError(f"node {self.node_id}: no such OD address 0x{index:X}:{sub:X}")
        self._reset()
        self._index, self._sub, self._upload = index, sub, upload
        self._deadline_ns = now_ns + s_to_ns(self.timeout_s)

    def upload(self, index: int, sub: int, now_ns: int, block: bool = False) -> list[can.Message]:
        """Start reading index:sub; returns the frames to send."""
        self._start(index, sub, True, now_ns)
        if block:
            self._state = _State.BLOCK_UPLOAD_INITIATE
            cmd = (CCS_BLOCK_UPLOAD << 5) | (0x04 if self.crc else 0) | BLOCK_INITIATE
            return self._send(_MUX.pack(cmd, index, sub) + bytes([self.block_size, self.protocol_switch_threshold]))
        self._state = _State.UPLOAD_INITIATE
        return self._send(_MUX.pack(CCS_INITIATE_UPLOAD << 5, index, sub))

    def download(
        self,
        index: int,
        sub: int,
        data: bytes,
        now_ns: int,
        force_segmented: bool = False,
        block: bool = False,
    ) -> list[can.Message]:
        """Start writing ``data`` to index:sub; returns the frames to send."""
        data = bytes(data)
        self._start(index, sub, False, now_ns)
        self._data = data
        size = struct.pack("<I", len(data))
        if block:
            self._state = _State.BLOCK_DOWNLOAD_INITIATE
            cmd = (CCS_BLOCK_DOWNLOAD << 5) | (0x04 if self.crc else 0) | 0x02 | BLOCK_INITIATE
            return self._send(_MUX.pack(cmd, index, sub) + size)
        self._state = _State.DOWNLOAD_INITIATE
        if 0 < len(data) <= 4 and not force_segmented:
            cmd = (CCS_INITIATE_DOWNLOAD << 5) | ((4 - len(data)) << 2) | 0x02 | 0x01
            self._pos = len(data)
            return self._send(_MUX.pack(cmd, index, sub) + data)
        return self._send(_MUX.pack((CCS_INITIATE_DOWNLOAD << 5) | 0x01, index, sub) + size)

    def abort(self, code: int, now_ns: int) -> list[can.Message]:
        """Abort the transfer in progress from the application side."""
        if not self.busy:
            return []
        return self._abort(code)

    # --- helpers ------------------------------------------------------------
    def _send(self, payload: bytes) -> list[can.Message]:
        return [frame(self.cob_id_tx, payload.ljust(8, b"\x00"))]

    def _finish(self, data: bytes = b"") -> None:
        self.events.append(SdoTransferDone(self.node_id, self._index, self._sub, self._upload, data))
        self._reset()

    def _abort(self, code: int) -> list[can.Message]:
        self.events.append(
            SdoTransferAborted(self.node_id, self._index, self._sub, self._upload, int(code), False)
        )
        out = [abort_frame(self.cob_id_tx, self._index, self._sub, code)]
        self._reset()
        return out

    def _check_mux(self, data: bytes) -> None:
        _, index, sub = _MUX.unpack_from(data)
        if (index, sub) != (self._index, self._sub):
            raise SdoAbortError(SdoAbortCode.GENERAL_ERROR, f"answer for 0x{index:04X}:{sub:02X}")

    def process(self, now_ns: int) -> list[can.Message]:
        if self._deadline_ns is not None and now_ns >= self._deadline_ns:
            return self._abort(SdoAbortCode.SDO_PROTOCOL_TIMED_OUT)
        return []

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if (
            self._state is _State.IDLE
            or msg.arbitration_id != self.cob_id_rx
            or msg.is_extended_id
            or msg.is_remote_frame
            or msg.dlc != 8  # as the server: SDO frames have eight bytes (CiA 301 7.2.4.3)
            or len(msg.data) != 8
        ):
            return []
        data = bytes(msg.data)
        if data[0] == CS_ABORT << 5:
            _, _, _, code = struct.unpack_from("<BHBI", data)
            self.events.append(
                SdoTransferAborted(self.node_id, self._index, self._sub, self._upload, code, True)
            )
            self._reset()
            return []
        self._deadline_ns = now_ns + s_to_ns(self.timeout_s)
        try:
            return self._dispatch(data)
        except SdoAbortError as exc:
            return self._abort(exc.code)

    # --- the protocol -------------------------------------------------------
    def _dispatch(self, data: bytes) -> list[can.Message]:
        cmd = data[0]
        scs = cmd >> 5
        st = self._state
        if st is _State.BLOCK_UPLOAD_RECEIVING:
            return self._block_upload_segment(data)
        if st is _State.UPLOAD_INITIATE and scs == SCS_INITIATE_UPLOAD:
            return self._upload_initiated(data)
        if st is _State.BLOCK_UPLOAD_INITIATE and scs == SCS_INITIATE_UPLOAD:
            return self._upload_initiated(data)  # the server used the protocol switch
        if st is _State.UPLOAD_SEGMENT and scs == SCS_UPLOAD_SEGMENT:
            return self._upload_segment(data)
        if st is _State.DOWNLOAD_INITIATE and scs == SCS_INITIATE_DOWNLOAD:
            self._check_mux(data)
            return self._next_download_segment()
        if st is _State.DOWNLOAD_SEGMENT and scs == SCS_DOWNLOAD_SEGMENT:
            if (cmd >> 4) & 1 != self._toggle:
                raise SdoAbortError(SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED)
            self._toggle ^= 1
            return self._next_download_segment()
        if st is _State.BLOCK_UPLOAD_INITIATE and scs == SCS_BLOCK_UPLOAD and cmd & 0x01 == BLOCK_INITIATE:
            self._check_mux(data)
            self._size = struct.unpack_from("<I", data, 4)[0] if cmd & 0x02 else None
            self._crc_used = self.crc and bool(cmd & 0x04)
            self._blksize = self.block_size
            self._seq = 0
            self._state = _State.BLOCK_UPLOAD_RECEIVING
            return self._send(bytes([(CCS_BLOCK_UPLOAD << 5) | BLOCK_UPLOAD_START]))
        if st is _State.BLOCK_UPLOAD_END and scs == SCS_BLOCK_UPLOAD and cmd & 0x01 == BLOCK_END:
            return self._block_upload_end(data)
        if st is _State.BLOCK_DOWNLOAD_INITIATE and scs == SCS_BLOCK_DOWNLOAD and cmd & 0x03 == BLOCK_INITIATE:
            self._check_mux(data)
            self._crc_used = self.crc and bool(cmd & 0x04)
            self._blksize = self._checked_block_size(data[4])
            self._pos = 0
            return self._block_download_sub_block()
        if st is _State.BLOCK_DOWNLOAD_ACK and scs == SCS_BLOCK_DOWNLOAD and cmd & 0x03 == BLOCK_ACK:
            return self._block_download_ack(data)
        if st is _State.BLOCK_DOWNLOAD_END and scs == SCS_BLOCK_DOWNLOAD and cmd & 0x03 == BLOCK_END:
            self._finish()
            return []
        raise SdoAbortError(SdoAbortCode.COMMAND_SPECIFIER_INVALID, f"0x{cmd:02X} in {st.name}")

    @staticmethod
    def _checked_block_size(blksize: int) -> int:
        if not 1 <= blksize <= BLOCK_SIZE_MAX:
            raise SdoAbortError(SdoAbortCode.INVALID_BLOCK_SIZE, f"{blksize}")
        return blksize

    # expedited / segmented upload
    def _upload_initiated(self, data: bytes) -> list[can.Message]:
        self._check_mux(data)
        cmd = data[0]
        if cmd & 0x02:  # expedited
            n = 4 - ((cmd >> 2) & 0x03) if cmd & 0x01 else 4
            self._finish(data[4:4 + n])
            return []
        self._size = struct.unpack_from("<I", data, 4)[0] if cmd & 0x01 else None
        self._buf = bytearray()
        self._toggle = 0
        self._state = _State.UPLOAD_SEGMENT
        return self._send(bytes([(CCS_UPLOAD_SEGMENT << 5)]))

    def _upload_segment(self, data: bytes) -> list[can.Message]:
        cmd = data[0]
        if (cmd >> 4) & 1 != self._toggle:
            raise SdoAbortError(SdoAbortCode.TOGGLE_BIT_NOT_ALTERNATED)
        n = (cmd >> 1) & 0x07
        self._buf += data[1:8 - n]
        if self._size is not None and len(self._buf) > self._size:
            raise SdoAbortError(SdoAbortCode.LENGTH_TOO_HIGH, f"more than the {self._size} bytes indicated")
        if cmd & 0x01:
            if self._size is not None and len(self._buf) != self._size:
                raise SdoAbortError(SdoAbortCode.LENGTH_MISMATCH)
            self._finish(bytes(self._buf))
            return []
        self._toggle ^= 1
        return self._send(bytes([(CCS_UPLOAD_SEGMENT << 5) | (self._toggle << 4)]))

    # segmented download
    def _next_download_segment(self) -> list[can.Message]:
        if self._state is _State.DOWNLOAD_INITIATE:
            self._state = _State.DOWNLOAD_SEGMENT
            self._toggle = 0
            if self._pos and self._pos == len(self._data):  # it was expedited
                self._finish()
                return []
        elif self._pos >= len(self._data):
            self._finish()
            return []
        chunk = self._data[self._pos:self._pos + SEGMENT_BYTES]
        self._pos += len(chunk)
        last = self._pos >= len(self._data)
        cmd = (CCS_DOWNLOAD_SEGMENT << 5) | (self._toggle << 4) | ((SEGMENT_BYTES - len(chunk)) << 1) | int(last)
        if last:
            self._pos = len(self._data) + 1  # the next acknowledge ends the transfer
        return self._send(bytes([cmd]) + chunk)

    # block upload
    def _block_upload_segment(self, data: bytes) -> list[can.Message]:
        seqno = data[0] & 0x7F
        last = bool(data[0] & 0x80)
        if seqno == self._seq + 1:
            self._seq = seqno
            self._buf += data[1:8]
            self._last_segment_seen = last
        # Out-of-order segments are dropped; the acknowledge names the last one in
        # order and the server resends from there (CiA 301 7.2.4.3.13).
        if not (last or seqno >= self._blksize):
            return []
        ackseq, self._seq = self._seq, 0
        if self._last_segment_seen:
            self._state = _State.BLOCK_UPLOAD_END
        return self._send(bytes([(CCS_BLOCK_UPLOAD << 5) | BLOCK_ACK, ackseq, self._blksize]))

    def _block_upload_end(self, data: bytes) -> list[can.Message]:
        n = (data[0] >> 2) & 0x07
        if n > len(self._buf):
            raise SdoAbortError(SdoAbortCode.LENGTH_MISMATCH, f"{n} unused bytes")
        if n:
            del self._buf[-n:]
        if self._size is not None and len(self._buf) != self._size:
            raise SdoAbortError(SdoAbortCode.LENGTH_MISMATCH, f"{len(self._buf)} of {self._size} bytes")
        if self._crc_used:
            (crc,) = struct.unpack_from("<H", data, 1)
            if crc != sdo_crc(self._buf):
                raise SdoAbortError(SdoAbortCode.CRC_ERROR)
        out = self._send(bytes([(CCS_BLOCK_UPLOAD << 5) | BLOCK_END]))
        self._finish(bytes(self._buf))
        return out

    # block download
    def _block_download_sub_block(self) -> list[can.Message]:
        out: list[can.Message] = []
        segments = block_sub_block(self._data, self._pos, self._blksize)
        for segment in segments:
            out += self._send(segment)
        self._sent_in_block = len(segments)
        self._state = _State.BLOCK_DOWNLOAD_ACK
        return out

    def _block_download_ack(self, data: bytes) -> list[can.Message]:
        ackseq = data[1]
        if ackseq > self._sent_in_block:
            raise SdoAbortError(SdoAbortCode.INVALID_SEQUENCE_NUMBER, f"ack of {ackseq} of {self._sent_in_block}")
        self._blksize = self._checked_block_size(data[2])
        self._pos += SEGMENT_BYTES * ackseq
        total = len(self._data)
        if self._pos >= total and (total > 0 or ackseq > 0):
            segments = max(1, -(-total // SEGMENT_BYTES))
            n = SEGMENT_BYTES * segments - total
            crc = sdo_crc(self._data) if self._crc_used else 0
            self._state = _State.BLOCK_DOWNLOAD_END
            return self._send(bytes([(CCS_BLOCK_DOWNLOAD << 5) | (n << 2) | BLOCK_END]) + struct.pack("<H", crc))
        return self._block_download_sub_block()
