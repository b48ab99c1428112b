"""CiA 306 EDS export and import (fieldbus.cia306.eds)."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType
from fieldbus.cia306.eds import (
    EDS_FIELDS,
    eds_from_text,
    eds_text,
    export_eds,
    import_eds,
    variables_equal,
)


def every_kind_od() -> ObjectDictionary:
    """One object of every CiA 301 static data type, VAR/ARRAY/RECORD, every access type."""
    od = ObjectDictionary()
    od.device_info["VendorName"] = "servonet test"
    od.comments = ["made by the EDS tests", "second line"]
    od.add_variable(0x1000, "Device type", DataType.UNSIGNED32, access=AccessType.RO, default=0x00020192)
    od.add_variable(0x1001, "Error register", DataType.UNSIGNED8, access=AccessType.RO, pdo_mappable=True)
    od.add_variable(0x1014, "COB-ID EMCY", DataType.UNSIGNED32, default=0x80, node_id_relative=True)
    od.add_variable(0x1017, "Producer heartbeat time", DataType.UNSIGNED16, default=1000, unit="ms")
    ident = od.add_record(0x1018, "Identity object")
    od.add_sub(0x1018, 0, "Highest sub-index supported", DataType.UNSIGNED8, access=AccessType.CONST, default=2)
    od.add_sub(0x1018, 1, "Vendor-ID", DataType.UNSIGNED32, access=AccessType.RO, default=0xFFFFFFFF)
    od.add_sub(0x1018, 2, "Product code", DataType.UNSIGNED32, access=AccessType.RO, default=0)
    ident.description = "CiA 301 7.5.2.19"
    od.add_record(0x1400, "RPDO1 communication parameter")
    od.add_sub(0x1400, 0, "Highest sub-index supported", DataType.UNSIGNED8, access=AccessType.CONST, default=2)
    od.add_sub(0x1400, 1, "COB-ID used by RPDO", DataType.UNSIGNED32, default=0x200, node_id_relative=True)
    od.add_sub(0x1400, 2, "Transmission type", DataType.UNSIGNED8, default=0xFF)
    od.add_record(0x1800, "TPDO1 communication parameter")
    od.add_sub(0x1800, 0, "Highest sub-index supported", DataType.UNSIGNED8, access=AccessType.CONST, default=1)
    od.add_sub(0x1800, 1, "COB-ID used by TPDO", DataType.UNSIGNED32, default=0x180, node_id_relative=True)
    od.add_record(0x1801, "TPDO2 communication parameter")
    od.add_sub(0x1801, 0, "Highest sub-index supported", DataType.UNSIGNED8, access=AccessType.CONST, default=1)
    od.add_sub(0x1801, 1, "COB-ID used by TPDO", DataType.UNSIGNED32, default=0x280, node_id_relative=True)
    od.add_variable(0x2000, "Flag", DataType.BOOLEAN, default=True, pdo_mappable=True)
    od.add_variable(0x2001, "Int8", DataType.INTEGER8, default=-128, low_limit=-100, high_limit=100)
    od.add_variable(0x2002, "Int16", DataType.INTEGER16, default=-2, access=AccessType.RWW, pdo_mappable=True)
    od.add_variable(0x2003, "Int32", DataType.INTEGER32, default=-(2**31), low_limit=-(2**31), high_limit=2**31 - 1)
    od.add_variable(0x2004, "Int64", DataType.INTEGER64, default=-(2**63), access=AccessType.RWR)
    od.add_variable(0x2005, "Uint8", DataType.UNSIGNED8, default=255, low_limit=1, high_limit=254)
    od.add_variable(0x2006, "Uint16", DataType.UNSIGNED16, default=0xBEEF, access=AccessType.WO)
    od.add_variable(0x2007, "Uint32", DataType.UNSIGNED32, default=2**32 - 1)
    od.add_variable(0x2008, "Uint64", DataType.UNSIGNED64, default=2**64 - 1, high_limit=2**64 - 1)
    od.add_variable(0x2009, "Real32", DataType.REAL32, default=0.1, low_limit=-1.5, high_limit=2.5e3, unit="m/s")
    od.add_variable(0x200A, "Real64", DataType.REAL64, default=-1e-300, description="a line\nand a back\\slash")
    od.add_variable(0x200B, "Name", DataType.VISIBLE_STRING, default="servonet; drive #1 = X", access=AccessType.CONST)
    od.add_variable(0x200C, "Empty name", DataType.VISIBLE_STRING, default="")
    od.add_variable(0x200D, "Octets", DataType.OCTET_STRING, default=b"\x00\x01\xfe\xff")
    od.add_variable(0x200E, "Blob", DataType.DOMAIN, default=b"")
    od.add_variable(0x200F, "Unicode", DataType.UNICODE_STRING, default="Grüße")
    od.add_array(0x2100, "Gains", DataType.INTEGER16, 4, default=-7, low_limit=-1000, high_limit=1000, pdo_mappable=True)
    od.add_variable(0x6040, "Controlword", DataType.UNSIGNED16, access=AccessType.RWW, pdo_mappable=True)
    od.add_variable(0x6064, "Position actual value", DataType.INTEGER32, access=AccessType.RO, pdo_mappable=True,
                    unit="counts")
    return od


def assert_same_od(a: ObjectDictionary, b: ObjectDictionary) -> None:
    assert sorted(a.entries) == sorted(b.entries)
    for ea in a:
        eb = b[ea.index]
        assert (eb.name, eb.object_type) == (ea.name, ea.object_type), f"0x{ea.index:04X}"
        assert sorted(eb.subs) == sorted(ea.subs), f"0x{ea.index:04X}"
        for va in ea:
            vb = eb[va.subindex]
            for f in EDS_FIELDS:
                assert getattr(vb, f) == getattr(va, f), f"{va.ref()} {f}: {getattr(vb, f)!r} != {getattr(va, f)!r}"
            assert type(vb.default) is type(va.default) or vb.data_type.is_float, va.ref()
            assert variables_equal(va, vb)


def test_cia306_round_trip_keeps_every_field() -> None:
    """Importing what we export gives back every Variable field and every entry's name and ObjectType."""
    od = every_kind_od()
    back = eds_from_text(eds_text(od))
    assert_same_od(od, back)
    assert back.comments == od.comments
    assert back.device_info["VendorName"] == "servonet test"


