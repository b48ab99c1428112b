"""CiA 301 PDOs (7.2.2, objects 0x1400/0x1600/0x1800/0x1A00): mapping, transmission types, re-mapping rules."""

from __future__ import annotations

from typing import Any

import can
import pytest

from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import (
    EMCY_PDO_LENGTH_ERROR,
    EMCY_PDO_LENGTH_EXCEEDED,
    EMCY_RPDO_TIMEOUT,
    PdoMappingError,
    PdoService,
    RpdoLengthError,
    RpdoLengthOk,
    RpdoTimeout,
    RpdoTimeoutCleared,
    RpdoWriteRefused,
    add_pdo_objects,
    configure_pdo,
)
from fieldbus.cia301.pdo_map import PdoMap, compile_map, mapping_entry
from fieldbus.cia301.service import AT_ONCE_NS

NODE = 5
RPDO1_MAP = [(0x6040, 0, 16), (0x607A, 0, 32), (0x60B2, 0, 16)]
TPDO1_MAP = [(0x6041, 0, 16), (0x6064, 0, 32), (0x6077, 0, 16)]


def drive_od(*, configure: bool = True) -> ObjectDictionary:
    """The CiA 402 objects the drive maps, made here with pdo_mappable=True."""
    od = ObjectDictionary(node_id=NODE)
    od.add_variable(0x6040, "Controlword", DataType.UNSIGNED16, pdo_mappable=True)
    od.add_variable(0x607A, "Target position", DataType.INTEGER32, pdo_mappable=True)
    od.add_variable(0x60B2, "Torque offset", DataType.INTEGER16, pdo_mappable=True)
    od.add_variable(0x6041, "Statusword", DataType.UNSIGNED16, access=AccessType.RO, pdo_mappable=True)
    od.add_variable(0x6064, "Position actual value", DataType.INTEGER32, access=AccessType.RO,
                    pdo_mappable=True)
    od.add_variable(0x6077, "Torque actual value", DataType.INTEGER16, access=AccessType.RO,
                    pdo_mappable=True)
    od.add_variable(0x6060, "Modes of operation", DataType.INTEGER8, pdo_mappable=True)
    od.add_variable(0x6061, "Modes of operation display", DataType.INTEGER8, access=AccessType.RO,
                    pdo_mappable=True)
    od.add_variable(0x6502, "Supported drive modes", DataType.UNSIGNED32, access=AccessType.RO)
    od.add_variable(0x2000, "Write-only command", DataType.UNSIGNED8, access=AccessType.WO,
                    pdo_mappable=True)
    od.add_variable(0x2001, "Flag A", DataType.BOOLEAN, pdo_mappable=True)
    od.add_variable(0x2002, "Flag B", DataType.BOOLEAN, pdo_mappable=True)
    od.add_variable(0x2003, "Limited", DataType.INTEGER16, high_limit=1000, pdo_mappable=True)
    od.add_variable(0x2004, "Velocity", DataType.REAL32, pdo_mappable=True)
    od.add_variable(0x2005, "Counter 64", DataType.UNSIGNED64, pdo_mappable=True)
    add_pdo_objects(od)
    if configure:
        configure_pdo(od, "rpdo", 1, RPDO1_MAP, transmission_type=1)
        configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=1)
    return od


def sdo_write(od: ObjectDictionary, index: int, sub: int, value: Any) -> None:
    """What an SDO download does to the dictionary."""
    var = od.find(index, sub)
    var.write_bytes(var.encode(value))


def abort_of(od: ObjectDictionary, index: int, sub: int, value: Any) -> int:
    with pytest.raises(SdoAbortError) as info:
        sdo_write(od, index, sub, value)
    return info.value.code


