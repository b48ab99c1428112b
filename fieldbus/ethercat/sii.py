"""The slave information interface (SII): the ESC's EEPROM, its contents and its register interface.

ETG.1000.6 5.4 (SII), ETG.2010 (SII categories), ETG.1000.4 (EEPROM registers 0x0500-0x050F).

**Contents.** Word addresses of the fixed part::

    0x00 PDI control | 0x01 PDI configuration | 0x02 SYNC impulse length (10 ns) | 0x03 PDI config 2 |
    0x04 configured station alias | 0x05..0x06 reserved | 0x07 checksum (CRC-8 of bytes 0..13) |
    0x08 vendor ID | 0x0A product code | 0x0C revision | 0x0E serial number (32 bits each) |
    0x10..0x13 delays, reserved | 0x14/0x15 bootstrap receive mailbox offset/size |
    0x16/0x17 bootstrap send mailbox | 0x18/0x19 standard receive mailbox (SM0) offset/size |
    0x1A/0x1B standard send mailbox (SM1) | 0x1C mailbox protocols (bit 2 CoE) |
    0x3E EEPROM size (KiBit - 1) | 0x3F version (1) | 0x40.. categories

Each category is a type word, a size word (in words) and its data; type 0xFFFF ends the list.
The ones written here: strings (10), general (30), FMMU (40), SyncManager (41), TxPDO (50),
RxPDO (51), distributed clocks (60). The checksum is CRC-8 with polynomial x^8 + x^2 + x + 1 and
initial value 0xFF over words 0..6 (IEC 61158-6-12 5.4); the ESC loads the configuration area
(station alias, PDI control, SYNC impulse length) at power-on only when it matches.

**Consistency.** :class:`SlaveDescription` is the one description of the device, built from its
object dictionary (0x1018 identity, 0x1008 name, the PDO mappings assigned in 0x1C12/0x1C13): the
SII image (:func:`encode_sii`) and the ESI file (:mod:`fieldbus.ethercat.esi`) are both written
from it, so they cannot disagree with each other or with the OD the slave serves over CoE.

**Register interface** (:class:`EepromInterface`): 0x0500 EEPROM configuration (offer to PDI,
force ECAT access), 0x0501 PDI access state, 0x0502 control/status (bit 0 write enable, bit 6
"8-byte read", bits 8..10 command: 1 read, 2 write, 4 reload; bit 11 checksum error, bit 12
device information not loaded, bit 13 missing acknowledge / invalid command, bit 14 write
without write enable, bit 15 busy), 0x0504 word address, 0x0508 data (8 bytes read, 2 written).
A command takes the time of its I2C transfer; while it runs, busy is set and another command is
ignored. No Python library emulates an ESC's EEPROM, so this is hand-written from the register
description.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from fieldbus.cia301.device import IDENTITY, MANUFACTURER_DEVICE_NAME
from fieldbus.cia301.od import ObjectDictionary
from fieldbus.cia301.pdo_map import split_entry

# --- fixed part, word addresses -------------------------------------------------------------
WORD_PDI_CONTROL = 0x00
WORD_SYNC_IMPULSE = 0x02
WORD_STATION_ALIAS = 0x04
WORD_CHECKSUM = 0x07
WORD_VENDOR_ID = 0x08
WORD_PRODUCT_CODE = 0x0A
WORD_REVISION = 0x0C
WORD_SERIAL = 0x0E
WORD_STD_RX_MAILBOX = 0x18
WORD_STD_TX_MAILBOX = 0x1A
WORD_MAILBOX_PROTOCOL = 0x1C
WORD_SIZE = 0x3E
WORD_VERSION = 0x3F
WORD_FIRST_CATEGORY = 0x40

MAILBOX_PROTOCOL_COE = 0x0004

CAT_STRINGS = 10
CAT_GENERAL = 30
CAT_FMMU = 40
CAT_SYNCM = 41
CAT_TXPDO = 50
CAT_RXPDO = 51
CAT_DC = 60
CAT_END = 0xFFFF

# General category, CoE details (byte 5)
COE_SDO = 0x01
COE_SDO_INFO = 0x02
COE_PDO_ASSIGN = 0x04
COE_PDO_CONFIG = 0x08
COE_UPLOAD_AT_STARTUP = 0x10
COE_COMPLETE_ACCESS = 0x20

FMMU_UNUSED, FMMU_OUTPUTS, FMMU_INPUTS, FMMU_SM_STATUS = 0, 1, 2, 3
SM_TYPE_UNUSED, SM_TYPE_MBX_OUT, SM_TYPE_MBX_IN, SM_TYPE_OUTPUTS, SM_TYPE_INPUTS = 0, 1, 2, 3, 4

#: PDI control 0x05 = SPI slave: an application processor behind the ESC (a drive's DSP);
#: high byte (0x0141, ESC configuration): DC SYNC out unit and DC latch in unit enabled.
DEFAULT_PDI_CONTROL = 0x0C05
#: SYNC0 impulse length in 10 ns units: 1 us.
DEFAULT_SYNC_IMPULSE_10NS = 100


def sii_crc(data: bytes | bytearray) -> int:
    """CRC-8, x^8 + x^2 + x + 1, initial 0xFF, not reflected: the SII checksum of words 0..6."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