def test_round_trip_through_a_file_path_and_a_text_file(tmp_path: Path) -> None:
    od = every_kind_od()
    path = tmp_path / "drive.eds"
    export_eds(od, path)
    assert_same_od(od, import_eds(path))
    assert_same_od(od, import_eds(str(path)))
    buf = io.StringIO()
    export_eds(od, buf)
    buf.seek(0)
    assert_same_od(od, import_eds(buf))
    assert "FileName=drive.eds" in path.read_text()


def test_export_is_deterministic_and_dated_only_when_asked() -> None:
    od = every_kind_od()
    assert eds_text(od) == eds_text(od)
    assert "CreationDate" not in eds_text(od)
    text = eds_text(od, file_info={"CreationDate": "12-13-2026", "CreatedBy": "lead"})
    assert "CreationDate=12-13-2026" in text and "CreatedBy=lead" in text


def section(text: str, name: str) -> dict[str, str]:
    m = re.search(rf"^\[{re.escape(name)}\]\n(.*?)(?:\n\n|\Z)", text, re.S | re.M)
    assert m, f"no [{name}]"
    return dict(line.split("=", 1) for line in m.group(1).splitlines())


def test_cia306_device_info_defaults_and_pdo_counts() -> None:
    """[DeviceInfo]: defaults, od.device_info overrides, NrOfRXPDO/NrOfTXPDO counted from 0x1400/0x1800."""
    text = eds_text(every_kind_od())
    info = section(text, "DeviceInfo")
    assert info["VendorName"] == "servonet test"
    assert info["ProductName"]
    assert info["SimpleBootUpSlave"] == "1"
    assert info["Granularity"] == "8"
    assert info["LSS_Supported"] == "0"
    assert (info["NrOfRXPDO"], info["NrOfTXPDO"]) == ("1", "2")
    assert {k for k in info if k.startswith("BaudRate_")} == {
        f"BaudRate_{r}" for r in (10, 20, 50, 125, 250, 500, 800, 1000)
    }
    assert section(text, "DummyUsage") == {f"Dummy000{i}": "0" for i in range(1, 8)}
    assert section(text, "Comments") == {"Lines": "2", "Line1": "made by the EDS tests", "Line2": "second line"}


