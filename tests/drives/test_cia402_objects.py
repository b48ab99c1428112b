"""CiA 402-2 object descriptions (data type, access, PDO mapping) and the factor group scaling."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drives.cia402.modes import loop_setpoints_from_od
from drives.cia402.objects import (
    add_cia402_objects,
    attach_state_machine_options,
    homing_from_od,
    interpolation_period_s,
    profile_position_from_od,
    profile_velocity_from_od,
)
from drives.cia402.state_machine import AfterStop, DeviceStateMachine
from fieldbus.cia301.abort import SdoAbortCode, SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, ObjectType
from fieldbus.cia402.modes import ModesOfOperation, modes_in_mask
from fieldbus.cia402.scaling import ScalingFactors

I8, I16, I32 = DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32
U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32

#: (index, sub) -> (type, access, PDO mappable), from the CiA 402-2 object descriptions.
EXPECTED = {
    (0x603F, 0): (U16, "ro", True),
    (0x6040, 0): (U16, "rww", True),
    (0x6041, 0): (U16, "ro", True),
    (0x605A, 0): (I16, "rw", False),
    (0x605B, 0): (I16, "rw", False),
    (0x605C, 0): (I16, "rw", False),
    (0x605D, 0): (I16, "rw", False),
    (0x605E, 0): (I16, "rw", False),
    (0x6060, 0): (I8, "rww", True),
    (0x6061, 0): (I8, "ro", True),
    (0x6062, 0): (I32, "ro", True),
    (0x6063, 0): (I32, "ro", True),
    (0x6064, 0): (I32, "ro", True),
    (0x6065, 0): (U32, "rw", True),
    (0x6066, 0): (U16, "rw", True),
    (0x6067, 0): (U32, "rw", True),
    (0x6068, 0): (U16, "rw", True),
    (0x606B, 0): (I32, "ro", True),
    (0x606C, 0): (I32, "ro", True),
    (0x6071, 0): (I16, "rww", True),
    (0x6072, 0): (U16, "rww", True),
    (0x6073, 0): (U16, "rw", True),
    (0x6075, 0): (U32, "rw", False),
    (0x6076, 0): (U32, "rw", False),
    (0x6077, 0): (I16, "ro", True),
    (0x6078, 0): (I16, "ro", True),
    (0x607A, 0): (I32, "rww", True),
    (0x607C, 0): (I32, "rw", False),
    (0x607D, 1): (I32, "rw", False),
    (0x607D, 2): (I32, "rw", False),
    (0x607F, 0): (U32, "rw", True),
    (0x6080, 0): (U32, "rw", True),
    (0x6081, 0): (U32, "rww", True),
    (0x6083, 0): (U32, "rww", True),
    (0x6084, 0): (U32, "rww", True),
    (0x6085, 0): (U32, "rw", True),
    (0x6086, 0): (I16, "rw", True),
    (0x608F, 1): (U32, "rw", False),
    (0x608F, 2): (U32, "rw", False),
    (0x6091, 1): (U32, "rw", False),
    (0x6091, 2): (U32, "rw", False),
    (0x6092, 1): (U32, "rw", False),
    (0x6092, 2): (U32, "rw", False),
    (0x6098, 0): (I8, "rw", True),
    (0x6099, 1): (U32, "rw", False),
    (0x6099, 2): (U32, "rw", False),
    (0x609A, 0): (U32, "rw", True),
    (0x60B1, 0): (I32, "rww", True),
    (0x60B2, 0): (I16, "rww", True),
    (0x60C2, 1): (U8, "rw", False),
    (0x60C2, 2): (I8, "rw", False),
    (0x60F4, 0): (I32, "ro", True),
    (0x60FD, 0): (U32, "ro", True),
    (0x60FF, 0): (I32, "rww", True),
    (0x6502, 0): (U32, "ro", False),
}


@pytest.fixture()
def od() -> ObjectDictionary:
    d = ObjectDictionary(node_id=3)
    add_cia402_objects(d)
    return d


@pytest.mark.parametrize(("index", "sub"), sorted(EXPECTED))
def test_object_type_access_and_pdo_mapping_per_cia402(od: ObjectDictionary, index: int, sub: int) -> None:
    var = od.find(index, sub)
    dt, access, pdo = EXPECTED[(index, sub)]
    assert var.data_type is dt
    assert var.access is AccessType(access)
    assert var.pdo_mappable is pdo


def test_arrays_and_records_have_the_standard_layout(od: ObjectDictionary) -> None:
    for index in (0x607D, 0x608F, 0x6091, 0x6092, 0x6099):
        assert od[index].object_type is ObjectType.ARRAY
        assert od.get(index, 0) == 2
    assert od[0x60C2].object_type is ObjectType.RECORD
    assert od[0x6099][1].name == "Speed during search for switch"
    assert od[0x6099][2].name == "Speed during search for zero"
    assert od[0x607D][1].name.startswith("Min") and od[0x607D][2].name.startswith("Max")
    assert interpolation_period_s(od) == pytest.approx(1e-3)


def test_units_are_named_in_the_objects(od: ObjectDictionary) -> None:
    assert od.find(0x6064).unit == "counts"
    assert od.find(0x606C).unit == "counts/s"
    assert "per mille" in od.find(0x6077).unit
    assert od.find(0x6076).unit == "mNm"


def test_supported_drive_modes_0x6502_bits(od: ObjectDictionary) -> None:
    """6.5.3: bit 0 pp, 2 pv, 5 hm, 7 csp, 8 csv, 9 cst."""
    assert od.get(0x6502) == (1 << 0) | (1 << 2) | (1 << 5) | (1 << 7) | (1 << 8) | (1 << 9)
    assert set(modes_in_mask(od.get(0x6502))) == {
        ModesOfOperation.PROFILE_POSITION, ModesOfOperation.PROFILE_VELOCITY,
        ModesOfOperation.HOMING, ModesOfOperation.CYCLIC_SYNC_POSITION,
        ModesOfOperation.CYCLIC_SYNC_VELOCITY, ModesOfOperation.CYCLIC_SYNC_TORQUE}


def test_statusword_is_read_only_over_sdo(od: ObjectDictionary) -> None:
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x6041).write_bytes(b"\x00\x00")
    assert exc.value.code == SdoAbortCode.WRITE_OF_READ_ONLY


@pytest.mark.parametrize("mode", [2, 4, 5, 7, 11, -1, 127])
def test_writing_an_unsupported_mode_to_0x6060_aborts_with_value_range(od: ObjectDictionary,
                                                                        mode: int) -> None:
    """0x6060 accepts only modes in 0x6502: else SDO abort 0x06090030."""
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x6060).write_bytes(mode.to_bytes(1, "little", signed=True))
    assert exc.value.code == 0x06090030
    assert od.get(0x6060) == 0


def test_writing_a_supported_mode_to_0x6060_is_taken(od: ObjectDictionary) -> None:
    od.find(0x6060).write_bytes(bytes([8]))
    assert od.get(0x6060) == ModesOfOperation.CYCLIC_SYNC_POSITION


def test_a_drive_with_fewer_modes_refuses_the_others() -> None:
    od = ObjectDictionary()
    add_cia402_objects(od, supported_modes=1 << 7)
    od.find(0x6060).write_bytes(bytes([8]))
    with pytest.raises(SdoAbortError):
        od.find(0x6060).write_bytes(bytes([1]))


def test_quick_stop_option_code_range(od: ObjectDictionary) -> None:
    with pytest.raises(SdoAbortError) as exc:
        od.find(0x605A).write_bytes((9).to_bytes(2, "little"))
    assert exc.value.code == SdoAbortCode.VALUE_TOO_HIGH


def test_unknown_axis_default_is_named() -> None:
    with pytest.raises(ValueError, match="encoder_lines"):
        add_cia402_objects(ObjectDictionary(), encoder_lines=4)


# --- scaling --------------------------------------------------------------------------------


def test_scaling_from_the_factor_group(od: ObjectDictionary) -> None:
    """counts/m = 0x608F:1/0x608F:2 x 0x6091:1/0x6091:2 / (0x6092:1 µm / 0x6092:2)."""
    od.set(0x608F, 1, 4096)
    od.set(0x6091, 1, 5)  # 5 motor revolutions ...
    od.set(0x6091, 2, 2)  # ... per 2 shaft revolutions
    od.set(0x6092, 1, 5000)  # 5 mm per shaft revolution
    sc = ScalingFactors.from_od(od)
    assert sc.counts_per_m == pytest.approx(4096 * 2.5 / 5e-3)
    assert sc.position_to_counts(0.005) == round(4096 * 2.5)
    # 1 Nm on a 2 mm/rev lead (per motor rev) pushes 2 pi / 2e-3 N.
    assert sc.lead_m_per_motor_rev == pytest.approx(2e-3)
    assert sc.per_mille_to_force(1000) == pytest.approx(2 * math.pi / 2e-3)


@given(st.floats(-1.0, 1.0, allow_nan=False))
def test_scaling_round_trips_within_one_count(position_m: float) -> None:
    sc = ScalingFactors()
    counts = sc.position_to_counts(position_m)
    assert abs(sc.counts_to_position(counts) - position_m) <= 0.5 / sc.counts_per_m + 1e-15
    assert sc.position_to_counts(sc.counts_to_position(counts)) == counts
    assert sc.velocity_to_counts(sc.counts_to_velocity(counts)) == counts
    assert sc.acceleration_to_counts(sc.counts_to_acceleration(counts)) == counts


@given(st.integers(-32768, 32767))
def test_torque_scaling_round_trips_per_mille(per_mille: int) -> None:
    sc = ScalingFactors(rated_torque_mnm=1234)
    assert sc.force_to_per_mille(sc.per_mille_to_force(per_mille)) == per_mille
    assert sc.torque_to_per_mille(sc.per_mille_to_torque(per_mille)) == per_mille


def test_scaling_rejects_zero_factors() -> None:
    with pytest.raises(ValueError, match="feed_um"):
        ScalingFactors(feed_um=0)


def test_csp_setpoints_from_the_od_enter_as_demand_and_feed_forwards(od: ObjectDictionary) -> None:
    """Clause 14: 0x607A demand, 0x60B1 velocity feed-forward, 0x60B2 torque feed-forward (SI)."""
    sc = ScalingFactors.from_od(od)
    od.set(0x607A, 0, 250_000)
    od.set(0x60B1, 0, 100_000)
    od.set(0x60B2, 0, 50)
    sp = loop_setpoints_from_od(od, sc, ModesOfOperation.CYCLIC_SYNC_POSITION)
    assert sp.position_m == pytest.approx(0.25)
    assert sp.velocity_m_s == pytest.approx(0.1)
    assert sp.force_n == pytest.approx(sc.per_mille_to_force(50))


def test_option_codes_written_over_sdo_reach_the_state_machine(od: ObjectDictionary) -> None:
    """0x605A written by a master changes the quick stop reaction (CiA 402-2, 6.5.2)."""
    machine = DeviceStateMachine()
    attach_state_machine_options(od, machine)
    assert machine.quick_stop_option_code == 2
    od.find(0x605A).write_bytes((6).to_bytes(2, "little"))
    assert machine.quick_stop_option_code == 6
    for cw in (0x06, 0x07, 0x0F, 0x02):
        machine.apply(cw)
    assert machine.stop_action is not None and machine.stop_action.after is AfterStop.STAY


def test_profile_and_homing_objects_configure_the_generators_in_si(od: ObjectDictionary) -> None:
    sc = ScalingFactors.from_od(od)
    od.set(0x6081, 0, 200_000)  # 0.2 m/s at 1e6 counts/m
    gen = profile_position_from_od(od, sc)
    assert gen.profile_velocity == pytest.approx(0.2)
    assert gen.position_window == pytest.approx(od.get(0x6067) / 1e6)
    pv = profile_velocity_from_od(od, sc)
    assert pv.profile_deceleration == pytest.approx(od.get(0x6084) / 1e6)
    od.set(0x6098, 0, 34)
    od.set(0x607C, 0, -10)
    h = homing_from_od(od)
    assert h.method == 34 and h.home_offset == -10
    assert (h.speed_switch, h.speed_zero) == (od.get(0x6099, 1), od.get(0x6099, 2))
    h.update(0x1F, 0)  # bit 4 rising edge starts homing
    assert h.running
    h.update(0x10F, 0)  # bit 8 halt
    assert not h.running
