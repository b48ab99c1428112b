"""Our CiA 306 EDS against an independent reader: the ``canopen`` package's ``import_od``.

``canopen`` 2.x ships no EDS in its wheel, so the foreign-file test uses a
hand-written EDS in the style CANopenEditor (CANopenNode) writes: hex
everywhere, zero-padded, ``$NODEID+0x...`` COB-IDs, ``ObjectType`` on every
sub-object, ``;`` comment lines and a ``CompactSubObj`` array.
"""

from __future__ import annotations

import math
from pathlib import Path

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType, Variable
from fieldbus.cia306.eds import EDS_FIELDS, export_eds, import_eds

NODE_ID = 5


def all_types_od() -> ObjectDictionary:
    """Every static data type of CiA 301 table 44 that we model, VAR/ARRAY/RECORD, all access types."""
    od = ObjectDictionary()
    od.add_variable(0x1000, "Device type", DataType.UNSIGNED32, access=AccessType.RO, default=0x00020192)
    od.add_variable(0x1001, "Error register", DataType.UNSIGNED8, access=AccessType.RO, pdo_mappable=True)
    od.add_variable(0x1014, "COB-ID EMCY", DataType.UNSIGNED32, default=0x80, node_id_relative=True)
    od.add_record(0x1200, "SDO server parameter")
    od.add_sub(0x1200, 0, "Highest sub-index supported", DataType.UNSIGNED8, access=AccessType.CONST, default=2)
    od.add_sub(0x1200, 1, "COB-ID client to server", DataType.UNSIGNED32, access=AccessType.RO,
               default=0x600, node_id_relative=True)
    od.add_sub(0x1200, 2, "COB-ID server to client", DataType.UNSIGNED32, access=AccessType.RO,
               default=0x580, node_id_relative=True)
    od.add_array(0x1016, "Consumer heartbeat time", DataType.UNSIGNED32, 2, default=0)
    od.add_variable(0x2000, "BOOLEAN", DataType.BOOLEAN, default=True, pdo_mappable=True)
    od.add_variable(0x2001, "INTEGER8", DataType.INTEGER8, default=-100, low_limit=-120, high_limit=120,
                    pdo_mappable=True)
    od.add_variable(0x2002, "INTEGER16", DataType.INTEGER16, default=-30000, low_limit=-32768, high_limit=0,
                    access=AccessType.RWW, pdo_mappable=True)
    od.add_variable(0x2003, "INTEGER32", DataType.INTEGER32, default=-(2**31), low_limit=-(2**31),
                    high_limit=1_000_000, access=AccessType.RWR, pdo_mappable=True)
    od.add_variable(0x2004, "INTEGER64", DataType.INTEGER64, default=-(2**40), low_limit=-(2**63),
                    high_limit=2**63 - 1)
    od.add_variable(0x2005, "UNSIGNED8", DataType.UNSIGNED8, default=200, low_limit=1, high_limit=250)
    od.add_variable(0x2006, "UNSIGNED16", DataType.UNSIGNED16, default=0xBEEF, access=AccessType.WO)
    od.add_variable(0x2007, "UNSIGNED32", DataType.UNSIGNED32, default=0xDEADBEEF, high_limit=0xFFFFFFFF)
    od.add_variable(0x2008, "UNSIGNED64", DataType.UNSIGNED64, default=2**64 - 1, access=AccessType.CONST)
    od.add_variable(0x2009, "REAL32", DataType.REAL32, default=0.25, low_limit=-1.5, high_limit=1e3)
    od.add_variable(0x200A, "REAL64", DataType.REAL64, default=-1.0e-300)
    od.add_variable(0x200B, "VISIBLE_STRING", DataType.VISIBLE_STRING, default="servonet drive", access=AccessType.RO)
    od.add_variable(0x200C, "OCTET_STRING", DataType.OCTET_STRING, default=b"\x00\x01\xfe\xff")
    od.add_variable(0x200D, "DOMAIN", DataType.DOMAIN, default=b"\x12\x34")
    od.add_record(0x2100, "Loop gains")
    od.add_sub(0x2100, 0, "Highest sub-index supported", DataType.UNSIGNED8, access=AccessType.RO, default=2)
    od.add_sub(0x2100, 1, "Kp", DataType.REAL32, default=2.0, unit="A/(m/s)")
    od.add_sub(0x2100, 2, "Ti", DataType.UNSIGNED16, default=10, unit="ms", low_limit=1, high_limit=1000)
    od.add_array(0x2200, "Cogging table", DataType.INTEGER16, 3, default=-1, pdo_mappable=True)
    return od


def canopen_object(cod: canopen.ObjectDictionary, var: Variable) -> ODVariable:
    entry = cod[var.index]
    return entry if isinstance(entry, ODVariable) else entry[var.subindex]