def rx(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def invalidate(od: ObjectDictionary, comm: int) -> None:
    sdo_write(od, comm, 1, od.get(comm, 1) | 0x8000_0000)


def make_event_tpdo(od: ObjectDictionary, **kw: Any) -> PdoService:
    configure_pdo(od, "tpdo", 2, [(0x6041, 0, 16)], transmission_type=254, **kw)
    return PdoService(od)


# --- the objects -----------------------------------------------------------------


def test_0x1400_0x1800_predefined_connection_set_cob_ids() -> None:
    """CiA 301 7.3.5: RPDO1..4 = 0x200/0x300/0x400/0x500 + node, TPDO1..4 = 0x180.. + node; start invalid."""
    od = drive_od(configure=False)
    for n, base in enumerate((0x200, 0x300, 0x400, 0x500)):
        assert od.get(0x1400 + n, 1) == 0x8000_0000 | (base + NODE)
        assert od.get(0x1400 + n, 0) == 5
    for n, base in enumerate((0x180, 0x280, 0x380, 0x480)):
        assert od.get(0x1800 + n, 1) == 0x8000_0000 | (base + NODE)
        assert od.get(0x1800 + n, 0) == 6
    assert od.get(0x1600, 0) == 0 and od.get(0x1A00, 0) == 0
    assert 3 not in od[0x1400] and 4 in od[0x1800]


def test_add_pdo_objects_beyond_four_and_explicit_node_id() -> None:
    """PDOs 5.. have no pre-defined COB-ID (bit 31 set); node_id argument serves an OD without one."""
    od = ObjectDictionary()
    add_pdo_objects(od, 9, n_rpdo=5, n_tpdo=1)
    assert od.get(0x1404, 1) == 0x8000_0000
    assert od.get(0x1400, 1) == 0x8000_0209
    assert 0x1801 not in od and 0x1A00 in od


def test_configure_pdo_sets_profile_defaults_that_survive_reset_communication() -> None:
    """CiA 301 7.3.2.2.1: reset communication restores 0x1000..0x1FFF to the (profile) defaults."""
    od = drive_od()
    svc = PdoService(od)
    invalidate(od, 0x1800)
    sdo_write(od, 0x1A00, 0, 0)
    od.reset_communication()
    svc.reset(0)
    assert od.get(0x1800, 1) == 0x185
    assert od.get(0x1A00, 0) == 3
    assert od.get(0x1A00, 2) == 0x6064_0020
    assert svc.tpdos[1].valid and svc.rpdo_cob_ids() == {0x205}


def test_configure_pdo_names_the_pdo_on_a_bad_mapping() -> None:
    od = drive_od()
    with pytest.raises(ValueError, match="TPDO2"):
        configure_pdo(od, "tpdo", 2, [(0x6502, 0, 32)])
    with pytest.raises(ValueError, match="RPDO9"):
        configure_pdo(od, "rpdo", 9, RPDO1_MAP)
    with pytest.raises(ValueError, match="kind"):
        configure_pdo(od, "xpdo", 1, RPDO1_MAP)


def test_configure_pdo_fixed_cob_id_and_disabled() -> None:
    od = drive_od()
    configure_pdo(od, "tpdo", 3, [(0x6061, 0, 8)], cob_id=0x3A0, enabled=False)
    assert od.get(0x1802, 1) == 0x8000_03A0
    od.reset_communication()
    assert od.get(0x1802, 1) == 0x8000_03A0


# --- payload: mapping packs and unpacks bit-exactly -----------------------------------


def test_tpdo1_default_mapping_packs_statusword_position_torque() -> None:
    """0x1A00 = 0x60410010, 0x60640020, 0x60770010: little-endian, in mapping order."""
    od = drive_od()
    od[0x6041].variable.value = 0x1237
    od[0x6064].variable.value = -5
    od[0x6077].variable.value = 100
    svc = PdoService(od)
    (msg,) = svc.on_sync(None, 1_000_000)
    assert msg.arbitration_id == 0x185
    assert bytes(msg.data) == bytes([0x37, 0x12, 0xFB, 0xFF, 0xFF, 0xFF, 0x64, 0x00])
    assert od.get(0x1A00, 1) == 0x6041_0010


def test_tpdo_payload_uses_live_read_hook() -> None:
    """TPDO data is sampled with Variable.get(), so a live read_hook feeds the frame."""
    od = drive_od()
    position = [1000]
    od[0x6064].variable.read_hook = lambda var: position[0]
    svc = PdoService(od)
    position[0] = 0x01020304
    (msg,) = svc.on_sync(None, 1_000_000)
    assert bytes(msg.data[2:6]) == bytes([0x04, 0x03, 0x02, 0x01])


def test_rpdo1_default_mapping_unpacks_into_controlword_target_torque_offset() -> None:
    od = drive_od()
    svc = PdoService(od)
    svc.on_frame(rx(0x205, bytes([0x0F, 0x00, 0x00, 0x00, 0x01, 0x80, 0xF6, 0xFF])), 500_000)
    svc.on_sync(None, 1_000_000)
    assert od.get(0x6040) == 0x000F
    assert od.get(0x607A) == -(2**31) + 0x10000
    assert od.get(0x60B2) == -10


def test_bitwise_mapping_boolean_as_one_bit() -> None:
    """CiA 301 7.4.7.1: mapping lengths are in bits; two BOOLEANs and an UNSIGNED8 fill 10 bits."""
    od = drive_od()
    configure_pdo(od, "tpdo", 2, [(0x2001, 0, 1), (0x2002, 0, 1), (0x6060, 0, 8)], transmission_type=1)
    configure_pdo(od, "rpdo", 2, [(0x2001, 0, 1), (0x2002, 0, 1), (0x6060, 0, 8)],
                  transmission_type=255)
    od[0x2001].variable.value = False
    od[0x2002].variable.value = True
    od[0x6060].variable.value = -1
    svc = PdoService(od)
    frames = {m.arbitration_id: bytes(m.data) for m in svc.on_sync(None, 1_000_000)}
    assert frames[0x285] == bytes([0b1111_1110, 0b0000_0011])
    svc.on_frame(rx(0x305, bytes([0b0000_0101, 0b0000_0000])), 2_000_000)
    assert od.get(0x2001) is True and od.get(0x2002) is False and od.get(0x6060) == 1
    assert not svc.tpdos[2].map.byte_aligned


def test_fast_and_bitwise_paths_agree() -> None:
    """The struct fast path and the shift-and-mask path give the same bytes."""
    od = drive_od()
    od[0x2004].variable.value = 1.5
    od[0x6064].variable.value = -123456
    entries = [mapping_entry(0x2004, 0, 32), mapping_entry(0x6064, 0, 32)]
    pdo_map = compile_map(od, entries, rpdo=False)
    assert pdo_map.byte_aligned
    assert pdo_map.pack() == pdo_map._pack_bits([1.5, -123456])
    assert PdoMap().byte_length == 0


def test_rpdo_dummy_mapping_skips_bytes() -> None:
    """CiA 301 7.4.7.1: data-type indices 0x0001..0x0007 map as dummies in an RPDO."""
    od = drive_od()
    configure_pdo(od, "rpdo", 2, [(0x0006, 0, 16), (0x6060, 0, 8)], transmission_type=254)
    svc = PdoService(od)
    svc.on_frame(rx(0x305, bytes([0xAA, 0xBB, 0x03])), 0)
    assert od.get(0x6060) == 3


# --- transmission types (7.2.2.5, table 71) ------------------------------------------


@pytest.mark.parametrize("tt", [0, 1, 240])
def test_rpdo_synchronous_takes_effect_at_next_sync_only(tt: int) -> None:
    """Types 0..240: received data are actuated at the next SYNC; the latest frame wins."""
    od = drive_od()
    configure_pdo(od, "rpdo", 1, RPDO1_MAP, transmission_type=tt)
    svc = PdoService(od)
    calls: list[tuple[int, int]] = []
    svc.on_rpdo(1, lambda n, t: calls.append((n, t)))
    svc.on_frame(rx(0x205, bytes([1, 0, 0, 0, 0, 0, 0, 0])), 200_000)
    svc.on_frame(rx(0x205, bytes([7, 0, 0, 0, 0, 0, 0, 0])), 400_000)
    assert od.get(0x6040) == 0 and calls == []
    svc.on_sync(None, 1_000_000)
    assert od.get(0x6040) == 7 and calls == [(1, 1_000_000)]
    svc.on_sync(None, 2_000_000)
    assert calls == [(1, 1_000_000)]


def test_sync_tpdo_frames_off_still_actuates_the_synchronous_rpdos() -> None:
    """Behind an EtherCAT ESC (fieldbus.ethercat.node_host) the image carries the process data: a
    SYNC builds no TPDO frame, and the synchronous RPDOs still take effect at it (7.2.2.2)."""
    od = drive_od()
    svc = PdoService(od)
    svc.on_frame(rx(0x205, bytes([7, 0, 0, 0, 0, 0, 0, 0])), 400_000)
    assert [m.arbitration_id for m in svc.on_sync(None, 1_000_000)] == [0x185]
    svc.sync_tpdo_frames = False
    svc.on_frame(rx(0x205, bytes([9, 0, 0, 0, 0, 0, 0, 0])), 1_400_000)
    assert svc.on_sync(None, 2_000_000) == []
    assert od.get(0x6040) == 9


@pytest.mark.parametrize("tt", [254, 255])
def test_rpdo_event_driven_takes_effect_on_receipt(tt: int) -> None:
    od = drive_od()
    configure_pdo(od, "rpdo", 1, RPDO1_MAP, transmission_type=tt)
    svc = PdoService(od)
    svc.on_frame(rx(0x205, bytes([6, 0, 0, 0, 0, 0, 0, 0])), 0)
    assert od.get(0x6040) == 6


def test_rpdo_value_refused_by_object_is_an_event_not_an_exception() -> None:
    od = drive_od()
    configure_pdo(od, "rpdo", 2, [(0x2003, 0, 16), (0x6060, 0, 8)], transmission_type=254)
    svc = PdoService(od)
    svc.on_frame(rx(0x305, (2000).to_bytes(2, "little") + bytes([4])), 0)
    assert od.get(0x2003) == 0 and od.get(0x6060) == 4
    assert svc.drain_events() == [RpdoWriteRefused(2, 0x2003, 0, SdoAbortCode.VALUE_TOO_HIGH)]


def test_rpdo_objects_all_hold_their_new_values_before_any_reacts() -> None:
    """CiA 301 7.2.2: a PDO is one unit. The controlword's change hook (CiA 402 PP: the
    new-set-point bit latches 0x607A) must see the target position of the same RPDO."""
    od = drive_od()
    configure_pdo(od, "rpdo", 1, RPDO1_MAP, transmission_type=254)
    svc = PdoService(od)
    seen: list[int] = []
    od.find(0x6040, 0).change_hooks.append(lambda var: seen.append(od.get(0x607A)))
    svc.on_frame(rx(0x205, bytes([0x1F, 0x00]) + (90000).to_bytes(4, "little", signed=True)
                    + bytes(2)), 0)
    assert seen == [90000]


def test_tpdo_type0_acyclic_synchronous() -> None:
    """Type 0: sent at the SYNC following an application event, and only then."""
    od = drive_od()
    configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=0)
    svc = PdoService(od)
    assert svc.on_sync(None, 1_000_000) == []
    svc.trigger_tpdo(1)
    assert svc.process(1_500_000) == []
    assert len(svc.on_sync(None, 2_000_000)) == 1
    assert svc.on_sync(None, 3_000_000) == []