def test_cia306_object_lists_split_mandatory_optional_manufacturer() -> None:
    """CiA 306 4.6.2: 0x1000/0x1001/0x1018 mandatory, 0x2000..0x5FFF manufacturer, the rest optional."""
    text = eds_text(every_kind_od())

    def listed(name: str) -> list[int]:
        s = section(text, name)
        n = int(s["SupportedObjects"])
        assert len(s) == n + 1
        return [int(s[str(i)], 16) for i in range(1, n + 1)]

    assert listed("MandatoryObjects") == [0x1000, 0x1001, 0x1018]
    assert listed("OptionalObjects") == [0x1014, 0x1017, 0x1400, 0x1800, 0x1801, 0x6040, 0x6064]
    assert listed("ManufacturerObjects") == [*range(0x2000, 0x2010), 0x2100]


def test_cia306_object_sections_spell_types_like_the_standard() -> None:
    text = eds_text(every_kind_od())
    assert section(text, "1018") == {"ParameterName": "Identity object", "ObjectType": "0x9", "SubNumber": "0x3",
                                     "Description": "CiA 301 7.5.2.19"}
    assert section(text, "2100")["ObjectType"] == "0x8"
    sub1 = section(text, "1018sub1")
    assert sub1 == {"ParameterName": "Vendor-ID", "ObjectType": "0x7", "DataType": "0x0007", "AccessType": "ro",
                    "DefaultValue": "0xFFFFFFFF", "PDOMapping": "0"}
    assert section(text, "2001")["LowLimit"] == "-100"
    assert section(text, "200D")["DefaultValue"] == "0001FEFF"
    assert section(text, "200B")["DefaultValue"] == "servonet; drive #1 = X"


def test_cia306_node_relative_defaults_are_written_and_read_as_nodeid() -> None:
    """$NODEID+0x180 stays relative in the default; with a node ID the value is resolved."""
    text = eds_text(every_kind_od())
    assert section(text, "1800sub1")["DefaultValue"] == "$NODEID+0x180"
    od = eds_from_text(text, node_id=5)
    var = od.find(0x1800, 1)
    assert (var.default, var.node_id_relative, var.get()) == (0x180, True, 0x185)
    assert od.find(0x1014).get() == 0x85
    assert od.find(0x1017).get() == 1000


OTHER_TOOL_EDS = """\
; written the way other tools write it
[FileInfo]
FileName=other.eds
EDSVersion=4.0

[DeviceInfo]
VendorName=Someone
NrOfRXPDO=4

[comments]
lines=0

[MandatoryObjects]
SupportedObjects=2
1=0x1000
2=0x1001

[1000]
ParameterName=Device type
DataType=0x0007
AccessType=RO
DefaultValue=0x00020192  ; DS402 servo

[1001]
ParameterName=Error register
ObjectType=7
DataType=5
AccessType=ro
DefaultValue=0
PDOMapping=1

[OptionalObjects]
SupportedObjects=3
1=0x1003
2=0x1200
3=0x1801

[1003]
ParameterName=Pre-defined error field
ObjectType=0x8
DataType=0x0007
AccessType=ro
CompactSubObj=3
DefaultValue=0

[1003Name]
NrOfEntries=1
2=Second error

[1200]
ParameterName=SDO server parameter
ObjectType=0x9
SubNumber=3

[1200Sub0]
ParameterName=Number of entries
DataType=0x0005
AccessType=ro
DefaultValue=2

[1200SUB1]
ParameterName=COB-ID client to server
DataType=0x0007
AccessType=ro
DefaultValue=0x600 + $NODEID

[1200sub2]
ParameterName=COB-ID server to client
DataType=0x0007
AccessType=ro
DefaultValue=$nodeid+1408

[1801]
ParameterName=TPDO2 communication parameter
ObjectType=0x9
SubNumber=2

[1801sub0]
ParameterName=Highest sub-index supported
DataType=0x0005
AccessType=const
DefaultValue=1

[1801sub1]
ParameterName=COB-ID
DataType=0x0007
AccessType=rw
DefaultValue=$NODEID

[ManufacturerObjects]
SupportedObjects=7
1=0x2000
2=0x2001
3=0x2002
4=0x2003
5=0x2004
6=0x2005
7=0x2006

[2000]
ParameterName=Min position
DataType=0x0004
AccessType=rw
DefaultValue=0xFFFFFFFF
LowLimit=0x80000000
HighLimit=0x7FFFFFFF

[2001]
ParameterName=Octal
DataType=0x0006
AccessType=rw
DefaultValue=017
HighLimit=1000

[2002]
ParameterName=Serial
DataType=0x000A
AccessType=ro
DefaultValue=01 02 0a

[2003]
ParameterName=Firmware
DataType=0x0009
AccessType=ro
DefaultValue=v1.2 ; not a comment in a string

[2004]
ParameterName=Gain
DataType=0x0008
AccessType=rw
DefaultValue=0x0

[2005]
ParameterName=Program
ObjectType=0x2
DataType=0x000F
AccessType=rw

[2006]
ParameterName=No default yet
DataType=0x0007
AccessType=rw
DefaultValue=
LowLimit=
"""


