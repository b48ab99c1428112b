"""The fault rules whichever bus they act on: what a rule selects, when it fires (seeded, so a run
repeats), the one delay/jitter draw, and one set of actions that reads the same on both buses."""

from __future__ import annotations

import random
import statistics

import pytest

from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock
from fieldbus.faults.link import install_on_link
from fieldbus.faults.local import install_on_local_bus
from fieldbus.faults.rules import FaultAction, FaultRule, FaultRules, IdFilter
from fieldbus.faults.spec import parse_faults
from fieldbus.local_bus import LocalBus

TPDO1_X1 = frame(0x181, bytes(8))  # CiA 301 7.3.5: TPDO1 of node 1


def test_a_rule_selects_by_window_sender_id_and_count() -> None:
    rule = FaultRule(FaultAction.DROP, IdFilter(mask=0x780, match=0x180), sender="X1",
                     start_s=1.0, stop_s=2.0, max_count=2)
    assert rule.selects(TPDO1_X1, "X1", 1.0) and rule.selects(frame(0x185), "X1", 1.999)
    assert not rule.selects(TPDO1_X1, "X1", 0.999) and not rule.selects(TPDO1_X1, "X1", 2.0)  # [from, until)
    assert not rule.selects(TPDO1_X1, "X2", 1.5)
    assert not rule.selects(frame(0x281), "X1", 1.5)  # TPDO2: outside 0x180/0x780
    rule.count = 2
    assert not rule.selects(TPDO1_X1, "X1", 1.5)  # used up


def test_scheduled_times_fire_once_each_and_times_already_passed_fire_once() -> None:
    rule = FaultRule(FaultAction.DROP, at_s=(0.3, 0.1, 0.2, 0.9))  # kept sorted
    rng = random.Random(0)
    fired = [t for t in (0.05, 0.1, 0.15, 0.35, 0.4, 0.95, 1.0) if rule.fires(rng, t)]
    assert fired == [0.1, 0.35, 0.95]  # 0.2 and 0.3 had both passed by 0.35: one firing


def test_probability_is_drawn_from_the_seed() -> None:
    def hits(seed: int) -> list[bool]:
        rules = FaultRules(seed, [FaultRule(FaultAction.DROP, probability=0.3)])
        return [rules.fire(TPDO1_X1, "X1", 0.0) is not None for _ in range(10_000)]

    assert hits(4) == hits(4) and hits(4) != hits(5)
    # binomial(10 000, 0.3): sigma 46 frames
    assert 3000 - 230 < sum(hits(4)) < 3000 + 230


def test_the_first_rule_that_fires_wins_and_a_rule_that_does_not_select_draws_nothing() -> None:
    other = FaultRule(FaultAction.CORRUPT, IdFilter.of(0x201), probability=0.5)
    drop = FaultRule(FaultAction.DROP, IdFilter.of(0x181), probability=0.5)
    alone = FaultRules(9, [FaultRule(FaultAction.DROP, IdFilter.of(0x181), probability=0.5)])
    both = FaultRules(9, [other, drop])
    seq_alone = [alone.fire(TPDO1_X1, "X1", 0.0) is not None for _ in range(200)]
    seq_both = [both.fire(TPDO1_X1, "X1", 0.0) is drop for _ in range(200)]
    assert seq_alone == seq_both and other.count == 0 and drop.count == sum(seq_both)
    # several rules select: the first in order that fires takes the frame
    first = FaultRule(FaultAction.SILENT_DROP, IdFilter.of(0x181))
    rules = FaultRules(0, [first, FaultRule(FaultAction.DROP)])
    assert rules.fire(TPDO1_X1, "X1", 0.0) is first
    assert rules.fire(TPDO1_X1, "X1", 0.0, actions={FaultAction.DROP}) is rules.rules[1]


def test_delay_draws_uniform_or_normal_jitter_and_never_goes_below_zero() -> None:
    rules = FaultRules(2)
    uniform = FaultRule(FaultAction.DELAY, delay_s=1e-3, jitter_s=200e-6)
    u = [rules.delay_of(uniform) for _ in range(2000)]
    assert 1e-3 <= min(u) and max(u) <= 1.2e-3 and statistics.mean(u) == pytest.approx(1.1e-3, abs=5e-6)
    normal = FaultRule(FaultAction.DELAY, jitter_s=100e-6, jitter="normal")
    n = [rules.delay_of(normal) for _ in range(2000)]
    assert min(n) == 0.0 and 0.4 < sum(x == 0.0 for x in n) / len(n) < 0.6  # N(0, sigma) clipped at 0
    assert max(n) > 200e-6


def _link_texts(spec: str) -> list[str]:
    clock = SimClock()
    net = SimCanNetwork(clock)
    events: list[BusEvent] = []
    net.add_monitor(events.append)
    x1 = net.attach("X1")
    net.attach("master")
    net.attach("X2")
    install_on_link(parse_faults([spec]), net)
    x1.send(TPDO1_X1)
    clock.run_until_idle(limit_s=1.0)
    return [e.text for e in events if e.kind in (BusEventKind.FAULT, BusEventKind.ERROR_FRAME)]


def _local_texts(spec: str) -> list[str]:
    clock = SimClock()
    bus = LocalBus(clock)
    x1 = bus.attach("X1")
    bus.attach("master")
    bus.attach("X2")
    reports: list[str] = []
    install_on_local_bus(parse_faults([spec]), bus, clock, report=lambda text, _t, _err: reports.append(text))
    x1.send(TPDO1_X1)
    clock.run_until_idle()
    return reports


#: One spec per action of the language: a new action fails here until both buses show it.
SPEC_OF_ACTION = {
    FaultAction.DROP: "drop:id=0x181,count=1",
    FaultAction.CORRUPT: "corrupt:id=0x181,count=1",
    FaultAction.ERROR: "error:kind=bit,id=0x181,count=1",
    FaultAction.DUPLICATE: "duplicate:id=0x181,count=1",
    FaultAction.SILENT_DROP: "silent-drop:id=0x181,to=master,count=1",
    FaultAction.DELAY: "delay:id=0x181,delay=300us,jitter=50us,count=1",
}


@pytest.mark.parametrize("action", list(FaultAction))
def test_each_action_is_reported_in_the_same_words_on_either_bus(action: FaultAction) -> None:
    spec = SPEC_OF_ACTION[action]
    (link,) = _link_texts(spec)
    (local,) = _local_texts(spec)
    assert local.startswith(link), (link, local)  # the in-process bus adds ", retransmitted"
    assert link.startswith(f"fault {action.value}: 0x181 from X1 ")
