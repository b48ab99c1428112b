"""``servonet esi``: the EtherCAT Slave Information file (ETG.2000) against what the line serves.

The ESI is written by the CLI; the SII of each drive is read back through the EEPROM registers of
its ESC (0x0502..0x050F) on the line ``servonet run --ethercat-iface`` builds (here on simulated
time, the socket not opened), and both are checked against the drive's object dictionary.
"""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
from sii_reader import read_eeprom_via_registers, read_sii  # noqa: E402

from cli.app import app  # noqa: E402
from emulator.ethercat_line import build_ethercat_wire_line  # noqa: E402
from fieldbus.clock import SimClock  # noqa: E402
from master.config import load_config  # noqa: E402

GANTRY = Path(__file__).resolve().parents[2] / "master" / "machines" / "ethercat_gantry.toml"
#: ETG.2000 base type names and the CoE data type codes (CiA 301 table 44) they stand for.
TYPE_CODES = {"BOOL": 0x01, "SINT": 0x02, "INT": 0x03, "DINT": 0x04, "USINT": 0x05, "UINT": 0x06,
              "UDINT": 0x07, "REAL": 0x08, "LREAL": 0x11, "LINT": 0x15, "ULINT": 0x1B}


def number(text: str | None) -> int:
    assert text is not None
    return int(text[2:], 16) if text.startswith("#x") else int(text)


@pytest.fixture(scope="module")
def esi(tmp_path_factory: pytest.TempPathFactory) -> ET.Element:
    out = tmp_path_factory.mktemp("esi") / "drives.xml"
    result = CliRunner().invoke(app, ["esi", "--config", str(GANTRY), "-o", str(out)])
    assert result.exit_code == 0, result.output
    return ET.parse(out).getroot()


@pytest.fixture(scope="module")
def served() -> list[tuple[object, object]]:
    """(the SII as read through the EEPROM registers, the drive's OD) of each slave, in line order."""
    wire = build_ethercat_wire_line(load_config(GANTRY), "lo", SimClock())
    return [(read_sii(read_eeprom_via_registers(wire.line.bus, pos)), host.node.device.od)
            for pos, host in enumerate(wire.hosts.values())]


def test_one_device_type_for_the_three_drives(esi: ET.Element, served) -> None:  # noqa: ANN001
    """The three units share a type (vendor, product code, revision); the ESI describes it once,
    with the vendor of 0x1018:01 and the name the SII gives (string 1)."""
    devices = esi.findall("Descriptions/Devices/Device")
    assert len(devices) == 1 and len(served) == 3
    dev = devices[0]
    type_el = dev.find("Type")
    assert type_el is not None
    for sii, od in served:
        assert number(esi.findtext("Vendor/Id")) == sii.u32(0x08) == od.get(0x1018, 1)
        assert number(type_el.get("ProductCode")) == sii.u32(0x0A) == od.get(0x1018, 2)
        assert number(type_el.get("RevisionNo")) == sii.u32(0x0C) == od.get(0x1018, 3)
        assert dev.findtext("Name") == sii.string(1)
    assert dev.findtext("Profile/ProfileNo") == "402"
    assert dev.get("Physics") == "YY"


