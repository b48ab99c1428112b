"""The EtherCAT Slave Information (ESI) file of an emulated device (ETG.2000).

A master's configuration tool (TwinCAT, the IgH ``ethercat`` tool's ``xml``, a ros2 EtherCAT
configuration) describes the devices of a line offline from their ESI files: vendor, device type
(product code and revision), its SyncManagers and FMMUs, the mailbox and its CoE features, the
PDOs with their entries, the distributed-clocks operation modes, the EEPROM's configuration data.

:func:`esi_xml` writes it from the same :class:`~fieldbus.ethercat.sii.SlaveDescription` the SII
EEPROM image is encoded from (:func:`~fieldbus.ethercat.sii.encode_sii`), so what a tool reads
offline is what the slave serves online. One ``<Device>`` per distinct device type; units that
differ only by serial number and station alias (what each unit's EEPROM holds for itself) are one
type. Written with :mod:`xml.etree.ElementTree` (the standard library's XML writer); there is no
ESI library on PyPI to lean on.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import replace

from fieldbus.cia301.od import DataType
from fieldbus.ethercat.sii import PdoDescription, SlaveDescription, encode_sii

ESI_VERSION = "1.11"
#: ETG.2000 base data type names of the CoE data types.
ESI_TYPE_NAMES: dict[int, str] = {
    DataType.BOOLEAN: "BOOL",
    DataType.INTEGER8: "SINT",
    DataType.INTEGER16: "INT",
    DataType.INTEGER32: "DINT",
    DataType.INTEGER64: "LINT",
    DataType.UNSIGNED8: "USINT",
    DataType.UNSIGNED16: "UINT",
    DataType.UNSIGNED32: "UDINT",
    DataType.UNSIGNED64: "ULINT",
    DataType.REAL32: "REAL",
    DataType.REAL64: "LREAL",
}
FMMU_NAMES = {1: "Outputs", 2: "Inputs", 3: "MBoxState"}


def hex_value(value: int, digits: int = 8) -> str:
    """ETG.2000's hexadecimal notation: ``#x`` followed by the digits."""
    return f"#x{value:0{digits}X}"


def parse_esi_int(text: str) -> int:
    """An ESI number: ``#x1A00`` or decimal."""
    text = text.strip()
    return int(text[2:], 16) if text[:2].lower() == "#x" else int(text)


def device_type(desc: SlaveDescription) -> SlaveDescription:
    """What all units of a type share: the description without serial number and station alias."""
    return replace(desc, serial=0, station_alias=0)


def _text(parent: ET.Element, tag: str, text: str, **attrs: str) -> ET.Element:
    el = ET.SubElement(parent, tag, attrs)
    el.text = text
    return el


def _pdo(parent: ET.Element, tag: str, pdo: PdoDescription) -> None:
    el = ET.SubElement(parent, tag, {"Fixed": "0", "Mandatory": "0", "Sm": str(pdo.sm)})
    _text(el, "Index", hex_value(pdo.index, 4))
    _text(el, "Name", pdo.name)
    for e in pdo.entries:
        entry = ET.SubElement(el, "Entry")
        _text(entry, "Index", hex_value(e.index, 4))
        if e.index:
            _text(entry, "SubIndex", str(e.subindex))
        _text(entry, "BitLen", str(e.bit_length))
        if e.index:
            _text(entry, "Name", e.name)
            _text(entry, "DataType", ESI_TYPE_NAMES.get(e.data_type, f"BIT{e.bit_length}"))


def _device(parent: ET.Element, desc: SlaveDescription) -> None:
    dev = ET.SubElement(parent, "Device", {"Physics": "YY"})  # two MII ports
    _text(dev, "Type", desc.order_code, ProductCode=hex_value(desc.product_code),
          RevisionNo=hex_value(desc.revision))
    _text(dev, "Name", desc.name, LcId="1033")
    _text(dev, "GroupType", desc.group_type)
    profile = ET.SubElement(dev, "Profile")
    _text(profile, "ProfileNo", str(desc.profile_no))
    _text(profile, "AddInfo", "0")
    for f in desc.fmmus:
        if f in FMMU_NAMES:
            _text(dev, "Fmmu", FMMU_NAMES[f])
    for sm in desc.sms:
        _text(dev, "Sm", sm.name, DefaultSize=str(sm.length), StartAddress=hex_value(sm.start, 4),
              ControlByte=hex_value(sm.control, 2), Enable=str(sm.enable & 0x01))
    for pdo in desc.rx_pdos:
        _pdo(dev, "RxPdo", pdo)
    for pdo in desc.tx_pdos:
        _pdo(dev, "TxPdo", pdo)
    mailbox = ET.SubElement(dev, "Mailbox", {"DataLinkLayer": "true"})
    details = desc.coe_details

    def flag(bit: int) -> str:
        return "true" if details & bit else "false"

    ET.SubElement(mailbox, "CoE", {"SdoInfo": flag(0x02), "PdoAssign": flag(0x04), "PdoConfig": flag(0x08),
                                   "PdoUpload": flag(0x10), "CompleteAccess": flag(0x20),
                                   "SegmentedSdo": "true"})
    dc = ET.SubElement(dev, "Dc")
    for mode in desc.dc_modes:
        op = ET.SubElement(dc, "OpMode")
        _text(op, "Name", mode.name)
        _text(op, "Desc", mode.description)
        _text(op, "AssignActivate", hex_value(mode.assign_activate, 4))
        if mode.assign_activate:
            _text(op, "CycleTimeSync0", str(mode.cycle_time_sync0_ns), Factor="1")
            _text(op, "ShiftTimeSync0", str(mode.shift_time_sync0_ns))
    image = encode_sii(desc)
    eeprom = ET.SubElement(dev, "Eeprom")
    _text(eeprom, "ByteSize", str(len(image)))
    # words 0..3: PDI control, PDI configuration, SYNC impulse length, PDI configuration 2
    _text(eeprom, "ConfigData", image[:8].hex().upper())


def esi_xml(descriptions: Sequence[SlaveDescription]) -> str:
    """The ESI file of the devices described (one ``<Device>`` per distinct type), as text."""
    if not descriptions:
        raise ValueError("no device to describe in an ESI file")
    vendors = {d.vendor_id for d in descriptions}
    if len(vendors) > 1:
        raise ValueError(f"one ESI file is one vendor's; these devices have vendor IDs "
                         f"{', '.join(hex_value(v) for v in sorted(vendors))}")
    types: list[SlaveDescription] = []
    for d in descriptions:
        t = device_type(d)
        if t not in types:
            types.append(t)
    first = types[0]
    root = ET.Element("EtherCATInfo", {"xmlns:xsi": "http://www.w3.org/2001/XMLSchema-instance",
                                       "xsi:noNamespaceSchemaLocation": "EtherCATInfo.xsd",
                                       "Version": ESI_VERSION})
    vendor = ET.SubElement(root, "Vendor")
    _text(vendor, "Id", hex_value(first.vendor_id))
    _text(vendor, "Name", first.vendor_name)
    descs = ET.SubElement(root, "Descriptions")
    groups = ET.SubElement(descs, "Groups")
    seen: set[str] = set()
    for t in types:
        if t.group_type not in seen:
            seen.add(t.group_type)
            group = ET.SubElement(groups, "Group")
            _text(group, "Type", t.group_type)
            _text(group, "Name", t.group_name)
    devices = ET.SubElement(descs, "Devices")
    for t in types:
        _device(devices, t)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