@pytest.mark.parametrize("n", [1, 2, 5, 240])
def test_tpdo_cyclic_synchronous_every_nth_sync(n: int) -> None:
    od = drive_od()
    configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=n)
    svc = PdoService(od)
    sent = [k for k in range(1, 3 * n + 1) if svc.on_sync(None, k * 1_000_000)]
    assert sent == [n, 2 * n, 3 * n]


def test_tpdo_sync_start_value_0x1800_06() -> None:
    """0x1800:06: with a SYNC counter, the first transmission is at the SYNC whose counter equals it."""
    od = drive_od()
    configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=2, sync_start_value=3)
    svc = PdoService(od)
    sent = [c for c in range(1, 11) if svc.on_sync(c, c * 1_000_000)]
    assert sent == [3, 5, 7, 9]


def test_tpdo_sync_start_value_ignored_without_sync_counter() -> None:
    od = drive_od()
    configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=2, sync_start_value=3)
    svc = PdoService(od)
    assert [k for k in range(1, 5) if svc.on_sync(None, k * 1_000_000)] == [2, 4]


def test_tpdo_type252_rtr_returns_data_sampled_at_sync() -> None:
    od = drive_od()
    configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=252)
    svc = PdoService(od)
    od[0x6041].variable.value = 0x11
    assert svc.on_sync(None, 1_000_000) == []
    od[0x6041].variable.value = 0x22
    (reply,) = svc.on_frame(can.Message(arbitration_id=0x185, is_remote_frame=True, dlc=8,
                                        is_extended_id=False), 1_500_000)
    assert reply.arbitration_id == 0x185 and reply.data[0] == 0x11