@dataclass(frozen=True)
class PdoEntryDescription:
    index: int
    subindex: int
    bit_length: int
    data_type: int  # CiA 301 / ETG data type code; 0 for a gap
    name: str


@dataclass(frozen=True)
class PdoDescription:
    index: int  # 0x1600.. (RxPDO) or 0x1A00.. (TxPDO)
    sm: int  # the SyncManager it is assigned to by default (2 outputs, 3 inputs); 0xFF not assigned
    name: str
    entries: tuple[PdoEntryDescription, ...]

    @property
    def bit_length(self) -> int:
        return sum(e.bit_length for e in self.entries)


@dataclass(frozen=True)
class SmDescription:
    start: int
    length: int
    control: int
    enable: int
    type: int

    @property
    def name(self) -> str:
        return {SM_TYPE_MBX_OUT: "MBoxOut", SM_TYPE_MBX_IN: "MBoxIn", SM_TYPE_OUTPUTS: "Outputs",
                SM_TYPE_INPUTS: "Inputs"}.get(self.type, "Unused")


@dataclass(frozen=True)
class DcMode:
    """One synchronisation mode (ESI <Dc><OpMode>, SII category 60): AssignActivate is the value the
    master writes to 0x0980/0x0981 (0x0300: cyclic unit + SYNC0 active; 0: SyncManager mode)."""

    name: str
    description: str
    assign_activate: int
    cycle_time_sync0_ns: int = 0
    shift_time_sync0_ns: int = 0


@dataclass(frozen=True)
class SlaveDescription:
    """What the SII and the ESI file say about one device; built from its OD by :func:`describe`."""

    vendor_id: int
    product_code: int
    revision: int
    serial: int
    name: str
    vendor_name: str
    group_type: str
    group_name: str
    order_code: str
    profile_no: int
    mailbox_out: tuple[int, int]  # SM0 start, length
    mailbox_in: tuple[int, int]  # SM1 start, length
    coe_details: int
    sms: tuple[SmDescription, ...]
    fmmus: tuple[int, ...]
    rx_pdos: tuple[PdoDescription, ...]
    tx_pdos: tuple[PdoDescription, ...]
    dc_modes: tuple[DcMode, ...]
    station_alias: int = 0
    pdi_control: int = DEFAULT_PDI_CONTROL
    sync_impulse_10ns: int = DEFAULT_SYNC_IMPULSE_10NS
    #: Mailbox protocols of word 0x1C (CoE only).
    mailbox_protocols: int = MAILBOX_PROTOCOL_COE
    ebus_current_ma: int = 0
    extra: dict[str, str] = field(default_factory=dict)


MAILBOX_OUT_START = 0x1000
MAILBOX_IN_START = 0x1080
MAILBOX_BYTES = 128
OUTPUTS_START = 0x1100
INPUTS_START = 0x1180