def test_canopen_import_od_reads_our_eds(tmp_path: Path) -> None:
    """CiA 306 as canopen reads it: type, access, default after $NODEID, limits, PDOMapping of every object."""
    od = all_types_od()
    path = tmp_path / "all_types.eds"
    export_eds(od, path)
    cod = canopen.import_od(str(path), node_id=NODE_ID)

    assert sorted(cod.indices) == sorted(od.entries)
    for entry in od:
        centry = cod[entry.index]
        expected_class = {ObjectType.VAR: ODVariable, ObjectType.ARRAY: ODArray, ObjectType.RECORD: ODRecord}
        assert type(centry) is expected_class[entry.object_type], f"0x{entry.index:04X}"
        assert centry.name == entry.name
    for var in od.variables():
        cvar = canopen_object(cod, var)
        where = var.ref()
        assert cvar.name == var.name, where
        assert cvar.data_type == int(var.data_type), where
        assert cvar.access_type == var.access.value, where
        assert cvar.readable == var.access.readable, where
        assert cvar.writable == var.access.writable, where
        assert cvar.pdo_mappable == var.pdo_mappable, where
        assert cvar.relative == var.node_id_relative, where
        expected = var.default + NODE_ID if var.node_id_relative else var.default
        if var.data_type.is_float:
            assert math.isclose(cvar.default, expected, rel_tol=0, abs_tol=0), where
        else:
            assert cvar.default == expected, where
        if var.data_type.is_integer:
            assert (cvar.min, cvar.max) == (var.low_limit, var.high_limit), where
        # canopen 2.x parses LowLimit/HighLimit with int() only, so a REAL limit reads as None there.


def test_canopen_encodes_defaults_like_we_do(tmp_path: Path) -> None:
    """The bytes canopen would send for each default equal our Variable.encode (CiA 301 little-endian)."""
    od = all_types_od()
    path = tmp_path / "all_types.eds"
    export_eds(od, path)
    cod = canopen.import_od(str(path), node_id=NODE_ID)
    for var in od.variables():
        if var.data_type in (DataType.OCTET_STRING, DataType.DOMAIN, DataType.VISIBLE_STRING):
            continue
        cvar = canopen_object(cod, var)
        value = var.default + NODE_ID if var.node_id_relative else var.default
        assert cvar.encode_raw(cvar.default) == var.encode(value), var.ref()


def test_round_trip_through_our_importer_is_unchanged(tmp_path: Path) -> None:
    od = all_types_od()
    path = tmp_path / "all_types.eds"
    export_eds(od, path)
    back = import_eds(path)
    for entry in od:
        assert (back[entry.index].name, back[entry.index].object_type) == (entry.name, entry.object_type)
        assert sorted(back[entry.index].subs) == sorted(entry.subs)
    for var in od.variables():
        other = back.find(var.index, var.subindex)
        for f in EDS_FIELDS:
            assert getattr(other, f) == getattr(var, f), f"{var.ref()} {f}"