def test_tpdo_type253_rtr_returns_current_data_unless_rtr_not_allowed() -> None:
    """Type 253 answers an RTR with current data; COB-ID bit 30 set means no RTR allowed."""
    od = drive_od()
    configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=253)
    svc = PdoService(od)
    od[0x6041].variable.value = 0x33
    rtr = can.Message(arbitration_id=0x185, is_remote_frame=True, dlc=8, is_extended_id=False)
    (reply,) = svc.on_frame(rtr, 0)
    assert reply.data[0] == 0x33
    configure_pdo(od, "tpdo", 1, TPDO1_MAP, transmission_type=253, cob_id=0x185)
    sdo_write(od, 0x1800, 1, 0x4000_0185)
    assert svc.on_frame(rtr, 0) == []


@pytest.mark.parametrize("tt", [254, 255])
def test_tpdo_event_driven_sends_on_application_event(tt: int) -> None:
    od = drive_od()
    configure_pdo(od, "tpdo", 2, [(0x6041, 0, 16)], transmission_type=tt)
    svc = PdoService(od)
    assert svc.process(0) == [] and svc.next_deadline_ns() is None
    svc.trigger_tpdo(2)
    assert svc.next_deadline_ns() == AT_ONCE_NS
    (msg,) = svc.process(0)
    assert msg.arbitration_id == 0x285
    assert svc.process(1_000_000) == []
    assert all(m.arbitration_id != 0x285 for m in svc.on_sync(None, 2_000_000))