def test_reads_other_tools_number_and_nodeid_forms() -> None:
    """CiA 306 syntax as other tools write it: hex, decimal, octal, two's complement, $NODEID forms, comments."""
    od = eds_from_text(OTHER_TOOL_EDS, node_id=3)
    assert od.find(0x1000).default == 0x20192  # trailing "; comment" dropped on a number
    assert od[0x1000].object_type is ObjectType.VAR  # missing ObjectType means VAR
    assert od.find(0x1000).access is AccessType.RO
    assert od.find(0x1001).pdo_mappable
    assert od.find(0x1200, 1).get() == 0x603
    assert od.find(0x1200, 2).get() == 1408 + 3
    assert (od.find(0x1801, 1).default, od.find(0x1801, 1).get()) == (0, 3)
    pos = od.find(0x2000)
    assert (pos.default, pos.low_limit, pos.high_limit) == (-1, -(2**31), 2**31 - 1)
    assert od.find(0x2001).default == 0o17
    assert od.find(0x2002).default == b"\x01\x02\x0a"
    assert od.find(0x2003).default == "v1.2 ; not a comment in a string"
    assert od.find(0x2004).default == 0.0
    assert od[0x2005].object_type is ObjectType.DOMAIN and od.find(0x2005).default == b""
    assert od.device_info["NrOfRXPDO"] == "4"
    assert (od.find(0x2006).default, od.find(0x2006).low_limit) == (0, None)  # empty keys mean "not given"


def test_cia306_compact_sub_obj_array() -> None:
    """CiA 306 4.6.3.3: CompactSubObj=N gives sub 0 (N) and N like sub-objects; [XXXXName] renames them."""
    entry = eds_from_text(OTHER_TOOL_EDS)[0x1003]
    assert entry.object_type is ObjectType.ARRAY
    assert sorted(entry.subs) == [0, 1, 2, 3]
    assert (entry[0].data_type, entry[0].default) == (DataType.UNSIGNED8, 3)
    assert [v.name for v in entry][1:] == ["Pre-defined error field1", "Second error", "Pre-defined error field3"]
    assert all(v.data_type is DataType.UNSIGNED32 and v.access is AccessType.RO for v in list(entry)[1:])


def test_dcf_parameter_values_and_commissioned_node_id() -> None:
    """A DCF's ParameterValue sets the value; [DeviceComissioning] NodeID resolves $NODEID."""
    text = OTHER_TOOL_EDS.replace("DefaultValue=0xFFFFFFFF", "DefaultValue=0xFFFFFFFF\nParameterValue=-5")
    text += "\n[DeviceComissioning]\nNodeID=0x0A\n"
    od = eds_from_text(text)
    assert (od.find(0x2000).default, od.find(0x2000).get()) == (-1, -5)
    assert od.find(0x1200, 1).get() == 0x60A