SM_CONTROL_MBX_OUT = 0x26  # mailbox, ECAT writes, PDI interrupt
SM_CONTROL_MBX_IN = 0x22  # mailbox, ECAT reads, PDI interrupt
SM_CONTROL_OUTPUTS = 0x64  # buffered, ECAT writes, PDI interrupt, watchdog
SM_CONTROL_INPUTS = 0x20  # buffered, ECAT reads, PDI interrupt

DC_SYNC0 = DcMode("DC", "DC-Synchron (SYNC0)", 0x0300)
FREE_RUN = DcMode("SM", "SM-Synchron (free run)", 0x0000)


def _pdo_description(od: ObjectDictionary, index: int, sm: int, *, rx: bool) -> PdoDescription:
    rec = od[index]
    n = int(rec[0].get())
    entries = []
    for k in range(1, n + 1):
        obj, sub, bits = split_entry(int(rec[k].get()))
        if obj == 0 or (obj < 0x1000 and obj not in od):  # a dummy entry (CiA 301 7.4.7.1) or gap
            entries.append(PdoEntryDescription(0, 0, bits, 0, ""))
            continue
        var = od.find(obj, sub)
        entries.append(PdoEntryDescription(obj, sub, bits, int(var.data_type), var.name))
    kind = "RxPDO" if rx else "TxPDO"
    return PdoDescription(index, sm, f"{kind} {(index & 0x1FF) + 1}", tuple(entries))


def _assigned(od: ObjectDictionary, assign_index: int) -> list[int]:
    if assign_index not in od:
        return []
    entry = od[assign_index]
    return [int(entry[k].get()) for k in range(1, int(entry[0].get()) + 1)]


def describe(od: ObjectDictionary, *, vendor_name: str = "servonet", group_type: str = "ServoDrives",
             group_name: str = "Servo drives", order_code: str = "", profile_no: int = 402,
             station_alias: int = 0, dc: bool = True, name: str | None = None) -> SlaveDescription:
    """The device as its OD defines it: identity from 0x1018, name from 0x1008 (or ``name``: the
    product's, when 0x1008 names the unit), the PDOs assigned in 0x1C12/0x1C13 and their mapping
    (the defaults: call this before a master re-maps), the mailbox and SyncManager layout the ESC
    model uses."""
    identity = od[IDENTITY]
    if name is None:
        name = str(od.get(MANUFACTURER_DEVICE_NAME)) if MANUFACTURER_DEVICE_NAME in od else "servonet device"
    rx_indices = _assigned(od, 0x1C12)
    tx_indices = _assigned(od, 0x1C13)
    rx = tuple(_pdo_description(od, i, 2, rx=True) for i in rx_indices)
    tx = tuple(_pdo_description(od, i, 3, rx=False) for i in tx_indices)
    out_bytes = sum(p.bit_length for p in rx) // 8
    in_bytes = sum(p.bit_length for p in tx) // 8
    sms = (
        SmDescription(MAILBOX_OUT_START, MAILBOX_BYTES, SM_CONTROL_MBX_OUT, 0x01, SM_TYPE_MBX_OUT),
        SmDescription(MAILBOX_IN_START, MAILBOX_BYTES, SM_CONTROL_MBX_IN, 0x01, SM_TYPE_MBX_IN),
        SmDescription(OUTPUTS_START, out_bytes, SM_CONTROL_OUTPUTS, 0x01 if out_bytes else 0x00, SM_TYPE_OUTPUTS),
        SmDescription(INPUTS_START, in_bytes, SM_CONTROL_INPUTS, 0x01 if in_bytes else 0x00, SM_TYPE_INPUTS),
    )
    return SlaveDescription(
        vendor_id=int(identity[1].get()), product_code=int(identity[2].get()),
        revision=int(identity[3].get()), serial=int(identity[4].get()) if 4 in identity else 0,
        name=name, vendor_name=vendor_name, group_type=group_type, group_name=group_name,
        order_code=order_code or f"{vendor_name}-{int(identity[2].get()):X}", profile_no=profile_no,
        mailbox_out=(MAILBOX_OUT_START, MAILBOX_BYTES), mailbox_in=(MAILBOX_IN_START, MAILBOX_BYTES),
        coe_details=COE_SDO | COE_SDO_INFO | COE_PDO_ASSIGN | COE_PDO_CONFIG | COE_COMPLETE_ACCESS,
        sms=sms, fmmus=(FMMU_OUTPUTS, FMMU_INPUTS, FMMU_SM_STATUS),
        rx_pdos=rx, tx_pdos=tx, dc_modes=(DC_SYNC0, FREE_RUN) if dc else (FREE_RUN,),
        station_alias=station_alias,
    )


