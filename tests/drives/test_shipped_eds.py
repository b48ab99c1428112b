"""The drive's EDS (CiA 306) ships in the package, matches the firmware's OD, and reads in canopen."""

from __future__ import annotations

import canopen

from drives.eds import drive_eds_text, shipped_eds_path
from fieldbus.cia306.eds import import_eds


def test_shipped_eds_is_the_drive_od() -> None:
    assert shipped_eds_path().read_text() == drive_eds_text(), (
        "drives/eds/servonet_drive.eds is stale: regenerate it with drives.eds.write_shipped_eds()")


def test_canopen_reads_the_shipped_eds_with_the_cia402_defaults() -> None:
    """0x1000 = 0x00020192 (CiA 402 servo), RPDO1/TPDO1 default mapping, COB-IDs for node 9."""
    od = canopen.import_od(str(shipped_eds_path()), 9)
    assert od[0x1000].default == 0x00020192
    assert od[0x1400][1].default == 0x209 and od[0x1800][1].default == 0x189
    assert [od[0x1600][s].default for s in (1, 2, 3)] == [0x60400010, 0x607A0020, 0x60B20010]
    assert [od[0x1A00][s].default for s in (1, 2, 3)] == [0x60410010, 0x60640020, 0x60770010]
    assert od[0x1401][1].default & 0x80000000  # RPDO2 available but disabled
    assert od[0x6041].pdo_mappable and od[0x6041].access_type == "ro"
    ours = import_eds(shipped_eds_path(), node_id=9)
    assert ours.get(0x1600, 2) == 0x607A0020 and ours.get(0x6502) & (1 << 7)  # csp supported