def test_tpdo_inhibit_time_0x1800_03() -> None:
    """A burst of events yields frames no closer than the inhibit time (10 x 100 us = 1 ms)."""
    od = drive_od()
    svc = make_event_tpdo(od, inhibit_time_100us=10)
    sent: list[int] = []
    t = 0
    for k in range(40):  # an event every 0.1 ms for 4 ms
        t = k * 100_000
        svc.trigger_tpdo(2)
        deadline = svc.next_deadline_ns()
        assert deadline is not None
        if deadline <= t:
            sent += [t for _ in svc.process(t)]
    gaps = [b - a for a, b in zip(sent, sent[1:], strict=False)]
    assert len(sent) == 4 and all(g >= 1_000_000 for g in gaps)
    svc.trigger_tpdo(2)
    assert svc.next_deadline_ns() == sent[-1] + 1_000_000


def test_tpdo_event_timer_0x1800_05_starts_on_reset_and_restarts_on_event() -> None:
    """Event timer 10 ms: a frame every 10 ms from entering OPERATIONAL; an event restarts the period."""
    od = drive_od()
    svc = make_event_tpdo(od, event_timer_ms=10)
    svc.reset(1_000_000_000)
    times: list[int] = []
    for _ in range(3):
        deadline = svc.next_deadline_ns()
        assert deadline is not None
        times += [deadline for _ in svc.process(deadline)]
    assert times == [1_010_000_000, 1_020_000_000, 1_030_000_000]
    svc.trigger_tpdo(2)
    assert len(svc.process(1_035_000_000)) == 1
    assert svc.next_deadline_ns() == 1_045_000_000


