"""CoE, CANopen over EtherCAT (ETG.1000.6, 5.6): the mailbox carrying our CiA 301 SDO server.

Mailbox header (6 bytes, little-endian; ETG.1000.4/.6 "mailbox header")::

    length 2 (bytes of service data after this header) | address 2 (station address of the source) |
    channel bits 0..5, priority bits 6..7 | type bits 0..3 (3 = CoE), counter bits 4..6 (1..7, 0 = no repeat check)

CoE header (2 bytes): number bits 0..8, service bits 12..15 (2 SDO request, 3 SDO
response, 1 emergency, 8 SDO information). The SDO service starts with the 8 bytes of the CiA 301
SDO frame (ETG.1000.6 5.6.2), and may carry more: the SDO requests go to a
:class:`~fieldbus.ethercat.coe_sdo.CoeSdoServer` on the device's own object dictionary (normal,
segmented with mailbox-sized segments, complete access), and the SDO information requests to
:class:`~fieldbus.ethercat.coe_sdo.SdoInformation` on the same OD. It is the OD of the CAN node, with
the same access, length and range checks, so both buses refuse a write with the same abort code.

The master's mailbox is SyncManager 0 (master -> slave) and the slave's is
SyncManager 1 (slave -> master); :mod:`fieldbus.ethercat.slave` implements their
buffer rules.
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

from fieldbus.cia301.od import Variable
from fieldbus.cia301.sdo_server import SdoServer
from fieldbus.ethercat.coe_sdo import CoeSdoServer, SdoInformation, WriteGuard

MAILBOX_HEADER_BYTES = 6
COE_HEADER_BYTES = 2
SDO_BYTES = 8
#: A mailbox holding one CoE SDO: 6 + 2 + 8 bytes.
COE_SDO_MAILBOX_BYTES = MAILBOX_HEADER_BYTES + COE_HEADER_BYTES + SDO_BYTES

_MBX = struct.Struct("<HHBB")


class MailboxType(IntEnum):
    ERR = 0
    AOE = 1
    EOE = 2
    COE = 3
    FOE = 4
    SOE = 5
    VOE = 15


class CoeService(IntEnum):
    EMERGENCY = 1
    SDO_REQUEST = 2
    SDO_RESPONSE = 3
    TXPDO = 4
    RXPDO = 5
    TXPDO_REMOTE_REQUEST = 6
    RXPDO_REMOTE_REQUEST = 7
    SDO_INFORMATION = 8


class MailboxError(IntEnum):
    """Mailbox error reply details (ETG.1000.6, table "Error Reply Service Data")."""

    SYNTAX = 0x0001
    UNSUPPORTED_PROTOCOL = 0x0002
    INVALID_CHANNEL = 0x0003
    SERVICE_NOT_SUPPORTED = 0x0004
    INVALID_HEADER = 0x0005
    SIZE_TOO_SHORT = 0x0006


@dataclass(frozen=True)
class Mailbox:
    """One mailbox message: header fields and its service data."""

    type: int
    data: bytes
    address: int = 0
    channel: int = 0
    priority: int = 0
    counter: int = 0

    def encode(self, size: int | None = None) -> bytes:
        """The bytes of the mailbox, padded to ``size`` (the SyncManager length) if given."""
        raw = _MBX.pack(len(self.data), self.address & 0xFFFF,
                        (self.channel & 0x3F) | (self.priority & 0x03) << 6,
                        (self.type & 0x0F) | (self.counter & 0x07) << 4) + self.data
        if size is not None:
            if len(raw) > size:
                raise ValueError(f"mailbox of {len(raw)} bytes does not fit a {size}-byte SyncManager")
            raw = raw.ljust(size, b"\x00")
        return raw

    @classmethod
    def decode(cls, raw: bytes | bytearray) -> Mailbox:
        raw = bytes(raw)
        if len(raw) < MAILBOX_HEADER_BYTES:
            raise ValueError(f"mailbox of {len(raw)} bytes is shorter than its 6-byte header")
        length, address, chp, tc = _MBX.unpack_from(raw)
        if MAILBOX_HEADER_BYTES + length > len(raw):
            raise ValueError(f"mailbox length {length} runs past the {len(raw)}-byte buffer")
        return cls(tc & 0x0F, raw[MAILBOX_HEADER_BYTES:MAILBOX_HEADER_BYTES + length], address,
                   chp & 0x3F, chp >> 6, (tc >> 4) & 0x07)


def coe_header(service: CoeService, number: int = 0) -> bytes:
    return struct.pack("<H", (number & 0x01FF) | (int(service) & 0x0F) << 12)


def split_coe(data: bytes) -> tuple[int, int, bytes]:
    """(service, number, payload) of CoE service data."""
    if len(data) < COE_HEADER_BYTES:
        raise ValueError(f"CoE data of {len(data)} bytes is shorter than its 2-byte header")
    (word,) = struct.unpack_from("<H", data)
    return word >> 12, word & 0x01FF, data[COE_HEADER_BYTES:]


def sdo_request(payload: bytes, *, counter: int = 0, address: int = 0) -> Mailbox:
    """A CoE SDO request mailbox carrying an 8-byte CiA 301 SDO client frame."""
    return Mailbox(MailboxType.COE, coe_header(CoeService.SDO_REQUEST) + bytes(payload).ljust(SDO_BYTES, b"\x00"),
                   address=address, counter=counter)


def sdo_response(payload: bytes, *, counter: int = 0, address: int = 0) -> Mailbox:
    return Mailbox(MailboxType.COE, coe_header(CoeService.SDO_RESPONSE) + bytes(payload).ljust(SDO_BYTES, b"\x00"),
                   address=address, counter=counter)


def emergency(payload: bytes, *, counter: int = 0, address: int = 0) -> Mailbox:
    """A CoE emergency (service 1): the 8 bytes of the CiA 301 EMCY (error code, error register, 5 data)."""
    return Mailbox(MailboxType.COE, coe_header(CoeService.EMERGENCY) + bytes(payload).ljust(SDO_BYTES, b"\x00"),
                   address=address, counter=counter)


def mailbox_error(detail: MailboxError, *, counter: int = 0) -> Mailbox:
    """An error reply (mailbox type 0, service 0x01 "mailbox command", ETG.1000.6 5.3)."""
    return Mailbox(MailboxType.ERR, struct.pack("<HH", 0x01, int(detail)), counter=counter)


class CoeServer:
    """The slave's CoE endpoint: mailbox requests in, mailbox responses queued for SyncManager 1.

    ``sdo`` is the CAN node's SDO server: its node ID and its OD (the CoE SDO server works on that
    OD). ``write_guard`` refuses writes in the present AL state; ``preop_only`` tells the SDO
    information which objects are writable in PRE-OP only.

    A repeated request (same non-zero counter as the previous one, the master's
    retry after losing our answer) is answered again with the previous responses
    instead of being run twice (ETG.1000.4, mailbox "counter").
    """

    def __init__(self, sdo: SdoServer, station_address: int = 0, *, write_guard: WriteGuard | None = None,
                 preop_only: Callable[[Variable], bool] | None = None) -> None:
        self.sdo = sdo
        self.sdo_server = CoeSdoServer(sdo.od, timeout_s=sdo.timeout_s, write_guard=write_guard)
        self.info = SdoInformation(sdo.od, preop_only)
        self.station_address = station_address
        self.outbox: deque[Mailbox] = deque()
        self._counter = 0
        self._last_request_counter = 0
        self._last_responses: list[Mailbox] = []

    def _next_counter(self) -> int:
        self._counter = self._counter % 7 + 1
        return self._counter

    def reset(self) -> None:
        """Back to INIT: mailboxes are emptied, the counters restart."""
        self.outbox.clear()
        self._counter = 0
        self._last_request_counter = 0
        self._last_responses = []
        self.sdo_server = CoeSdoServer(self.sdo.od, timeout_s=self.sdo_server.timeout_s,
                                       write_guard=self.sdo_server.write_guard)

    def on_mailbox(self, raw: bytes, now_ns: int, *, reply_bytes: int | None = None) -> None:
        """A complete SyncManager 0 buffer written by the master; ``reply_bytes`` is the size of the
        slave's mailbox (SM1), which bounds what one response carries (default: the request's size)."""
        capacity = (reply_bytes if reply_bytes is not None else len(raw)) - MAILBOX_HEADER_BYTES - COE_HEADER_BYTES
        try:
            mbx = Mailbox.decode(raw)
        except ValueError:
            self._queue([mailbox_error(MailboxError.SIZE_TOO_SHORT)])
            return
        if mbx.counter and mbx.counter == self._last_request_counter and self._last_responses:
            self.outbox.extend(self._last_responses)
            return
        self._last_request_counter = mbx.counter
        if mbx.type != MailboxType.COE:
            self._remember([mailbox_error(MailboxError.UNSUPPORTED_PROTOCOL)])
            return
        try:
            service, _, payload = split_coe(mbx.data)
        except ValueError:
            self._remember([mailbox_error(MailboxError.SIZE_TOO_SHORT)])
            return
        if service == CoeService.SDO_REQUEST:
            if len(payload) < SDO_BYTES:
                self._remember([mailbox_error(MailboxError.SIZE_TOO_SHORT)])
                return
            answer = self.sdo_server.request(payload, now_ns, capacity=capacity)
            self._remember([] if answer is None else [self._wrap(answer)])
            return
        if service == CoeService.SDO_INFORMATION:
            fragments = self.info.request(payload, capacity=capacity - COE_HEADER_BYTES)
            self._remember([Mailbox(MailboxType.COE, coe_header(CoeService.SDO_INFORMATION) + f)
                            for f in fragments])
            return
        self._remember([mailbox_error(MailboxError.SERVICE_NOT_SUPPORTED)])

    def emergency(self, payload: bytes) -> None:
        """Queue a CoE emergency carrying the 8-byte EMCY ``payload`` (ETG.1000.6, 5.6.4)."""
        self._queue([emergency(payload, address=self.station_address)])

    def process(self, now_ns: int) -> None:
        """Time passes: an SDO transfer the master left hanging is aborted (0x05040000)."""
        answer = self.sdo_server.process(now_ns)
        if answer is not None:
            self._queue([self._wrap(answer)])

    def next_deadline_ns(self) -> int | None:
        return self.sdo_server.next_deadline_ns()

    def _wrap(self, payload: bytes) -> Mailbox:
        if payload[0] == 0x80:
            # ETG.1000.6 5.6.2.7: "Abort SDO Transfer" is an SDO *request* (CoE service 2) whichever
            # side sends it; a master (SOEM) tells it from a response by that.
            return sdo_request(payload, counter=0, address=self.station_address)
        return sdo_response(payload, counter=0, address=self.station_address)

    def _remember(self, responses: list[Mailbox]) -> None:
        numbered = self._queue(responses)
        self._last_responses = numbered

    def _queue(self, responses: list[Mailbox]) -> list[Mailbox]:
        numbered = [Mailbox(m.type, m.data, self.station_address, m.channel, m.priority, self._next_counter())
                    for m in responses]
        self.outbox.extend(numbered)
        return numbered