# --- the image ------------------------------------------------------------------------------------
class _Strings:
    """The strings category: index 1.. in order of first use (index 0 = no string)."""

    def __init__(self) -> None:
        self.items: list[bytes] = []

    def index(self, text: str) -> int:
        if not text:
            return 0
        raw = text.encode("latin-1", "replace")[:255]
        if raw not in self.items:
            if len(self.items) == 255:
                raise ValueError("more than 255 SII strings")
            self.items.append(raw)
        return self.items.index(raw) + 1

    def encode(self) -> bytes:
        return bytes([len(self.items)]) + b"".join(bytes([len(s)]) + s for s in self.items)


def _category(kind: int, data: bytes) -> bytes:
    if len(data) % 2:
        data += b"\x00"
    return struct.pack("<HH", kind, len(data) // 2) + data


def _pdo_category(pdos: Sequence[PdoDescription], strings: _Strings) -> bytes:
    out = b""
    for p in pdos:
        # index, entries, SM, DC sync, name, flags (bit 4: fixed content when the mapping is read-only)
        out += struct.pack("<HBBBBH", p.index, len(p.entries), p.sm, 0, strings.index(p.name), 0)
        for e in p.entries:
            out += struct.pack("<HBBBBH", e.index, e.subindex, strings.index(e.name), e.data_type,
                               e.bit_length, 0)
    return out


def encode_sii(desc: SlaveDescription) -> bytes:
    """The EEPROM image, in bytes (little-endian words), padded to a power-of-two KiBit size."""
    strings = _Strings()
    name_idx = strings.index(desc.name)  # string 1: SOEM takes the slave's name from it
    group_idx = strings.index(desc.group_type)
    order_idx = strings.index(desc.order_code)
    general = bytearray(32)
    general[0] = group_idx
    general[1] = 0  # image
    general[2] = order_idx
    general[3] = name_idx
    general[5] = desc.coe_details
    general[6] = 0  # FoE
    general[7] = 0  # EoE
    general[8] = 0  # SoE channels
    general[9] = 1 if desc.profile_no == 402 else 0  # DS402 channels
    general[11] = 0x01  # flags: bit 0 "enable SAFE-OP" (the device has an application)
    struct.pack_into("<h", general, 12, desc.ebus_current_ma)
    general[14] = group_idx
    general[16] = 0x11  # physical ports 0 and 1: MII (4 bits per port), ports 2/3 unused
    fmmu = bytes(desc.fmmus)
    syncm = b"".join(struct.pack("<HHBBBB", sm.start, sm.length, sm.control, 0, sm.enable, sm.type)
                     for sm in desc.sms)
    dc = b""
    for mode in desc.dc_modes:
        dc += struct.pack("<IIIHHHBB4x", mode.cycle_time_sync0_ns, mode.shift_time_sync0_ns, 0, 0,
                          mode.assign_activate, 1, strings.index(mode.name), strings.index(mode.description))
    tx = _pdo_category(desc.tx_pdos, strings)
    rx = _pdo_category(desc.rx_pdos, strings)
    categories = (_category(CAT_STRINGS, strings.encode()) + _category(CAT_GENERAL, bytes(general))
                  + _category(CAT_FMMU, fmmu) + _category(CAT_SYNCM, syncm)
                  + (_category(CAT_TXPDO, tx) if desc.tx_pdos else b"")
                  + (_category(CAT_RXPDO, rx) if desc.rx_pdos else b"")
                  + (_category(CAT_DC, dc) if dc else b"") + struct.pack("<H", CAT_END))
    head = bytearray(2 * WORD_FIRST_CATEGORY)
    struct.pack_into("<HHHH", head, 0, desc.pdi_control, 0, desc.sync_impulse_10ns, 0)
    struct.pack_into("<H", head, 2 * WORD_STATION_ALIAS, desc.station_alias & 0xFFFF)
    struct.pack_into("<IIII", head, 2 * WORD_VENDOR_ID, desc.vendor_id, desc.product_code, desc.revision,
                     desc.serial)
    struct.pack_into("<HHHHH", head, 2 * WORD_STD_RX_MAILBOX, desc.mailbox_out[0], desc.mailbox_out[1],
                     desc.mailbox_in[0], desc.mailbox_in[1], desc.mailbox_protocols)
    total = len(head) + len(categories)
    kibit = 1
    while kibit * 128 < total:
        kibit *= 2
    struct.pack_into("<HH", head, 2 * WORD_SIZE, kibit - 1, 1)
    head[2 * WORD_CHECKSUM] = sii_crc(bytes(head[:14]))
    image = bytes(head) + categories
    return image.ljust(kibit * 128, b"\xff")


def config_area_valid(image: bytes | bytearray) -> bool:
    """Whether the checksum of words 0..6 in word 7 matches (what the ESC checks at power-on)."""
    return len(image) >= 16 and image[2 * WORD_CHECKSUM] == sii_crc(image[:14])


# --- the register interface ---------------------------------------------------------------------
EEP_CONFIG = 0x0500
EEP_PDI_ACCESS = 0x0501
EEP_CONTROL = 0x0502
EEP_ADDRESS = 0x0504
EEP_DATA = 0x0508
EEP_END = 0x0510

ESTAT_WRITE_ENABLE = 0x0001
ESTAT_READ_8_BYTES = 0x0040
ESTAT_TWO_ADDRESS_BYTES = 0x0080
ESTAT_COMMAND_MASK = 0x0700
ESTAT_CHECKSUM_ERROR = 0x0800
ESTAT_NOT_LOADED = 0x1000
ESTAT_ACK_ERROR = 0x2000
ESTAT_WRITE_ENABLE_ERROR = 0x4000
ESTAT_BUSY = 0x8000
ESTAT_ERRORS = ESTAT_ACK_ERROR | ESTAT_WRITE_ENABLE_ERROR

CMD_IDLE, CMD_READ, CMD_WRITE, CMD_RELOAD = 0x0, 0x1, 0x2, 0x4

#: I2C clock of the EEPROM bus; a command's busy time is the bits it moves at this rate.
I2C_CLOCK_HZ = 400_000


def _i2c_ns(n_bytes: int) -> int:
    # start, device address, two address bytes, repeated start, device address, data; 9 bits a byte
    return (4 + n_bytes) * 9 * 1_000_000_000 // I2C_CLOCK_HZ


class EepromInterface:
    """The ESC's EEPROM registers in front of an SII image; ``mem`` is the ESC's register memory.

    :meth:`written` is called after the master wrote into 0x0500..0x050F, :meth:`refresh` before a
    read of it (busy ends with time). The PDI never takes the EEPROM here, so ECAT always has it.
    """

    def __init__(self, image: bytes, mem: bytearray) -> None:
        self.image = bytearray(image)
        self.mem = mem
        self._busy_until_ns = 0
        self._status = ESTAT_READ_8_BYTES | (ESTAT_TWO_ADDRESS_BYTES if len(image) > 2048 else 0)
        self._pending: int | None = None
        self._pending_data: bytes | None = None
        #: Called after a reload command, when the configuration area was read again.
        self.on_reload: Callable[[], None] | None = None
        self.loaded = config_area_valid(self.image)
        if not self.loaded:
            self._status |= ESTAT_CHECKSUM_ERROR | ESTAT_NOT_LOADED
        self._show(0)

    def word(self, address: int) -> int:
        """Word ``address`` of the EEPROM; 0xFFFF (erased) beyond the image."""
        at = 2 * address
        if at + 2 > len(self.image):
            return 0xFFFF
        return int.from_bytes(self.image[at:at + 2], "little")

    def _read_bytes(self, address: int, n: int) -> bytes:
        return b"".join(self.word(address + k).to_bytes(2, "little") for k in range(n // 2))

    def _show(self, now_ns: int) -> None:
        busy = now_ns < self._busy_until_ns
        status = self._status | (ESTAT_BUSY if busy else 0)
        if busy and self._pending is not None:
            status |= self._pending << 8
        struct.pack_into("<H", self.mem, EEP_CONTROL, status)
        self.mem[EEP_PDI_ACCESS] = 0

    def refresh(self, now_ns: int) -> None:
        if self._pending is not None and now_ns >= self._busy_until_ns:
            if self._pending_data is not None:  # the data registers hold the word when busy ends
                self.mem[EEP_DATA:EEP_END] = self._pending_data
                self._pending_data = None
            if self._pending == CMD_RELOAD and self.on_reload is not None:
                self.on_reload()
            self._pending = None
        self._show(now_ns)

    def written(self, lo: int, data: bytes, now_ns: int) -> None:
        """The master wrote ``data`` at ``lo`` (inside 0x0500..0x050F)."""
        self.refresh(now_ns)
        busy = now_ns < self._busy_until_ns
        for i, byte in enumerate(data):
            at = lo + i
            if at == EEP_CONFIG:
                self.mem[at] = byte & 0x03
            elif EEP_ADDRESS <= at < EEP_DATA + 2 and not busy:  # address, and the 2 data bytes of a write
                self.mem[at] = byte
        if lo <= EEP_CONTROL + 1 and lo + len(data) > EEP_CONTROL + 1 and not busy:
            control = int.from_bytes(self._merged(lo, data, EEP_CONTROL, 2), "little")
            self._command(control, now_ns)
        self._show(now_ns)

    def _merged(self, lo: int, data: bytes, at: int, n: int) -> bytes:
        cur = bytearray(self.mem[at:at + n])
        for i in range(n):
            j = at + i - lo
            if 0 <= j < len(data):
                cur[i] = data[j]
        return bytes(cur)

    def _command(self, control: int, now_ns: int) -> None:
        cmd = (control >> 8) & 0x07
        write_enable = bool(control & ESTAT_WRITE_ENABLE)
        if cmd == CMD_IDLE:
            self._status &= ~ESTAT_ERRORS  # the master clears the error bits with a NOP
            return
        self._status &= ~ESTAT_ERRORS
        address = int.from_bytes(self.mem[EEP_ADDRESS:EEP_ADDRESS + 4], "little")
        if cmd == CMD_READ:
            self._pending_data = self._read_bytes(address, 8)
            self._start(cmd, now_ns, 8)
        elif cmd == CMD_WRITE:
            if not write_enable:
                self._status |= ESTAT_WRITE_ENABLE_ERROR
                return
            if 2 * address + 2 > len(self.image):
                self._status |= ESTAT_ACK_ERROR  # no EEPROM cell answers there
                return
            self.image[2 * address:2 * address + 2] = self.mem[EEP_DATA:EEP_DATA + 2]
            self._start(cmd, now_ns, 2)
        elif cmd == CMD_RELOAD:
            self.loaded = config_area_valid(self.image)
            self._status &= ~(ESTAT_CHECKSUM_ERROR | ESTAT_NOT_LOADED)
            if not self.loaded:
                self._status |= ESTAT_CHECKSUM_ERROR | ESTAT_NOT_LOADED
            self._start(cmd, now_ns, 16)
        else:
            self._status |= ESTAT_ACK_ERROR  # an invalid command

    def _start(self, cmd: int, now_ns: int, n_bytes: int) -> None:
        self._pending = cmd
        self._busy_until_ns = now_ns + _i2c_ns(n_bytes)