def test_tpdo_inhibit_and_sync_start_rules_apply_only_while_invalid() -> None:
    """0x1800:03 and :06 may change only while the TPDO is invalid (CANopenNode; 0x06090030)."""
    od = drive_od()
    assert abort_of(od, 0x1800, 3, 5) == SdoAbortCode.INVALID_VALUE
    assert abort_of(od, 0x1800, 6, 2) == SdoAbortCode.INVALID_VALUE
    invalidate(od, 0x1800)
    sdo_write(od, 0x1800, 3, 5)
    assert abort_of(od, 0x1800, 6, 241) == SdoAbortCode.INVALID_VALUE


# --- dynamic re-mapping (7.2.2.4, 7.5.2.36) -----------------------------------------


def test_remap_procedure_step_by_step_over_sdo() -> None:
    """The five steps re-map TPDO1 to modes display + position, and the service follows."""
    od = drive_od()
    svc = PdoService(od)
    od[0x6061].variable.value = 8
    od[0x6064].variable.value = 1
    sdo_write(od, 0x1800, 1, 0x8000_0185)  # (1) invalid
    assert svc.on_sync(None, 1_000_000) == []
    sdo_write(od, 0x1A00, 0, 0)  # (2) mapping disabled
    sdo_write(od, 0x1A00, 1, 0x6061_0008)  # (3) entries
    sdo_write(od, 0x1A00, 2, 0x6064_0020)
    sdo_write(od, 0x1A00, 0, 2)  # (4) mapping enabled
    sdo_write(od, 0x1800, 1, 0x0000_0185)  # (5) valid
    (msg,) = svc.on_sync(None, 2_000_000)
    assert bytes(msg.data) == bytes([8, 1, 0, 0, 0])


def test_remap_rpdo_new_cob_id_updates_dispatch() -> None:
    od = drive_od()
    svc = PdoService(od)
    invalidate(od, 0x1400)
    assert svc.rpdo_cob_ids() == frozenset()
    sdo_write(od, 0x1400, 1, 0x0000_0222)
    assert svc.rpdo_cob_ids() == {0x222}
    sdo_write(od, 0x1400, 2, 255)
    svc.on_frame(rx(0x222, bytes([9, 0, 0, 0, 0, 0, 0, 0])), 0)
    assert od.get(0x6040) == 9


def test_0x1600_entry_write_while_pdo_valid_is_unsupported_access() -> None:
    od = drive_od()
    assert abort_of(od, 0x1A00, 1, 0x6061_0008) == SdoAbortCode.UNSUPPORTED_ACCESS
    assert abort_of(od, 0x1600, 0, 0) == SdoAbortCode.UNSUPPORTED_ACCESS


def test_0x1600_entry_write_while_sub0_nonzero_is_unsupported_access() -> None:
    od = drive_od()
    invalidate(od, 0x1400)
    assert abort_of(od, 0x1600, 1, 0x6060_0008) == SdoAbortCode.UNSUPPORTED_ACCESS


@pytest.mark.parametrize(
    ("index", "entry", "code"),
    [
        (0x1A00, 0x5FFF_0010, SdoAbortCode.OBJECT_DOES_NOT_EXIST),  # no such index
        (0x1A00, 0x6041_0110, SdoAbortCode.OBJECT_DOES_NOT_EXIST),  # no such sub-index
        (0x1A00, 0x6502_0020, SdoAbortCode.OBJECT_NOT_MAPPABLE),  # pdo_mappable False
        (0x1600, 0x6041_0010, SdoAbortCode.OBJECT_NOT_MAPPABLE),  # RPDO needs writable
        (0x1A00, 0x2000_0008, SdoAbortCode.OBJECT_NOT_MAPPABLE),  # TPDO needs readable
        (0x1A00, 0x6041_0008, SdoAbortCode.OBJECT_NOT_MAPPABLE),  # length is not the object's
        (0x1A00, 0x0006_0010, SdoAbortCode.OBJECT_NOT_MAPPABLE),  # dummy in a TPDO
        (0x1600, 0x6040_0000, SdoAbortCode.OBJECT_NOT_MAPPABLE),  # zero length
        (0x1600, 0x2005_0048, SdoAbortCode.PDO_LENGTH_EXCEEDED),  # one object > 64 bits
    ],
)
def test_mapping_entry_abort_codes_step3(index: int, entry: int, code: int) -> None:
    """CiA 301 7.2.2.4 step 3: 0x06020000 missing, 0x06040041 not mappable, 0x06040042 too long."""
    od = drive_od()
    invalidate(od, index - 0x200)
    sdo_write(od, index, 0, 0)
    before = od.get(index, 1)
    assert abort_of(od, index, 1, entry) == code
    assert od.get(index, 1) == before  # a refused value is not stored


