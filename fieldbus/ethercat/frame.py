"""The EtherCAT frame (ETG.1000.4 / IEC 61158-4-12): Ethernet II, EtherType 0x88A4, datagrams.

Layout on the wire (all multi-byte fields little-endian except the Ethernet header)::

    dst MAC 6 | src MAC 6 | EtherType 0x88A4 (big-endian) |
    EtherCAT header 2: length bits 0..10 (bytes of datagrams), bit 11 reserved, type bits 12..15 (1) |
    datagram*: cmd 1 | idx 1 | address 4 | len 2 | IRQ 2 | data len | WKC 2
    [pad to the 60-byte Ethernet minimum]                          (FCS 4 is not stored)

The datagram's len word: bits 0..10 data length, bits 11..13 reserved, bit 14
circulating (the frame has passed a slave's loop once already), bit 15 more
datagrams follow. The address is ADP (position or station address, bytes 0..1)
and ADO (register offset, bytes 2..3), or one 32-bit logical address for the
logical commands.

Hand-written with ``struct``: no Python EtherCAT library emulates the slave side
(pysoem binds SOEM, a master, to a real NIC), and the frame is a handful of
fixed fields.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum

ETHERTYPE_ETHERCAT = 0x88A4
ECAT_TYPE_DATAGRAMS = 1
ETH_HEADER_BYTES = 14
ECAT_HEADER_BYTES = 2
DATAGRAM_HEADER_BYTES = 10
WKC_BYTES = 2
DATAGRAM_OVERHEAD_BYTES = DATAGRAM_HEADER_BYTES + WKC_BYTES
#: Ethernet frame without FCS is at least 60 bytes (64 with it); shorter payloads are padded.
ETH_MIN_FRAME_BYTES = 60
ETH_FCS_BYTES = 4
ETH_PREAMBLE_SFD_BYTES = 8
ETH_IFG_BYTES = 12
ETH_MTU = 1500
#: The datagrams of one frame: the 11-bit length field and the MTU less the EtherCAT header.
MAX_DATAGRAMS_BYTES = ETH_MTU - ECAT_HEADER_BYTES
MAX_DATAGRAM_DATA_BYTES = MAX_DATAGRAMS_BYTES - DATAGRAM_OVERHEAD_BYTES

BROADCAST_MAC = b"\xff" * 6
#: A locally administered unicast address for the emulated master's port.
MASTER_MAC = bytes.fromhex("020000000001")

_ETH = struct.Struct(">6s6sH")
_DG_HEADER = struct.Struct("<BBIHH")
_U16 = struct.Struct("<H")
_LEN_MASK = 0x07FF
_CIRCULATING = 0x4000
_MORE = 0x8000
#: A frame's layout, by the lengths of its datagrams' data: one pack for the whole frame (the
#: Ethernet header, the EtherCAT header, each datagram, the padding to the minimum). The
#: EtherType is big-endian, the rest little-endian: it is packed as the little-endian number
#: of its big-endian bytes. Every cyclic frame is encoded twice on its way (sent and back).
_FRAME_LAYOUTS: dict[tuple[int, ...], struct.Struct] = {}
_ETHERTYPE_LE = int.from_bytes(ETHERTYPE_ETHERCAT.to_bytes(2, "big"), "little")
_LAYOUTS_KEPT = 256


def _frame_layout(lengths: tuple[int, ...]) -> struct.Struct:
    fmt = "<6s6sHH" + "".join(f"BBIHH{n}sH" for n in lengths)
    size = ETH_HEADER_BYTES + ECAT_HEADER_BYTES + sum(DATAGRAM_OVERHEAD_BYTES + n for n in lengths)
    if size < ETH_MIN_FRAME_BYTES:
        fmt += f"{ETH_MIN_FRAME_BYTES - size}x"
    if len(_FRAME_LAYOUTS) >= _LAYOUTS_KEPT:
        _FRAME_LAYOUTS.clear()
    layout = _FRAME_LAYOUTS[lengths] = struct.Struct(fmt)
    return layout


class Command(IntEnum):
    """EtherCAT datagram commands (ETG.1000.4, table 'EtherCAT command types')."""

    NOP = 0
    APRD = 1  # auto-increment physical read
    APWR = 2
    APRW = 3
    FPRD = 4  # configured address physical read
    FPWR = 5
    FPRW = 6
    BRD = 7  # broadcast read
    BWR = 8
    BRW = 9
    LRD = 10  # logical memory read
    LWR = 11
    LRW = 12
    ARMW = 13  # auto-increment read, multiple write
    FRMW = 14  # configured address read, multiple write

    @property
    def is_logical(self) -> bool:
        return self in _LOGICAL

    @property
    def reads(self) -> bool:
        return self in _READS

    @property
    def writes(self) -> bool:
        return self in _WRITES


LOGICAL_COMMANDS = _LOGICAL = frozenset({Command.LRD, Command.LWR, Command.LRW})
_READS = frozenset({Command.APRD, Command.APRW, Command.FPRD, Command.FPRW, Command.BRD, Command.BRW,
                    Command.LRD, Command.LRW, Command.ARMW, Command.FRMW})
_WRITES = frozenset({Command.APWR, Command.APRW, Command.FPWR, Command.FPRW, Command.BWR, Command.BRW,
                     Command.LWR, Command.LRW, Command.ARMW, Command.FRMW})


def auto_increment_address(position: int) -> int:
    """The ADP that addresses the slave at ``position`` (0 = first) with APxx/ARMW: ``-position``."""
    if position < 0:
        raise ValueError(f"slave position {position} is negative")
    return (-position) & 0xFFFF


@dataclass
class Datagram:
    """One EtherCAT datagram. ``address`` is the 32-bit address field (ADP | ADO << 16, or logical)."""

    cmd: Command
    address: int = 0
    data: bytearray = field(default_factory=bytearray)
    idx: int = 0
    wkc: int = 0
    irq: int = 0
    circulating: bool = False

    def __post_init__(self) -> None:
        if type(self.cmd) is not Command:  # (the enum's call costs more than the rest together)
            self.cmd = Command(self.cmd)
        self.data = bytearray(self.data)
        if len(self.data) > MAX_DATAGRAM_DATA_BYTES:
            raise ValueError(f"datagram data of {len(self.data)} bytes is over {MAX_DATAGRAM_DATA_BYTES}")
        self.address &= 0xFFFFFFFF

    @classmethod
    def physical(cls, cmd: Command, adp: int, ado: int, data: bytes | int = 0, *, idx: int = 0) -> Datagram:
        """A position/station/broadcast datagram; ``data`` as bytes, or an int = that many zero bytes."""
        payload = bytearray(data)  # an int gives that many zero bytes
        return cls(Command(cmd), (adp & 0xFFFF) | (ado & 0xFFFF) << 16, payload, idx=idx)

    @classmethod
    def logical(cls, cmd: Command, logical_address: int, data: bytes | int = 0, *, idx: int = 0) -> Datagram:
        payload = bytearray(data)  # an int gives that many zero bytes
        return cls(Command(cmd), logical_address, payload, idx=idx)

    @property
    def adp(self) -> int:
        return self.address & 0xFFFF

    @adp.setter
    def adp(self, value: int) -> None:
        self.address = (self.address & 0xFFFF0000) | (value & 0xFFFF)

    @property
    def ado(self) -> int:
        return (self.address >> 16) & 0xFFFF

    @property
    def length(self) -> int:
        return len(self.data)

    @property
    def encoded_length(self) -> int:
        return DATAGRAM_OVERHEAD_BYTES + len(self.data)

    def encode(self, more: bool) -> bytes:
        word = len(self.data) | (_CIRCULATING if self.circulating else 0) | (_MORE if more else 0)
        return (_DG_HEADER.pack(int(self.cmd), self.idx & 0xFF, self.address, word, self.irq & 0xFFFF)
                + bytes(self.data) + struct.pack("<H", self.wkc & 0xFFFF))


@dataclass
class EthercatFrame:
    """An Ethernet II frame carrying EtherCAT datagrams (ECAT header type 1)."""

    datagrams: list[Datagram] = field(default_factory=list)
    dst: bytes = BROADCAST_MAC
    src: bytes = MASTER_MAC

    @property
    def datagrams_length(self) -> int:
        return sum(d.encoded_length for d in self.datagrams)

    @property
    def length(self) -> int:
        """Bytes of the Ethernet frame as stored in a capture: header, payload, padding; no FCS."""
        return max(ETH_MIN_FRAME_BYTES, ETH_HEADER_BYTES + ECAT_HEADER_BYTES + self.datagrams_length)

    def _checked_datagrams_length(self) -> int:
        n = sum(DATAGRAM_OVERHEAD_BYTES + len(d.data) for d in self.datagrams)
        if n > MAX_DATAGRAMS_BYTES:
            raise ValueError(f"{n} bytes of datagrams do not fit one frame (at most {MAX_DATAGRAMS_BYTES})")
        return n

    def checked_length(self) -> int:
        """:attr:`length`, raising ValueError as :meth:`encode` does when the datagrams do not fit."""
        return max(ETH_MIN_FRAME_BYTES, ETH_HEADER_BYTES + ECAT_HEADER_BYTES + self._checked_datagrams_length())

    def encode(self) -> bytes:
        """The frame's bytes (padded to the Ethernet minimum): :meth:`encode_by_datagram`'s, in
        one pack of the frame's layout."""
        n = self._checked_datagrams_length()
        dgs = self.datagrams
        lengths = tuple([len(d.data) for d in dgs])
        layout = _FRAME_LAYOUTS.get(lengths)
        if layout is None:
            layout = _frame_layout(lengths)
        args: list[object] = [self.dst, self.src, _ETHERTYPE_LE, n | ECAT_TYPE_DATAGRAMS << 12]
        last = len(dgs) - 1
        for i, d in enumerate(dgs):
            word = len(d.data) | (_CIRCULATING if d.circulating else 0) | (_MORE if i < last else 0)
            args += (d.cmd, d.idx & 0xFF, d.address, word, d.irq & 0xFFFF, d.data, d.wkc & 0xFFFF)
        return layout.pack(*args)

    def encode_by_datagram(self) -> bytes:
        """The frame's bytes, datagram by datagram (:meth:`Datagram.encode`): the reference
        :meth:`encode` is held to (tests/ethercat/test_frame.py)."""
        n = self._checked_datagrams_length()
        body = b"".join(d.encode(i + 1 < len(self.datagrams)) for i, d in enumerate(self.datagrams))
        raw = _ETH.pack(self.dst, self.src, ETHERTYPE_ETHERCAT) + _U16.pack(n | ECAT_TYPE_DATAGRAMS << 12) + body
        return raw.ljust(ETH_MIN_FRAME_BYTES, b"\x00")

    def copy_on_wire(self) -> EthercatFrame:
        """What :meth:`decode` makes of :meth:`encode`'s bytes, made from the fields (the bus hands
        every frame it sends to the slaves as such a copy): the same datagrams, with the header
        fields cut to their widths on the wire."""
        out = []
        for dg in self.datagrams:
            cmd = dg.cmd
            if type(cmd) is not Command or len(dg.data) > MAX_DATAGRAM_DATA_BYTES:
                out.append(Datagram(cmd, dg.address, dg.data, idx=dg.idx & 0xFF, wkc=dg.wkc & 0xFFFF,
                                    irq=dg.irq & 0xFFFF, circulating=dg.circulating))
                continue
            # Datagram(...) with its __post_init__'s steps done here (the command is one, the
            # length within bounds): one object and its dict, every datagram of every frame
            copy = _new(Datagram)
            copy.__dict__.update(cmd=cmd, address=dg.address & 0xFFFFFFFF, data=bytearray(dg.data),
                                 idx=dg.idx & 0xFF, wkc=dg.wkc & 0xFFFF, irq=dg.irq & 0xFFFF,
                                 circulating=dg.circulating)
            out.append(copy)
        return EthercatFrame(out, bytes(self.dst), bytes(self.src))

    @classmethod
    def decode(cls, raw: bytes | bytearray) -> EthercatFrame:
        """Parse a frame; a malformed one raises ValueError naming the field."""
        raw = bytes(raw)
        if len(raw) < ETH_HEADER_BYTES + ECAT_HEADER_BYTES:
            raise ValueError(f"frame of {len(raw)} bytes is shorter than the Ethernet and EtherCAT headers")
        dst, src, ethertype = _ETH.unpack_from(raw)
        if ethertype != ETHERTYPE_ETHERCAT:
            raise ValueError(f"EtherType 0x{ethertype:04X} is not EtherCAT (0x88A4)")
        (hdr,) = struct.unpack_from("<H", raw, ETH_HEADER_BYTES)
        length, ftype = hdr & _LEN_MASK, hdr >> 12
        if ftype != ECAT_TYPE_DATAGRAMS:
            raise ValueError(f"EtherCAT header type {ftype} is not 1 (datagrams)")
        pos = ETH_HEADER_BYTES + ECAT_HEADER_BYTES
        end = pos + length
        if end > len(raw):
            raise ValueError(f"EtherCAT header length {length} runs past the frame ({len(raw)} bytes)")
        datagrams: list[Datagram] = []
        while True:
            if pos + DATAGRAM_OVERHEAD_BYTES > end:
                raise ValueError(f"datagram {len(datagrams)} header runs past the EtherCAT length")
            cmd, idx, address, word, irq = _DG_HEADER.unpack_from(raw, pos)
            n = word & _LEN_MASK
            data_at = pos + DATAGRAM_HEADER_BYTES
            if data_at + n + WKC_BYTES > end:
                raise ValueError(f"datagram {len(datagrams)} of {n} bytes runs past the EtherCAT length")
            try:
                command = Command(cmd)
            except ValueError:
                raise ValueError(f"datagram {len(datagrams)}: unknown command {cmd}") from None
            (wkc,) = struct.unpack_from("<H", raw, data_at + n)
            datagrams.append(Datagram(command, address, bytearray(raw[data_at:data_at + n]), idx=idx, wkc=wkc,
                                      irq=irq, circulating=bool(word & _CIRCULATING)))
            pos = data_at + n + WKC_BYTES
            if not word & _MORE:
                break
        return cls(datagrams, dst, src)


_new = object.__new__


def wire_bytes(frame_length: int) -> int:
    """Bytes a frame occupies on the wire: preamble+SFD 8, frame (padded to 60), FCS 4, inter-frame gap 12."""
    return ETH_PREAMBLE_SFD_BYTES + max(frame_length, ETH_MIN_FRAME_BYTES) + ETH_FCS_BYTES + ETH_IFG_BYTES


def wire_time_ns(frame_length: int, bitrate: float = 100e6) -> int:
    """Time on the wire of a frame of ``frame_length`` bytes (no FCS), including preamble and IFG."""
    return round(wire_bytes(frame_length) * 8 * 1e9 / bitrate)
