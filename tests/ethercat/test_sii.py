"""The SII EEPROM of the emulated ESC: contents (ETG.1000.6 5.4, ETG.2010 categories) and the EEPROM
registers 0x0500..0x050F (ETG.1000.4), read by a master's datagrams on simulated time.

The image is read back the way a master does (``sii_reader``, written from the specification, not
from the encoder) and checked against the drive's object dictionary.
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from sii_reader import crc8_augmented, read_eeprom_via_registers, read_sii  # noqa: E402

from drives.node import DriveConfig, DriveNode  # noqa: E402
from fieldbus.clock import SimClock  # noqa: E402
from fieldbus.ethercat.bus import EthercatBus  # noqa: E402
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame, auto_increment_address  # noqa: E402
from fieldbus.ethercat.node_host import SlaveNodeHost  # noqa: E402
from fieldbus.ethercat.slave import EthercatSlave  # noqa: E402

NODE_ID = 7
PRODUCT = "servonet CiA 402 drive"


@pytest.fixture(scope="module")
def drive_line() -> tuple[EthercatBus, SlaveNodeHost]:
    clock = SimClock()
    bus = EthercatBus(clock)
    drive = DriveNode(NODE_ID, DriveConfig(device_name=f"{PRODUCT} Z"))
    host = SlaveNodeHost(drive, clock, product_name=PRODUCT)
    bus.attach(host.slave)
    return bus, host


def one(bus: EthercatBus, dg: Datagram) -> Datagram:
    back = bus.transfer(EthercatFrame([dg]))
    assert back is not None
    return back.datagrams[0]


def status(bus: EthercatBus, pos: int = 0) -> int:
    return struct.unpack("<H", one(bus, Datagram.physical(Command.APRD, auto_increment_address(pos), 0x0502, 2)).data)[0]


def command(bus: EthercatBus, control: int, word: int = 0, pos: int = 0) -> int:
    dg = one(bus, Datagram.physical(Command.APWR, auto_increment_address(pos), 0x0502, struct.pack("<HI", control, word)))
    return dg.wkc


def test_contents_match_the_od(drive_line) -> None:  # noqa: ANN001
    """Words 0x08..0x0F = 0x1018:01..04 (CiA 301 7.5.2.21); string 1 names the product; mailbox words
    0x18..0x1C = the SM0/SM1 entries of category 41, CoE (bit 2); general category: CoE details SDO,
    SDO info, PDO assign, PDO config, complete access; SM2/SM3 as long as the PDOs; categories 50/51
    = the mapping 0x1A00/0x1600 of the OD (index, sub-index, bit length, data type, name);
    category 60 offers DC SYNC0 (AssignActivate 0x0300) and SM-synchronous (0)."""
    bus, host = drive_line
    od = host.node.device.od
    sii = read_sii(read_eeprom_via_registers(bus, 0))
    assert [sii.u32(w) for w in (0x08, 0x0A, 0x0C, 0x0E)] == [od.get(0x1018, k) for k in (1, 2, 3, 4)]
    assert sii.u32(0x0E) == NODE_ID  # serial number = the unit's node ID
    assert sii.words[0x04] == NODE_ID  # configured station alias
    assert sii.string(1) == PRODUCT and od.get(0x1008) == f"{PRODUCT} Z"
    assert sii.string(sii.general[3]) == PRODUCT  # NameIdx
    mbx_out, mbx_in = sii.sms[0], sii.sms[1]
    assert (sii.words[0x18], sii.words[0x19]) == mbx_out[:2] and mbx_out[2] == 0x26 and mbx_out[4] == 1
    assert (sii.words[0x1A], sii.words[0x1B]) == mbx_in[:2] and mbx_in[2] == 0x22 and mbx_in[4] == 2
    assert sii.words[0x1C] & 0x0004  # CoE
    assert sii.general[5] == 0x01 | 0x02 | 0x04 | 0x08 | 0x20
    assert sii.fmmu[:3] == bytes([1, 2, 3])  # outputs, inputs, SyncManager status
    for pdos, assign, sm_type in ((sii.rx_pdos, 0x1C12, 3), (sii.tx_pdos, 0x1C13, 4)):
        assert [p.index for p in pdos] == [od.get(assign, k) for k in range(1, od.get(assign, 0) + 1)]
        for pdo in pdos:
            entries = [od.get(pdo.index, k) for k in range(1, od.get(pdo.index, 0) + 1)]
            assert [(e.index, e.subindex, e.bit_length) for e in pdo.entries] == \
                [(v >> 16, (v >> 8) & 0xFF, v & 0xFF) for v in entries]
            for e in pdo.entries:
                var = od.find(e.index, e.subindex)
                assert (e.data_type, e.name) == (int(var.data_type), var.name)
        sm = next(s for s in sii.sms if s[4] == sm_type)
        assert sm[1] == sum(e.bit_length for p in pdos for e in p.entries) // 8 == 8
    assert [p.entries[0].index for p in sii.rx_pdos] == [0x6040]  # controlword first
    assert sorted(assign for _cycle, assign, _name in sii.dc) == [0x0000, 0x0300]
    assert sii.categories == [10, 30, 40, 41, 50, 51, 60]
    assert sii.words[0x3F] == 1  # SII version


def test_checksum_of_the_configuration_area(drive_line) -> None:  # noqa: ANN001
    """Word 7, low byte: CRC-8 (x^8 + x^2 + x + 1, initial 0xFF) of bytes 0..13, checked here with
    the augmented-register form of the algorithm."""
    bus, host = drive_line
    image = host.slave.sii
    assert image[14] == crc8_augmented(image[:14])
    assert one(bus, Datagram.physical(Command.APRD, 0, 0x0012, 2)).data == struct.pack("<H", NODE_ID)
    assert one(bus, Datagram.physical(Command.APRD, 0, 0x0110, 2)).data[0] & 0x01  # PDI operational


def test_read_four_or_eight_bytes_busy_while_the_eeprom_works(drive_line) -> None:  # noqa: ANN001
    """A read command sets busy (bit 15) for its I2C transfer, the data registers hold the words once
    it ends; 8 bytes are offered (bit 6), a master may take the first 4."""
    bus, host = drive_line
    image = host.slave.sii
    assert command(bus, 0x0100, 0x0008) == 1
    st = status(bus)
    assert st & 0x8000 and st & 0x0700 == 0x0100  # busy, executing a read
    assert command(bus, 0x0100, 0x000C) == 1  # ignored while busy
    bus.clock.advance(0.001)
    st = status(bus)
    assert not st & 0x8000 and st & 0x0040 and not st & 0x7800
    eight = one(bus, Datagram.physical(Command.APRD, 0, 0x0508, 8)).data
    four = one(bus, Datagram.physical(Command.APRD, 0, 0x0508, 4)).data
    assert bytes(eight) == image[16:24] and bytes(four) == image[16:20]  # words 8..11, not 12..


def test_error_bits_and_their_clearing(drive_line) -> None:  # noqa: ANN001
    """Write without write enable: bit 14; an undefined command (3): bit 13; a NOP clears them; a write
    with enable (bit 0) changes the word, and a reload with a broken checksum sets bit 11 and bit 12
    and clears DL status bit 0 (PDI operational) until a reload finds the checksum right again."""
    bus, host = drive_line
    original = host.slave.sii[:16]
    one(bus, Datagram.physical(Command.APWR, 0, 0x0508, struct.pack("<H", 0x1234)))
    command(bus, 0x0200, 0x0005)
    assert status(bus) & 0x4000
    command(bus, 0x0000)
    assert not status(bus) & 0x7800
    command(bus, 0x0300, 0x0005)
    assert status(bus) & 0x2000
    command(bus, 0x0000)
    command(bus, 0x0201, 0x0005)  # word 5 is reserved: the checksum covers it
    bus.clock.advance(0.001)
    assert not status(bus) & 0x7800
    command(bus, 0x0400)
    bus.clock.advance(0.001)
    st = status(bus)
    assert st & 0x0800 and st & 0x1000
    assert not one(bus, Datagram.physical(Command.APRD, 0, 0x0110, 2)).data[0] & 0x01
    # put the word back and reload: loaded again
    one(bus, Datagram.physical(Command.APWR, 0, 0x0508, original[10:12]))
    command(bus, 0x0201, 0x0005)
    bus.clock.advance(0.001)
    command(bus, 0x0400)
    bus.clock.advance(0.001)
    assert not status(bus) & 0x1800
    assert one(bus, Datagram.physical(Command.APRD, 0, 0x0110, 2)).data[0] & 0x01
    assert host.slave.sii[:16] == original


def test_a_broken_checksum_keeps_the_configuration_area_out(make_line) -> None:  # noqa: ANN001
    """ETG.1000.6 5.4: at power-on the ESC takes the station alias (word 4) only from a configuration
    area whose checksum matches; otherwise 0x0502 shows bits 11/12 and the alias stays 0."""
    line = make_line(1)
    image = bytearray(line.slaves[0].sii)
    image[2 * 4:2 * 4 + 2] = struct.pack("<H", 0x0042)
    good = EthercatSlave(line.devices[0], sii=bytes(image[:14]) + bytes([crc8_augmented(bytes(image[:14]))])
                         + bytes(image[15:]))
    bad = EthercatSlave(line.devices[0], sii=bytes(image))
    assert good.read_register(0x0012, 2) == 0x0042
    assert bad.read_register(0x0012, 2) == 0
    assert bad.read_register(0x0502, 2) & 0x1800 == 0x1800