def test_mapping_sub0_total_length_over_64_bits() -> None:
    """Step 4: the mapped objects would exceed 8 bytes -> 0x06040042."""
    od = drive_od()
    invalidate(od, 0x1A00 - 0x200)
    sdo_write(od, 0x1A00, 0, 0)
    for sub, entry in enumerate([0x6064_0020, 0x6064_0020, 0x6041_0010], start=1):
        sdo_write(od, 0x1A00, sub, entry)
    assert abort_of(od, 0x1A00, 0, 3) == SdoAbortCode.PDO_LENGTH_EXCEEDED
    sdo_write(od, 0x1A00, 0, 2)


def test_mapping_sub0_above_entries_supported() -> None:
    """Sub-index 0 beyond the 8 entries held -> 0x06040042; beyond the standard's 64 -> 0x06090031."""
    od = drive_od()
    invalidate(od, 0x1400)
    assert abort_of(od, 0x1600, 0, 9) == SdoAbortCode.PDO_LENGTH_EXCEEDED
    assert abort_of(od, 0x1600, 0, 65) == SdoAbortCode.VALUE_TOO_HIGH


def test_mapping_sub0_with_empty_entry_is_refused() -> None:
    od = drive_od()
    invalidate(od, 0x1400)
    sdo_write(od, 0x1600, 0, 0)
    assert abort_of(od, 0x1600, 0, 4) == SdoAbortCode.OBJECT_DOES_NOT_EXIST


def test_0x1400_cob_id_change_of_valid_pdo_is_invalid_value() -> None:
    """CiA 301 7.5.2.35: bits 0..28 may not change while the PDO exists (bit 31 = 0)."""
    od = drive_od()
    assert abort_of(od, 0x1400, 1, 0x0000_0206) == SdoAbortCode.INVALID_VALUE
    sdo_write(od, 0x1400, 1, 0x0000_0205)  # same value: fine


@pytest.mark.parametrize("cob", [0x0000_0701, 0x0000_0000, 0x0000_0581, 0x2000_0205, 0x0001_0205])
def test_0x1400_cob_id_restricted_or_not_11_bit_is_invalid_value(cob: int) -> None:
    od = drive_od()
    invalidate(od, 0x1400)
    assert abort_of(od, 0x1400, 1, cob) == SdoAbortCode.INVALID_VALUE


def test_cob_id_valid_without_mapping_is_invalid_value() -> None:
    od = drive_od()
    assert abort_of(od, 0x1403, 1, 0x0000_0505) == SdoAbortCode.INVALID_VALUE


@pytest.mark.parametrize(("index", "tt"), [(0x1800, 241), (0x1800, 251), (0x1400, 241), (0x1400, 252),
                                           (0x1400, 253)])
def test_transmission_type_reserved_values(index: int, tt: int) -> None:
    """Table 71: 241..251 reserved; 252/253 (RTR-only) exist for TPDOs only."""
    od = drive_od()
    assert abort_of(od, index, 2, tt) == SdoAbortCode.INVALID_VALUE


