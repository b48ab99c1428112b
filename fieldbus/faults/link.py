"""The fault rules on the bit-exact simulated CAN link layer (:class:`fieldbus.can.link.SimCanNetwork`).

A :class:`FaultInjector` is the network's fault hook (``SimCanNetwork(clock,
faults=FaultInjector(seed=1))``, or :meth:`FaultInjector.install`): it holds the rules
(:class:`fieldbus.faults.rules.FaultRules`) and hands the link layer what an action does
to a transmission attempt. A ``DELAY`` acts as the frame is sent (it reaches its
controller's TX queue late); every other action acts on the attempt on the wire, where
the link layer plays it out bit-exactly: an error frame at the error's bit, the counters
of CAN fault confinement (TEC/REC, error-passive, bus-off), the retransmission. Node
faults (kill, freeze) are scheduled on the network's clock with :meth:`FaultInjector.kill_at`
and :meth:`FaultInjector.freeze_at`. Every fault is reported to the network's monitors:
as an error frame, or as a ``BusEventKind.FAULT`` event with text.

:func:`install_on_link` puts a parsed ``--fault`` plan on a network (``servonet demo --fault``).
"""

from __future__ import annotations

from typing import Any

import can

from fieldbus.can.confinement import ErrorKind
from fieldbus.can.link import SimCanNetwork, SimCanPort, TxFault
from fieldbus.cia301.cobid import COB_ID_SYNC
from fieldbus.faults.rules import (
    SEND_ACTIONS,
    WIRE_ACTIONS,
    FaultAction,
    FaultPlan,
    FaultRule,
    FaultRules,
    IdFilter,
)
from fieldbus.faults.spec import FaultSpecError


class FaultInjector(FaultRules):
    """The network's fault hook: ``SimCanNetwork(clock, faults=FaultInjector(seed=1))``."""

    def install(self, network: SimCanNetwork) -> FaultInjector:
        network.faults = self
        return self

    # --- convenience constructors (keywords: those of FaultRule) ----------------------------
    def drop(self, filter: IdFilter | None = None, **kw: Any) -> FaultRule:
        return self.add(FaultRule(FaultAction.DROP, filter or IdFilter(), **kw))

    def corrupt(self, filter: IdFilter | None = None, **kw: Any) -> FaultRule:
        return self.add(FaultRule(FaultAction.CORRUPT, filter or IdFilter(), **kw))

    def silent_drop(self, filter: IdFilter | None = None, **kw: Any) -> FaultRule:
        return self.add(FaultRule(FaultAction.SILENT_DROP, filter or IdFilter(), **kw))

    def delay(self, filter: IdFilter | None = None, **kw: Any) -> FaultRule:
        return self.add(FaultRule(FaultAction.DELAY, filter or IdFilter(), **kw))

    def duplicate(self, filter: IdFilter | None = None, **kw: Any) -> FaultRule:
        return self.add(FaultRule(FaultAction.DUPLICATE, filter or IdFilter(), **kw))

    def inject_error(self, error: ErrorKind, filter: IdFilter | None = None, **kw: Any) -> FaultRule:
        return self.add(FaultRule(FaultAction.ERROR, filter or IdFilter(), error=error, **kw))

    def sync_jitter(
        self, jitter_s: float, *, cob_id: int = COB_ID_SYNC, distribution: str = "uniform", delay_s: float = 0.0
    ) -> FaultRule:
        """Delay every SYNC (COB-ID 0x80, CiA 301 7.2.5) by ``delay_s`` + a random jitter."""
        return self.add(
            FaultRule(
                FaultAction.DELAY, IdFilter.of(cob_id), delay_s=delay_s, jitter_s=jitter_s,
                jitter=distribution, name="SYNC jitter",
            )
        )

    # --- node faults -------------------------------------------------------------------------
    def kill_at(self, port: SimCanPort, at_s: float, *, revive_at_s: float | None = None) -> None:
        """The node's controller off at ``at_s`` (network clock): silent and deaf; on again at
        ``revive_at_s``."""
        clock = port.network.clock
        clock.call_at(at_s, port.kill, "fault injection: node killed")
        if revive_at_s is not None:
            clock.call_at(revive_at_s, port.revive)

    def freeze_at(self, port: SimCanPort, at_s: float, *, thaw_at_s: float | None = None) -> None:
        """The node stops transmitting at ``at_s`` and keeps its queue until ``thaw_at_s``."""
        clock = port.network.clock
        clock.call_at(at_s, port.freeze, "fault injection: node frozen")
        if thaw_at_s is not None:
            clock.call_at(thaw_at_s, port.thaw)

    # --- FaultHook ---------------------------------------------------------------------------
    def on_send(self, msg: can.Message, sender: str, now_s: float) -> tuple[float, str]:
        rule = self.fire(msg, sender, now_s, SEND_ACTIONS)
        if rule is None:
            return 0.0, ""
        delay_s = self.delay_of(rule)
        return delay_s, rule.describe(msg, sender, delay_s=delay_s)

    def on_transmit(self, msg: can.Message, sender: str, now_s: float) -> TxFault | None:
        rule = self.fire(msg, sender, now_s, WIRE_ACTIONS)
        if rule is None:
            return None
        text = rule.describe(msg, sender)
        action = rule.action
        if action is FaultAction.SILENT_DROP:
            if rule.receivers is None:
                return TxFault(silent_all=True, text=text)
            return TxFault(silent_receivers=rule.receivers, text=text)
        # the bit is an ERROR rule's; the first receiver to detect, a corruption's or an error's
        error = action is FaultAction.ERROR
        return TxFault(rule.wire_error, bit_position=rule.bit_position if error else None,
                       detected_by=rule.detected_by if error or action is FaultAction.CORRUPT else None,
                       text=text)


def install_on_link(plan: FaultPlan, network: SimCanNetwork, *, seed: int = 0) -> FaultInjector:
    """The plan on the simulated CAN link layer, its times counting from now on the network's
    clock: its rules in a seeded :class:`FaultInjector`, its node faults on the network's ports."""
    ports = {p.name: p for p in network.ports}
    plan = plan.shifted(network.clock.now())
    injector = FaultInjector(seed, plan.rules).install(network)
    for nf in plan.node_faults:
        port = ports.get(nf.node)
        if port is None:
            raise FaultSpecError(f"--fault {nf.label}: node: no port {nf.node!r} on this bus")
        if nf.kind == "kill":
            injector.kill_at(port, nf.at_s, revive_at_s=nf.end_s)
        else:
            injector.freeze_at(port, nf.at_s, thaw_at_s=nf.end_s)
    return injector
