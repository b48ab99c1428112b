"""Arbitrary frames, SYNCs and SDO writes into the PDO service (CiA 301, 7.2.2).

A bus can carry anything. Whatever arrives, the PDO service must not raise
(bus-caused errors are events or SDO aborts, never exceptions), every mapped
object must keep a value valid for its data type, and a TPDO never carries more
than 8 bytes.
"""

from __future__ import annotations

import math

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldbus.cia301.abort import SdoAbortError
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary, Variable
from fieldbus.cia301.pdo import PdoService, add_pdo_objects, configure_pdo

NODE = 5
SETTINGS = settings(max_examples=120, deadline=None)
PDO_IDS = [0x205, 0x305, 0x405, 0x505, 0x185, 0x285]


def fuzz_od() -> tuple[ObjectDictionary, list[Variable]]:
    od = ObjectDictionary(node_id=NODE)
    mapped = [
        od.add_variable(0x6040, "Controlword", DataType.UNSIGNED16, pdo_mappable=True),
        od.add_variable(0x607A, "Target position", DataType.INTEGER32, pdo_mappable=True),
        od.add_variable(0x60B2, "Torque offset", DataType.INTEGER16, pdo_mappable=True),
        od.add_variable(0x6060, "Modes of operation", DataType.INTEGER8, pdo_mappable=True),
        od.add_variable(0x2001, "Flag A", DataType.BOOLEAN, pdo_mappable=True),
        od.add_variable(0x2002, "Flag B", DataType.BOOLEAN, pdo_mappable=True),
        od.add_variable(0x2003, "Limited", DataType.INTEGER16, low_limit=-100, high_limit=100,
                        pdo_mappable=True),
        od.add_variable(0x2004, "Velocity", DataType.REAL32, pdo_mappable=True),
        od.add_variable(0x2005, "Counter", DataType.UNSIGNED64, pdo_mappable=True),
    ]
    od.add_variable(0x6041, "Statusword", DataType.UNSIGNED16, access=AccessType.RO, pdo_mappable=True)
    add_pdo_objects(od)
    configure_pdo(od, "rpdo", 1, [(0x6040, 0, 16), (0x607A, 0, 32), (0x60B2, 0, 16)],
                  transmission_type=1, event_timer_ms=5)
    configure_pdo(od, "rpdo", 2, [(0x2001, 0, 1), (0x2002, 0, 1), (0x6060, 0, 8), (0x2003, 0, 16)],
                  transmission_type=254)
    configure_pdo(od, "rpdo", 3, [(0x0005, 0, 8), (0x2004, 0, 32)], transmission_type=255)
    configure_pdo(od, "rpdo", 4, [(0x2005, 0, 64)], transmission_type=0)
    configure_pdo(od, "tpdo", 1, [(0x6041, 0, 16), (0x607A, 0, 32), (0x2001, 0, 1)], transmission_type=1)
    configure_pdo(od, "tpdo", 2, [(0x2004, 0, 32), (0x2003, 0, 16)], transmission_type=254,
                  inhibit_time_100us=5, event_timer_ms=2)
    return od, mapped


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    cob = draw(st.one_of(st.sampled_from(PDO_IDS), st.integers(0, 0x7FF)))
    dlc = draw(st.integers(0, 8))
    data = draw(st.binary(min_size=dlc, max_size=dlc))
    remote = draw(st.integers(0, 5)) == 0
    return can.Message(arbitration_id=cob, data=data, dlc=dlc, is_remote_frame=remote,
                       is_extended_id=draw(st.integers(0, 9)) == 0)


steps = st.lists(
    st.one_of(
        st.tuples(st.just("frame"), frames()),
        st.tuples(st.just("sync"), st.one_of(st.none(), st.integers(1, 240))),
        st.tuples(st.just("time"), st.integers(0, 10_000_000)),  # ns
        st.tuples(st.just("event"), st.sampled_from([1, 2])),
    ),
    max_size=40,
)


def assert_valid(var: Variable) -> None:
    """The stored value fits the object's data type and passes its own range check.

    (Defaults such as a BOOLEAN's 0 are the dictionary's; values a PDO writes are bool/float.)
    """
    value = var.value
    dt = var.data_type
    if dt is DataType.BOOLEAN:
        assert value in (False, True)
    elif dt.is_float:
        assert isinstance(value, (int, float)) and not isinstance(value, bool)
        if not math.isnan(value):
            var.check_value(value)
    else:
        assert isinstance(value, int) and not isinstance(value, bool)
        var.check_value(value)


def run(svc: PdoService, script: list[tuple[str, object]]) -> None:
    now = 0
    for kind, arg in script:
        if kind == "frame":
            assert isinstance(arg, can.Message)
            out = svc.on_frame(arg, now)
        elif kind == "sync":
            out = svc.on_sync(arg, now)  # type: ignore[arg-type]
        elif kind == "event":
            svc.trigger_tpdo(arg)  # type: ignore[arg-type]
            out = svc.process(now)
        else:
            now += int(arg)  # type: ignore[call-overload]
            out = svc.process(now)
        for msg in out:
            assert len(msg.data) <= 8 and not msg.is_extended_id
        deadline = svc.next_deadline_ns()
        assert deadline is None or deadline >= now
    svc.drain_events()


@SETTINGS
@given(steps)
def test_arbitrary_frames_and_syncs_never_raise_and_keep_values_valid(script: list[tuple[str, object]]) -> None:
    """CiA 301 7.2.2: any ID, DLC 0..8, any bytes, interleaved with SYNC and time."""
    od, mapped = fuzz_od()
    svc = PdoService(od)
    run(svc, script)
    for var in mapped:
        assert_valid(var)


PDO_RECORD_SUBS = [(i, s) for i in (0x1400, 0x1401, 0x1800, 0x1801) for s in (1, 2, 5)] + [
    (0x1800, 3), (0x1800, 6)] + [(i, s) for i in (0x1600, 0x1601, 0x1A00, 0x1A01) for s in range(0, 9)]
ENTRIES = [0x6040_0010, 0x607A_0020, 0x2001_0001, 0x2004_0020, 0x2005_0040, 0x0006_0010, 0x6041_0010,
           0x6041_0008, 0x1234_0010]


@SETTINGS
@given(
    st.lists(
        st.tuples(
            st.sampled_from(PDO_RECORD_SUBS),
            st.one_of(st.sampled_from(ENTRIES), st.integers(0, 0xFF),
                      st.sampled_from([0x8000_0205, 0x205, 0x8000_0185, 0x185, 0x4000_0185, 0x8000_0222]),
                      st.integers(0, 2**32 - 1)),
        ),
        max_size=30,
    ),
    steps,
)
def test_arbitrary_sdo_writes_to_pdo_records_then_traffic(
    writes: list[tuple[tuple[int, int], int]], script: list[tuple[str, object]]
) -> None:
    """Any SDO download to 0x14xx/0x16xx/0x18xx/0x1Axx is stored or aborted; the service stays sound."""
    od, mapped = fuzz_od()
    svc = PdoService(od)
    for (index, sub), value in writes:
        var = od.find(index, sub)
        lo, hi = var.data_type.range  # type: ignore[misc]
        try:
            var.write_bytes(var.encode(min(max(value, lo), hi)))
        except SdoAbortError:
            pass
    for pdo in svc.pdos():
        assert pdo.map.bit_length <= 64
        assert not pdo.valid or pdo.map.objects
    run(svc, script)
    for var in mapped:
        assert_valid(var)