def test_restored_mapping_that_cannot_be_used_is_an_event() -> None:
    """A mapping the dictionary holds by default but that does not resolve leaves the PDO off."""
    od = drive_od()
    od[0x1A01][1].default = 0x7777_0010
    od[0x1A01][0].default = 1
    od[0x1801][1].default = 0x280
    od.reset_communication()
    svc = PdoService(od)
    assert not svc.tpdos[2].valid
    assert svc.drain_events() == [PdoMappingError("tpdo", 2, SdoAbortCode.OBJECT_DOES_NOT_EXIST)]


# --- RPDO errors (table 21) ----------------------------------------------------------


def test_rpdo_short_is_not_processed_emcy_0x8210() -> None:
    od = drive_od()
    svc = PdoService(od)
    svc.on_frame(rx(0x205, bytes([5, 0, 0])), 0)
    svc.on_sync(None, 1_000_000)
    assert od.get(0x6040) == 0
    assert svc.drain_events() == [RpdoLengthError(1, 8, 3, EMCY_PDO_LENGTH_ERROR)]
    svc.on_frame(rx(0x205, bytes([5, 0, 0])), 2_000_000)
    assert svc.drain_events() == []  # reported on the change, not per frame


def test_rpdo_long_is_processed_emcy_0x8220_then_ok() -> None:
    od = drive_od()
    configure_pdo(od, "rpdo", 2, [(0x6060, 0, 8)], transmission_type=254)
    svc = PdoService(od)
    svc.on_frame(rx(0x305, bytes([3, 0xFF, 0xFF])), 0)
    assert od.get(0x6060) == 3
    assert svc.drain_events() == [RpdoLengthError(2, 1, 3, EMCY_PDO_LENGTH_EXCEEDED)]
    svc.on_frame(rx(0x305, bytes([4])), 1_000_000)
    assert svc.drain_events() == [RpdoLengthOk(2)]


def test_rpdo_event_timer_0x1400_05_deadline_monitoring_emcy_0x8250() -> None:
    """Monitoring starts with the first RPDO received; a miss gives one event; a new RPDO clears it."""
    od = drive_od()
    configure_pdo(od, "rpdo", 1, RPDO1_MAP, transmission_type=1, event_timer_ms=100)
    svc = PdoService(od)
    assert svc.next_deadline_ns() is None
    svc.process(1_000_000_000)
    assert svc.drain_events() == []
    svc.on_frame(rx(0x205, bytes(8)), 1_000_000_000)
    assert svc.next_deadline_ns() == 1_100_000_000
    svc.process(1_099_000_000)
    assert svc.drain_events() == []
    svc.process(1_100_000_000)
    assert svc.drain_events() == [RpdoTimeout(1, 100_000_000, EMCY_RPDO_TIMEOUT)]
    assert svc.next_deadline_ns() is None
    svc.process(1_500_000_000)
    assert svc.drain_events() == []
    svc.on_frame(rx(0x205, bytes(8)), 1_600_000_000)
    assert svc.drain_events() == [RpdoTimeoutCleared(1)]


def test_frames_that_are_not_pdos_are_ignored() -> None:
    od = drive_od()
    svc = PdoService(od)
    assert svc.on_frame(can.Message(arbitration_id=0x205, is_extended_id=True, data=bytes(8)), 0) == []
    assert svc.on_frame(rx(0x206, bytes(8)), 0) == []
    assert svc.on_frame(can.Message(arbitration_id=0x205, is_remote_frame=True, is_extended_id=False), 0) == []
    svc.on_sync(None, 1_000_000)
    assert od.get(0x6040) == 0 and svc.drain_events() == []


def test_trigger_unknown_tpdo_names_it() -> None:
    svc = PdoService(drive_od())
    with pytest.raises(ValueError, match="TPDO7"):
        svc.trigger_tpdo(7)
    with pytest.raises(ValueError, match="RPDO7"):
        svc.on_rpdo(7, lambda n, t: None)


def test_detached_service_no_longer_follows_the_dictionary() -> None:
    od = drive_od()
    old = PdoService(od)
    old.detach()
    new = PdoService(od)
    invalidate(od, 0x1400)
    assert old.rpdo_cob_ids() == {0x205} and new.rpdo_cob_ids() == frozenset()
