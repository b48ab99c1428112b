"""The device's acceptance filter (the CAN controller filter a host applies before ``on_frame``).

CiA 301 7.3.5 (pre-defined connection set) and 7.5.2.5 (0x1005), 7.5.2.33 (0x1200),
7.5.2.35 (PDO COB-IDs): the set of identifiers a device takes in follows these objects.
The device keeps the filter as a precomputed set; these tests check it equals the rule
(``_accepts_by_rule``, which reads the dictionary) for every 11-bit identifier, before
and after each object it is built from changes: by SDO-style writes, by an NMT reset
restoring the dictionary, and by a PDO re-mapping.
"""

from __future__ import annotations

import pytest

from fieldbus.cia301.cobid import COB_ID_INVALID
from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.nmt import NmtCommand, NmtMaster, NmtState
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.cia301.service import frame

NODE = 7


def make_device(*, consume_emcy: bool = True) -> CanopenDevice:
    od = ObjectDictionary(NODE)
    add_communication_profile(od, NODE)
    od.add_variable(0x6040, "Controlword", DataType.UNSIGNED16, pdo_mappable=True)
    od.add_variable(0x6041, "Statusword", DataType.UNSIGNED16, access=AccessType.RO, pdo_mappable=True)
    configure_pdo(od, "rpdo", 1, [(0x6040, 0, 16)], transmission_type=1)
    configure_pdo(od, "tpdo", 1, [(0x6041, 0, 16)], transmission_type=1)
    device = CanopenDevice(od, NODE, consume_emcy=consume_emcy)
    device.boot(0)
    return device


def assert_filter_is_the_rule(device: CanopenDevice) -> None:
    accepted = [c for c in range(0x800) if device.accepts(c)]
    assert accepted == [c for c in range(0x800) if device._accepts_by_rule(c)]


def test_7_3_5_filter_of_the_predefined_connection_set() -> None:
    """NMT, SYNC 0x080, EMCY 0x081..0x0FF, own RPDO1/TPDO1, own SDO 0x600+n, heartbeats 0x700..0x77F."""
    device = make_device()
    assert_filter_is_the_rule(device)
    accepted = {c for c in range(0x800) if device.accepts(c)}
    assert {0x000, 0x080, 0x081, 0x0FF, 0x200 + NODE, 0x180 + NODE, 0x600 + NODE, 0x701, 0x77F} <= accepted
    assert not accepted & {0x201, 0x181 + NODE, 0x600 + NODE + 1, 0x580 + NODE, 0x100, 0x780}


def test_7_5_2_5_sync_cob_id_written_moves_the_filter() -> None:
    device = make_device()
    assert device.accepts(0x080) and not device.accepts(0x012)
    device.od.find(0x1005).set(0x012)
    assert device.accepts(0x012) and not device.accepts(0x080)
    assert_filter_is_the_rule(device)


def test_7_5_2_33_sdo_cob_id_written_moves_the_filter_and_the_routing() -> None:
    device = make_device()
    device.od.find(0x1200, 1).set(0x640)
    assert device.accepts(0x640) and not device.accepts(0x600 + NODE)
    assert_filter_is_the_rule(device)
    # and the device routes the new identifier to its SDO server (expedited upload of 0x1000)
    out = device.on_frame(frame(0x640, bytes((0x40, 0x00, 0x10, 0, 0, 0, 0, 0))), 100_000_000)
    assert [m.arbitration_id for m in out] == [0x580 + NODE] and out[0].data[0] == 0x43
    device.od.find(0x1200, 1).set(COB_ID_INVALID | 0x640)
    assert not device.accepts(0x640)
    assert_filter_is_the_rule(device)


def test_7_5_2_35_pdo_cob_ids_follow_a_remapping() -> None:
    device = make_device()
    cob = device.od.find(0x1400, 1)
    cob.set(int(cob.value) | COB_ID_INVALID)  # RPDO1 invalid: no longer accepted
    assert not device.accepts(0x200 + NODE)
    cob.set(0x300 + NODE)  # valid again, on RPDO2's pre-defined identifier
    assert device.accepts(0x300 + NODE) and not device.accepts(0x200 + NODE)
    assert_filter_is_the_rule(device)


def test_7_3_2_2_1_nmt_reset_communication_restores_the_filter() -> None:
    """The reset restores 0x1005/0x1200/0x1400 defaults; their change hooks drop the old filter."""
    device = make_device()
    device.od.find(0x1005).set(0x012)
    device.od.find(0x1200, 1).set(0x640)
    assert device.accepts(0x012) and device.accepts(0x640)
    device.on_frame(NmtMaster().command(NmtCommand.RESET_COMMUNICATION, NODE), 200_000_000)
    assert device.state is NmtState.PRE_OPERATIONAL
    assert device.accepts(0x080) and device.accepts(0x600 + NODE)
    assert not device.accepts(0x012) and not device.accepts(0x640)
    assert_filter_is_the_rule(device)


@pytest.mark.parametrize("consume", [True, False])
def test_emcy_of_other_nodes_accepted_only_when_consumed(consume: bool) -> None:
    device = make_device(consume_emcy=consume)
    assert device.accepts(0x081) is consume
    device.consume_emcy = not consume
    assert device.accepts(0x081) is not consume
    assert_filter_is_the_rule(device)


def test_extended_identifiers_use_the_rule() -> None:
    """29-bit identifiers are decided by the rule itself (the set holds 11-bit ones)."""
    device = make_device()
    for cob in (0x800, 0x1700 | 0x05, 0x1FFFFFFF, 0x10000080):
        assert device.accepts(cob) is device._accepts_by_rule(cob)