def test_sync_managers_fmmus_mailbox_and_dc_as_the_sii(esi: ET.Element, served) -> None:  # noqa: ANN001
    """<Sm> = SII category 41 (start, length, control byte, enable); <Fmmu> = category 40;
    <Mailbox><CoE> = the general category's CoE details; <Dc><OpMode> AssignActivate = category 60;
    <Eeprom><ConfigData> = SII words 0..3."""
    dev = esi.find("Descriptions/Devices/Device")
    assert dev is not None
    sii, _od = served[0]
    sms = [(number(sm.get("StartAddress")), number(sm.get("DefaultSize")), number(sm.get("ControlByte")),
            number(sm.get("Enable"))) for sm in dev.findall("Sm")]
    assert sms == [(start, length, control, enable & 1) for start, length, control, enable, _t in sii.sms]
    assert [sm.text for sm in dev.findall("Sm")] == ["MBoxOut", "MBoxIn", "Outputs", "Inputs"]
    assert [t for _s, _l, _c, _e, t in sii.sms] == [1, 2, 3, 4]
    assert [f.text for f in dev.findall("Fmmu")] == ["Outputs", "Inputs", "MBoxState"]
    assert list(sii.fmmu[:3]) == [1, 2, 3]
    coe = dev.find("Mailbox/CoE")
    assert coe is not None
    details = sii.general[5]
    for attr, bit in (("SdoInfo", 0x02), ("PdoAssign", 0x04), ("PdoConfig", 0x08), ("CompleteAccess", 0x20)):
        assert (coe.get(attr) == "true") == bool(details & bit), attr
    modes = {op.findtext("Name"): number(op.findtext("AssignActivate")) for op in dev.findall("Dc/OpMode")}
    assert sorted(modes.values()) == sorted(assign for _c, assign, _n in sii.dc) == [0x0000, 0x0300]
    assert sorted(modes) == sorted(sii.string(name) for _c, _a, name in sii.dc)
    config = dev.findtext("Eeprom/ConfigData")
    assert config is not None and bytes.fromhex(config) == b"".join(w.to_bytes(2, "little") for w in sii.words[:4])


def test_pdos_as_the_sii_and_the_od(esi: ET.Element, served) -> None:  # noqa: ANN001
    """<RxPdo>/<TxPdo>: the PDOs assigned in 0x1C12/0x1C13, each entry as mapped in 0x1600/0x1A00
    (index, sub-index, bit length), typed and named as the OD's object, on SM 2/3 as in the SII."""
    dev = esi.find("Descriptions/Devices/Device")
    assert dev is not None
    for tag, assign, sm in (("RxPdo", 0x1C12, 2), ("TxPdo", 0x1C13, 3)):
        for sii, od in served:
            pdos = dev.findall(tag)
            assert [number(p.findtext("Index")) for p in pdos] == \
                [od.get(assign, k) for k in range(1, od.get(assign, 0) + 1)]
            sii_pdos = sii.rx_pdos if tag == "RxPdo" else sii.tx_pdos
            for pdo, spdo in zip(pdos, sii_pdos, strict=True):
                assert number(pdo.get("Sm")) == spdo.sm == sm
                index = number(pdo.findtext("Index"))
                assert index == spdo.index and pdo.findtext("Name") == spdo.name
                mapped = [od.get(index, k) for k in range(1, od.get(index, 0) + 1)]
                entries = [(number(e.findtext("Index")), number(e.findtext("SubIndex")),
                            number(e.findtext("BitLen")), e.findtext("DataType"), e.findtext("Name"))
                           for e in pdo.findall("Entry")]
                assert [(i, s, b) for i, s, b, _t, _n in entries] == \
                    [(v >> 16, (v >> 8) & 0xFF, v & 0xFF) for v in mapped]
                assert [(i, s, b) for i, s, b, _t, _n in entries] == \
                    [(e.index, e.subindex, e.bit_length) for e in spdo.entries]
                for i, s, _b, dtype, name in entries:
                    var = od.find(i, s)
                    assert TYPE_CODES[dtype or ""] == int(var.data_type) and name == var.name
    rx = [number(e.findtext("Index")) for e in dev.findall("RxPdo/Entry")]
    tx = [number(e.findtext("Index")) for e in dev.findall("TxPdo/Entry")]
    assert (rx, tx) == ([0x6040, 0x607A, 0x60B2], [0x6041, 0x6064, 0x6077])  # the default mapping


def test_a_bad_machine_file_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(GANTRY.read_text().replace("node_id = 1", "nod_id = 1", 1))
    result = CliRunner().invoke(app, ["esi", "--config", str(bad), "-o", str(tmp_path / "x.xml")])
    assert result.exit_code == 2 and "nod_id" in result.output