@pytest.mark.parametrize(
    ("change", "where"),
    [
        (("AccessType=RO\n", ""), r"\[1000\] AccessType: is missing"),
        (("DataType=0x0004", "DataType=0x0010"), r"\[2000\] DataType: 0x0010 is not a supported"),
        (("DefaultValue=017", "DefaultValue=70000"), r"\[2001\] DefaultValue: 70000 does not fit UNSIGNED16"),
        (("DefaultValue=0x0\n", "DefaultValue=$NODEID+1\n"), r"\[2004\] DefaultValue: \$NODEID makes no sense"),
        (("DefaultValue=0x0\n", "DefaultValue=zero\n"), r"\[2004\] DefaultValue: 'zero' is not a number"),
        (("7=0x2006", "7=0x2007"), r"\[ManufacturerObjects\] 7: object 0x2007 has no \[2007\] section"),
        (("SubNumber=3", "SubNumber=4"), r"\[1200\] SubNumber: says 4 sub-indices, the file has 3"),
        (("PDOMapping=1", "PDOMapping=2"), r"\[1001\] PDOMapping: 2 is not 0 or 1"),
        (("AccessType=const", "AccessType=rx"), r"\[1801sub0\] AccessType: 'rx' is not"),
        (("ObjectType=0x9\nSubNumber=2", "ObjectType=0x7\nDataType=7\nAccessType=ro"), r"\[1801sub0\] belongs to"),
        (("HighLimit=1000", "HighLimit=1000\nhighlimit=2"), r"\[2001\] highlimit is given twice"),
        (("LowLimit=0x80000000", "LowLimit=$NODEID"), r"\[2000\] LowLimit: \$NODEID in a limit"),
        (("ObjectType=0x8", "ObjectType=0x4"), r"\[1003\] ObjectType: 0x4 is not an object code"),
    ],
)
def test_errors_name_the_section_and_key(change: tuple[str, str], where: str) -> None:
    old, new = change
    assert old in OTHER_TOOL_EDS
    with pytest.raises(ValueError, match=where):
        eds_from_text(OTHER_TOOL_EDS.replace(old, new, 1))


def test_parse_errors_name_the_line() -> None:
    with pytest.raises(ValueError, match=r"x\.eds:2: section \[1000\] is defined twice"):
        eds_from_text("[1000]\n[1000]\n", origin="x.eds")
    with pytest.raises(ValueError, match=r":1: key 'A' comes before any section"):
        eds_from_text("A=1\n")
    with pytest.raises(ValueError, match=r":2: 'garbage' in \[X\] is not 'key=value'"):
        eds_from_text("[X]\ngarbage\n")


def test_export_refuses_what_an_eds_cannot_hold() -> None:
    od = ObjectDictionary()
    od.add_variable(0x2000, "Name", DataType.VISIBLE_STRING, default="two\nlines")
    with pytest.raises(ValueError, match=r"\[2000\] DefaultValue: 0x2000:00 Name"):
        eds_text(od)
    od = ObjectDictionary()
    od.add_variable(0x2000, "Speed", DataType.REAL32, default=1.0, node_id_relative=True)
    with pytest.raises(ValueError, match=r"\[2000\] DefaultValue: .* REAL32 cannot be node-relative"):
        eds_text(od)
    od = ObjectDictionary()
    od.add_variable(0x2000, "Small", DataType.UNSIGNED8, default=300)
    with pytest.raises(ValueError, match=r"\[2000\] DefaultValue: 300 does not fit UNSIGNED8"):
        eds_text(od)


def test_section_headers_may_carry_a_trailing_comment() -> None:
    od = eds_from_text("[2000] ; speed\nParameterName=Speed\nDataType=0x0004\nAccessType=rw\n")
    assert od.find(0x2000).name == "Speed"
    with pytest.raises(ValueError, match=r":1: section header '\[2000\] x' is not"):
        eds_from_text("[2000] x\n")


def test_device_info_values_must_be_one_line() -> None:
    od = ObjectDictionary()
    od.device_info["ProductName"] = "drive\nrev B"
    with pytest.raises(ValueError, match=r"\[FileInfo\] Description: .* must be one line"):
        eds_text(od)
