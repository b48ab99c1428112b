"""A reader of SII EEPROM images for the tests, written from ETG.1000.6 5.4 / ETG.2010 (not from
:mod:`fieldbus.ethercat.sii`, whose encoder it checks): the fixed words and the categories."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field


@dataclass
class SiiPdoEntry:
    index: int
    subindex: int
    name: str
    data_type: int
    bit_length: int


@dataclass
class SiiPdo:
    index: int
    sm: int
    name: str
    entries: list[SiiPdoEntry] = field(default_factory=list)


@dataclass
class Sii:
    words: list[int]
    strings: list[str]
    general: bytes
    fmmu: bytes
    sms: list[tuple[int, int, int, int, int]]  # start, length, control, enable, type
    tx_pdos: list[SiiPdo]
    rx_pdos: list[SiiPdo]
    dc: list[tuple[int, int, int]]  # cycle time 0, assign activate, name
    categories: list[int]

    def u32(self, word: int) -> int:
        return self.words[word] | self.words[word + 1] << 16

    def string(self, idx: int) -> str:
        return self.strings[idx - 1] if 0 < idx <= len(self.strings) else ""


def read_sii(image: bytes) -> Sii:
    words = list(struct.unpack(f"<{len(image) // 2}H", image[: len(image) // 2 * 2]))
    at = 0x40
    strings: list[str] = []
    general = fmmu = b""
    sms: list[tuple[int, int, int, int, int]] = []
    tx: list[SiiPdo] = []
    rx: list[SiiPdo] = []
    dc: list[tuple[int, int, int]] = []
    cats: list[int] = []
    while at + 1 < len(words) and words[at] != 0xFFFF:
        kind, size = words[at], words[at + 1]
        if 2 * (at + 2 + size) > len(image):
            break  # a category past the end of what was read
        data = image[2 * (at + 2): 2 * (at + 2 + size)]
        cats.append(kind)
        if kind == 10:
            n, pos = data[0], 1
            for _ in range(n):
                length = data[pos]
                strings.append(data[pos + 1: pos + 1 + length].decode("latin-1"))
                pos += 1 + length
        elif kind == 30:
            general = data
        elif kind == 40:
            fmmu = data
        elif kind == 41:
            for k in range(0, len(data) - 7, 8):
                start, length, control, _status, enable, sm_type = struct.unpack_from("<HHBBBB", data, k)
                sms.append((start, length, control, enable, sm_type))
        elif kind in (50, 51):
            pos = 0
            while pos + 8 <= len(data):
                index, n, sm, _dc, name_idx, _flags = struct.unpack_from("<HBBBBH", data, pos)
                pos += 8
                pdo = SiiPdo(index, sm, str(name_idx))
                for _ in range(n):
                    e_index, e_sub, e_name, e_type, e_bits, _ = struct.unpack_from("<HBBBBH", data, pos)
                    pos += 8
                    pdo.entries.append(SiiPdoEntry(e_index, e_sub, str(e_name), e_type, e_bits))
                (tx if kind == 50 else rx).append(pdo)
        elif kind == 60:
            for k in range(0, len(data) - 23, 24):
                cycle0 = struct.unpack_from("<I", data, k)[0]
                # cycle 0, shift 0, shift 1 (UDINT), SYNC1 factor (INT), AssignActivate (UINT) at 14,
                # SYNC0 factor, then name and description string indices at 18/19
                assign = struct.unpack_from("<H", data, k + 14)[0]
                dc.append((cycle0, assign, data[k + 18]))
        at += 2 + size
    sii = Sii(words, strings, general, fmmu, sms, tx, rx, dc, cats)
    for pdo in (*tx, *rx):  # names were kept as string indices until the strings were known
        pdo.name = sii.string(int(pdo.name))
        for e in pdo.entries:
            e.name = sii.string(int(e.name))
    return sii


def crc8_augmented(data: bytes) -> int:
    """The SII checksum by the other textbook method: the message shifted through the register
    bit by bit, then eight zero bits; initial register 0x48, the augmented-form equivalent of a
    direct initial value of 0xFF (polynomial x^8 + x^2 + x + 1)."""
    reg = 0x48
    for byte in data + b"\x00":
        for i in range(8):
            top = reg & 0x80
            reg = ((reg << 1) | ((byte >> (7 - i)) & 1)) & 0xFF
            if top:
                reg ^= 0x07
    return reg


def read_eeprom_via_registers(bus, position: int, *, limit_bytes: int = 4096) -> bytes:  # noqa: ANN001
    """The SII of the slave at ``position`` as a master reads it (ETG.1000.4 0x0502..0x050F): read
    command and word address to 0x0502, wait while busy (bit 15), 8 bytes from 0x0508; on a
    :class:`SimClock` bus, time advances while the EEPROM works. Stops after the end category."""
    from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame, auto_increment_address

    adp = auto_increment_address(position)

    def one(dg: Datagram) -> Datagram:
        back = bus.transfer(EthercatFrame([dg]))
        assert back is not None and back.datagrams[0].wkc == 1, f"EEPROM access of slave {position} failed"
        return back.datagrams[0]

    def read8(word: int) -> bytes:
        one(Datagram.physical(Command.APWR, adp, 0x0502, struct.pack("<HI", 0x0100, word)))
        for _ in range(1000):
            status = struct.unpack("<H", one(Datagram.physical(Command.APRD, adp, 0x0502, 2)).data)[0]
            if not status & 0x8000:
                break
            bus.clock.advance(50e-6)
        assert status & 0x0040, "the ESC announces 8-byte reads (0x0502 bit 6)"
        assert not status & 0x7800, f"EEPROM error bits 0x{status:04X}"
        return bytes(one(Datagram.physical(Command.APRD, adp, 0x0508, 8)).data)

    image = bytearray()
    while len(image) < limit_bytes:
        image += read8(len(image) // 2)
        if len(image) >= 0x80 + 4:
            words = list(struct.unpack(f"<{len(image) // 2}H", bytes(image)))
            # complete when the walk of the categories met the end marker inside what was read
            at = 0x40
            while at + 1 < len(words) and words[at] != 0xFFFF:
                at += 2 + words[at + 1]
            if at < len(words) and words[at] == 0xFFFF and 2 * at + 2 <= len(image):
                break
    return bytes(image)
