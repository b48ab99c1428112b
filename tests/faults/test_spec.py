"""``--fault`` specs: each action parsed into the rule it names, bad specs refused naming the key,
and a plan installed on the simulated CAN link with the effect ISO 11898-1 gives it."""

from __future__ import annotations

import can
import pytest

from fieldbus.can.confinement import ErrorKind
from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock
from fieldbus.faults.link import install_on_link
from fieldbus.faults.rules import FaultAction, FaultRule, IdFilter, NodeFault
from fieldbus.faults.spec import FaultSpecError, parse_fault, parse_faults, resolve_names


def rule(spec: str) -> FaultRule:
    parsed = parse_fault(spec)
    assert isinstance(parsed, FaultRule)
    return parsed


def test_drop_with_id_and_probability() -> None:
    r = rule("drop:id=0x181,p=0.01")
    assert r.action is FaultAction.DROP and r.filter == IdFilter.of(0x181) and r.probability == 0.01


def test_id_lists_and_match_mask_as_an_acceptance_filter() -> None:
    assert rule("corrupt:id=0x181+0x182").filter.ids == frozenset({0x181, 0x182})
    every_tpdo1 = rule("corrupt:id=0x180/0x780").filter
    assert every_tpdo1.matches(0x185, False) and not every_tpdo1.matches(0x285, False)


def test_sync_jitter_is_a_delay_of_cob_id_0x080_cia301_7_2_5() -> None:
    r = rule("sync-jitter:jitter=200us,dist=normal")
    assert r.action is FaultAction.DELAY and r.filter == IdFilter.of(0x080)
    assert r.jitter_s == pytest.approx(200e-6) and r.jitter == "normal" and r.label == "SYNC jitter"


def test_times_take_units_and_schedules_several() -> None:
    r = rule("error:kind=ack,id=0x201,at=1s;1500ms;2000000us,count=2,bit=12,detected-by=X1")
    assert r.error is ErrorKind.ACK and r.at_s == (1.0, 1.5, 2.0) and r.max_count == 2
    assert r.bit_position == 12 and r.detected_by == "X1"
    d = rule("delay:id=0x201,delay=2ms,from=1s,until=3s")
    assert d.delay_s == pytest.approx(2e-3) and (d.start_s, d.stop_s) == (1.0, 3.0)


def test_silent_drop_names_its_receivers() -> None:
    assert rule("silent-drop:id=0x181,to=master+X2").receivers == frozenset({"master", "X2"})


def test_node_faults() -> None:
    assert parse_fault("kill:node=X2,at=5s") == NodeFault("kill", "X2", 5.0, None)
    assert parse_fault("freeze:node=3,at=2s,for=300ms") == NodeFault("freeze", "3", 2.0, 0.3)


@pytest.mark.parametrize(("spec", "names"), [
    ("explode:id=1", "unknown action 'explode'"),
    ("drop:idd=0x181", "unknown key 'idd' for drop"),
    ("drop:id=0x181,p=2", "p: probability 2.0 is outside 0..1"),
    ("drop:id=xyz", "id: 'xyz' is not an integer"),
    ("delay:id=0x80,delay=fast", "delay: 'fast' is not a time"),
    ("delay:id=0x80", "delay: missing"),
    ("error:id=0x80", "kind: missing"),
    ("error:kind=purple", "kind: 'purple' is not one of"),
    ("kill:at=1s", "node: missing"),
    ("drop:p", "'p' needs a value"),
    ("drop:p=0.1,p=0.2", "p given twice"),
    ("sync-jitter", "jitter: missing"),
])
def test_a_bad_spec_is_refused_naming_the_key(spec: str, names: str) -> None:
    with pytest.raises(FaultSpecError, match="--fault") as exc:
        parse_fault(spec)
    assert names in str(exc.value)


def test_node_ids_resolve_to_port_names_and_unknown_nodes_are_refused() -> None:
    plan = parse_faults(["kill:node=2,at=1s", "drop:sender=0x7F,id=0x080"])
    plan = resolve_names(plan, ["X1", "X2", "master"], {1: "X1", 2: "X2", 0x7F: "master"})
    assert plan.node_faults[0].node == "X2" and plan.rules[0].sender == "master"
    with pytest.raises(FaultSpecError, match="no node 'X9'"):
        resolve_names(parse_faults(["freeze:node=X9"]), ["X1"], {1: "X1"})


def _line(specs: list[str]) -> tuple[SimClock, list[BusEvent], list[can.Message], can.BusABC]:
    clock = SimClock()
    net = SimCanNetwork(clock)
    events: list[BusEvent] = []
    net.add_monitor(events.append)
    master, drive = net.attach("master"), net.attach("X1")
    net.attach("X2")  # a third node, so that frames are still acknowledged with X1 gone
    got: list[can.Message] = []
    drive.add_receiver(got.append)
    for k in range(10):
        clock.call_at(0.1 + k * 1e-3, lambda: master.send(frame(0x080)))
    install_on_link(parse_faults(specs), net, seed=1)
    return clock, events, got, master


def test_installed_drop_is_an_error_frame_then_the_retransmission_iso11898_1() -> None:
    clock, events, got, _ = _line(["drop:id=0x080,at=0.103s"])
    clock.advance(0.2)
    errors = [e for e in events if e.kind is BusEventKind.ERROR_FRAME]
    assert len(errors) == 1 and 0.103 <= errors[0].t_s < 0.104
    assert len(got) == 10  # retransmitted: nothing lost


def test_installed_kill_silences_the_node_from_the_scheduled_time() -> None:
    clock, events, got, _ = _line(["kill:node=X1,at=0.1045s"])
    clock.advance(0.2)
    assert len(got) == 5  # SYNCs at 100..104 ms, then X1 is gone
    assert any(e.kind is BusEventKind.FAULT and "killed" in e.text for e in events)
