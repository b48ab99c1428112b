"""Fault injection on the daemon's in-process bus (:class:`fieldbus.local_bus.LocalBus`).

The same rules as on the simulated CAN link (:mod:`fieldbus.faults.injector`, parsed from
``--fault`` specs by :mod:`fieldbus.faults.spec`), with the effect each has on a
real CAN bus, as far as a bus without bit timing can show it:

* ``drop``, ``corrupt``, ``error``: the frame is destroyed on the wire; every node
  sees an error frame and the transmitter's automatic retransmission (ISO 11898-1)
  delivers it right after. The trace shows the error frame, then the frame. There
  are no error counters here, so a rule that hits every frame of a node does not
  take it to error-passive or bus-off: that needs the simulated link layer
  (``servonet demo --fault ...``).
* ``silent-drop``: the named receivers (default all) never see the frame, a receiver
  whose RX FIFO overflowed. Reported as a fault.
* ``delay`` and ``sync-jitter``: the frame enters the bus that much later (a timer on
  the bus's clock, so the order of later frames is kept per sender).
* ``duplicate``: the receivers get it twice, the way CAN duplicates a frame (an error
  in the last EOF bit: receivers have accepted it, the transmitter sends it again).
* ``kill``: the node's controller is off: it sends and receives nothing, what it
  tried to send is lost; ``for=`` powers it back on. ``freeze``: the node stops
  transmitting but keeps its queue (what it tried to send goes out at the thaw), as
  ``SimCanPort.freeze`` does.

Every fault is reported through ``report(text, t_s, error_frame)``: the daemon logs
it and marks it in its traces (an error frame), so nothing injected is invisible.
Install it after every port of the bus has its receivers.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from fieldbus.clock import Clock
from fieldbus.faults.injector import FaultAction, FaultRule
from fieldbus.faults.spec import FaultPlan, NodeFault
from fieldbus.local_bus import LocalBus, LocalPort

#: ``report(text, t_s, error_frame)``: an injected fault happened.
FaultReport = Callable[[str, float, bool], None]


@dataclass
class _Silenced:
    """A frame sent under a silent drop: who misses it (None: every receiver), and whether its
    delivery has begun (it may wait in the bus's queue behind other frames first)."""

    frame: can.Message
    receivers: frozenset[str] | None
    delivered: bool = False


@dataclass
class _PortState:
    port: LocalPort
    send: Callable[[can.Message], None]  # the port's own send
    killed: bool = False
    frozen: bool = False
    held: list[can.Message] = field(default_factory=list)


class LocalBusFaults:
    def __init__(self, bus: LocalBus, clock: Clock, plan: FaultPlan, *, seed: int = 0,
                 report: FaultReport | None = None) -> None:
        self.bus = bus
        self.clock = clock
        #: the plan's times count from the moment it is installed
        self.plan = plan
        self.rng = random.Random(seed)
        self.report = report or (lambda _text, _t, _err: None)
        self.rules: list[FaultRule] = []
        self.injected = 0
        self._ports: dict[str, _PortState] = {}
        #: frames sent under a silent drop, by id()
        self._silenced: dict[int, _Silenced] = {}

    # --- wiring ---------------------------------------------------------------------------------
    def install(self) -> LocalBusFaults:
        self.plan = self.plan.shifted(self.clock.now())
        self.rules = list(self.plan.rules)
        self.bus.add_monitor(self._watch_delivery)
        for port in self.bus.ports:
            state = _PortState(port, port.send)
            self._ports[port.name] = state
            port.send = lambda msg, state=state: self._on_send(state, msg)  # type: ignore[method-assign]
            port.receivers = [(self._receiver(state, cb), accepts) for cb, accepts in port.receivers]
        for nf in self.plan.node_faults:
            self._schedule(nf)
        return self

    def _schedule(self, nf: NodeFault) -> None:
        if nf.node not in self._ports:
            raise ValueError(f"fault {nf.label}: no port {nf.node!r} on the bus")
        state = self._ports[nf.node]
        start = nf.at_s
        if nf.kind == "kill":
            self.clock.call_at(start, self._kill, state, nf)
            if nf.for_s is not None:
                self.clock.call_at(start + nf.for_s, self._revive, state, nf)
        else:
            self.clock.call_at(start, self._freeze, state, nf)
            if nf.for_s is not None:
                self.clock.call_at(start + nf.for_s, self._thaw, state, nf)

    def _fault(self, text: str, *, error_frame: bool = False) -> None:
        self.injected += 1
        self.report(text, self.clock.now(), error_frame)

    # --- node faults ------------------------------------------------------------------------------
    def _kill(self, state: _PortState, nf: NodeFault) -> None:
        state.killed = True
        state.held.clear()
        self._fault(f"fault {nf.label}: node {state.port.name} killed")

    def _revive(self, state: _PortState, nf: NodeFault) -> None:
        state.killed = False
        self._fault(f"fault {nf.label}: node {state.port.name} powered on again")

    def _freeze(self, state: _PortState, nf: NodeFault) -> None:
        state.frozen = True
        self._fault(f"fault {nf.label}: node {state.port.name} frozen")

    def _thaw(self, state: _PortState, nf: NodeFault) -> None:
        state.frozen = False
        held, state.held = state.held, []
        self._fault(f"fault {nf.label}: node {state.port.name} thawed, {len(held)} frame(s) sent")
        for msg in held:
            state.send(msg)

    # --- frames -----------------------------------------------------------------------------------
    def _watch_delivery(self, msg: can.Message, _t_s: float) -> None:
        # Deliveries are sequential: once another frame is being delivered, a silenced frame's
        # delivery is over (it may have waited in the bus's queue behind others first).
        for key, entry in list(self._silenced.items()):
            if entry.frame is msg:
                entry.delivered = True
            elif entry.delivered:
                del self._silenced[key]

    def _receiver(self, state: _PortState, callback: Callable[[can.Message], None]) -> Callable[[can.Message], None]:
        name = state.port.name

        def receive(msg: can.Message) -> None:
            if state.killed:
                return
            entry = self._silenced.get(id(msg))
            if entry is not None and entry.frame is msg and (entry.receivers is None or name in entry.receivers):
                return
            callback(msg)

        return receive

    def _on_send(self, state: _PortState, msg: can.Message) -> None:
        if state.killed:
            return  # its controller is off: the frame never reaches the wire
        if state.frozen:
            state.held.append(msg)
            return
        now = self.clock.now()
        sender = state.port.name
        for rule in self.rules:
            if not rule._selects(msg, sender, now) or not rule._fires(self.rng, now):
                continue
            rule.count += 1
            self._apply(rule, state, msg)
            return
        state.send(msg)

    def _apply(self, rule: FaultRule, state: _PortState, msg: can.Message) -> None:
        what = f"fault {rule.label}: 0x{msg.arbitration_id:X} from {state.port.name}"
        action = rule.action
        if action is FaultAction.DELAY:
            delay = rule.delay_s
            if rule.jitter_s > 0.0:
                delay += (self.rng.uniform(0.0, rule.jitter_s) if rule.jitter == "uniform"
                          else self.rng.gauss(0.0, rule.jitter_s))
            delay = max(0.0, delay)
            self._fault(f"{what} delayed {delay * 1e6:.0f} us")
            self.clock.call_later(delay, self._send_late, state, msg)
        elif action is FaultAction.SILENT_DROP:
            who = "every receiver" if rule.receivers is None else ", ".join(sorted(rule.receivers))
            self._fault(f"{what} missed by {who}")
            self._silenced[id(msg)] = _Silenced(msg, rule.receivers)
            state.send(msg)
        elif action is FaultAction.DUPLICATE:
            self._fault(f"{what} duplicated (error in the last EOF bit)", error_frame=True)
            state.send(msg)
            state.send(msg)
        else:  # DROP, CORRUPT, ERROR: destroyed on the wire, then retransmitted
            kind = {FaultAction.DROP: "destroyed (stuff error)", FaultAction.CORRUPT: "corrupted (CRC error)"}.get(
                action, f"{rule.error.value if rule.error else 'bus'} error")
            self._fault(f"{what} {kind}, retransmitted", error_frame=True)
            state.send(msg)

    def _send_late(self, state: _PortState, msg: can.Message) -> None:
        if not state.killed:
            state.send(msg)