CANOPENEDITOR_STYLE_EDS = """\
[FileInfo]
FileName=foreign.eds
FileVersion=1
FileRevision=1
LastEDS=
EDSVersion=4.0
Description=A drive described by another tool
CreationTime=10:15AM
CreationDate=03-02-2021
CreatedBy=Someone Else
ModificationTime=10:15AM
ModificationDate=03-02-2021
ModifiedBy=Someone Else

[DeviceInfo]
VendorName=Other Vendor
VendorNumber=0x0000ABCD
ProductName=Other drive
ProductNumber=0x00000402
RevisionNumber=0x00010000
OrderCode=OD-402
BaudRate_10=0
BaudRate_20=0
BaudRate_50=0
BaudRate_125=1
BaudRate_250=1
BaudRate_500=1
BaudRate_800=0
BaudRate_1000=1
SimpleBootUpMaster=0
SimpleBootUpSlave=0
Granularity=8
DynamicChannelsSupported=0
CompactPDO=0
GroupMessaging=0
NrOfRXPDO=1
NrOfTXPDO=1
LSS_Supported=1

[DummyUsage]
Dummy0001=0
Dummy0002=1
Dummy0003=1
Dummy0004=1
Dummy0005=1
Dummy0006=1
Dummy0007=1

[Comments]
Lines=1
Line1=hand-written for the servonet conformance tests

[MandatoryObjects]
SupportedObjects=3
1=0x1000
2=0x1001
3=0x1018

[1000]
ParameterName=Device type
ObjectType=0x7
;StorageLocation=ROM
DataType=0x0007
AccessType=ro
DefaultValue=0x00020192
PDOMapping=0

[1001]
ParameterName=Error register
ObjectType=0x7
DataType=0x0005
AccessType=ro
DefaultValue=0x00
PDOMapping=1

[1018]
ParameterName=Identity
ObjectType=0x9
SubNumber=0x2

[1018sub0]
ParameterName=Highest sub-index supported
ObjectType=0x7
DataType=0x0005
AccessType=ro
DefaultValue=0x01
PDOMapping=0

[1018sub1]
ParameterName=Vendor-ID
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=0x0000ABCD
PDOMapping=0

[OptionalObjects]
SupportedObjects=4
1=0x1003
2=0x1014
3=0x1400
4=0x6064

[1003]
ParameterName=Pre-defined error field
ObjectType=0x8
DataType=0x0007
AccessType=ro
DefaultValue=0x00000000
PDOMapping=0
CompactSubObj=4

[1014]
ParameterName=COB-ID EMCY
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=$NODEID+0x80
PDOMapping=0

[1400]
ParameterName=RPDO communication parameter
ObjectType=0x9
SubNumber=0x3

[1400sub0]
ParameterName=Highest sub-index supported
ObjectType=0x7
DataType=0x0005
AccessType=const
DefaultValue=0x02
PDOMapping=0

[1400sub1]
ParameterName=COB-ID used by RPDO
ObjectType=0x7
DataType=0x0007
AccessType=rw
DefaultValue=$NODEID+0x200
PDOMapping=0

[1400sub2]
ParameterName=Transmission type
ObjectType=0x7
DataType=0x0005
AccessType=rw
DefaultValue=0xFE
PDOMapping=0

[6064]
ParameterName=Position actual value
ObjectType=0x7
DataType=0x0004
AccessType=ro
DefaultValue=0
PDOMapping=1
LowLimit=0x80000000
HighLimit=0x7FFFFFFF

[ManufacturerObjects]
SupportedObjects=2
1=0x2110
2=0x2111

[2110]
ParameterName=Variable int16
ObjectType=0x7
DataType=0x0003
AccessType=rw
DefaultValue=-1234
PDOMapping=1
LowLimit=-2000
HighLimit=0x07D0

[2111]
ParameterName=Device name
ObjectType=0x7
DataType=0x0009
AccessType=const
DefaultValue=Other drive
PDOMapping=0
"""


@pytest.fixture
def foreign_eds(tmp_path: Path) -> Path:
    path = tmp_path / "foreign.eds"
    path.write_text(CANOPENEDITOR_STYLE_EDS)
    return path


def test_we_read_a_foreign_eds_as_canopen_does(foreign_eds: Path) -> None:
    """A CANopenEditor-style EDS: our reader and canopen agree on every object they both model."""
    od = import_eds(foreign_eds, node_id=NODE_ID)
    cod = canopen.import_od(str(foreign_eds), node_id=NODE_ID)
    for index in (0x1000, 0x1001, 0x1014, 0x1018, 0x1400, 0x6064, 0x2110, 0x2111, 0x1003):
        assert index in od.entries
    for var in od.variables():
        if var.index == 0x1003 and var.subindex == 0:
            # canopen gives sub-index 0 of a CompactSubObj array access rw and no default;
            # CiA 306 4.6.3.3 makes it a ro UNSIGNED8 holding the count, which we check below.
            continue
        cvar = canopen_object(cod, var)
        where = var.ref()
        assert cvar.data_type == int(var.data_type), where
        assert cvar.access_type == var.access.value, where
        assert cvar.pdo_mappable == var.pdo_mappable, where
        assert cvar.default == var.get(), where  # canopen resolves $NODEID into the default
        assert (cvar.min, cvar.max) == (var.low_limit, var.high_limit), where
    assert od.find(0x1400, 1).get() == 0x205
    assert od.find(0x6064).low_limit == -(2**31)
    assert od.find(0x2110).high_limit == 2000
    assert od.device_info["VendorName"] == "Other Vendor"
    assert od.comments == ["hand-written for the servonet conformance tests"]
    compact = od[0x1003]
    assert sorted(compact.subs) == [0, 1, 2, 3, 4]
    assert (compact[0].data_type, compact[0].access, compact[0].default) == (DataType.UNSIGNED8, AccessType.RO, 4)


def test_foreign_eds_survives_our_export(foreign_eds: Path, tmp_path: Path) -> None:
    """Import a foreign EDS, export it, import again: nothing we model changes."""
    od = import_eds(foreign_eds)
    again = tmp_path / "again.eds"
    export_eds(od, again)
    back = import_eds(again)
    for var in od.variables():
        other = back.find(var.index, var.subindex)
        for f in EDS_FIELDS:
            assert getattr(other, f) == getattr(var, f), f"{var.ref()} {f}"
    assert canopen.import_od(str(again), node_id=1)[0x1400][1].default == 0x201
