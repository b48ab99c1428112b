"""The fault rules on the daemon's in-process bus (:class:`fieldbus.local_bus.LocalBus`).

The same rules and actions as on the simulated CAN link (:mod:`fieldbus.faults.rules`, parsed
from ``--fault`` specs by :mod:`fieldbus.faults.spec`), with the effect each has on a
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
  the machine's clock, so the order of later frames is kept per sender).
* ``duplicate``: the receivers get it twice, the way CAN duplicates a frame (an error
  in the last EOF bit: receivers have accepted it, the transmitter sends it again).
* ``kill``: the node's controller is off: it sends and receives nothing, what it
  tried to send is lost; ``for=`` powers it back on. ``freeze``: the node stops
  transmitting but keeps its queue (what it tried to send goes out at the thaw), as
  ``SimCanPort.freeze`` does.

The fault times are on the clock given to :func:`install_on_local_bus`, the machine's
(in the daemon its :class:`~fieldbus.clock.FrameTimeClock`, which stands still over host
stalls, while the bus and its traces keep wall time): a rule's window and times and a node
fault's time count from the moment of the install in the machine's time, as the machine's own
timeouts (heartbeat, SYNC) do.

Every fault is reported through ``report(text, t_s, error_frame)``, ``t_s`` on the bus's clock:
the daemon logs it and marks it in its traces (an error frame), so nothing injected is
invisible. Install it after every port of the bus has its receivers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import can

from fieldbus.clock import Clock
from fieldbus.faults.rules import (
    FaultAction,
    FaultPlan,
    FaultRule,
    FaultRules,
    NodeFault,
)
from fieldbus.local_bus import LocalBus, LocalPort

#: ``report(text, t_s, error_frame)``: an injected fault happened (``t_s`` on the bus's clock).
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


class LocalBusFaults(FaultRules):
    """The rules on a :class:`LocalBus`, on ``clock``'s time (see the module doc); made by
    :func:`install_on_local_bus`."""

    def __init__(self, bus: LocalBus, clock: Clock, rules: Iterable[FaultRule] = (), *, seed: int = 0,
                 report: FaultReport | None = None, origin_s: float = 0.0) -> None:
        super().__init__(seed, rules)
        self.bus = bus
        #: the machine's clock, on which the rules' times are
        self.clock = clock
        #: the time on ``clock`` the ``--fault`` times count from (the install)
        self.origin_s = origin_s
        self.report = report or (lambda _text, _t, _err: None)
        self.injected = 0
        self._ports: dict[str, _PortState] = {}
        #: frames sent under a silent drop, by id()
        self._silenced: dict[int, _Silenced] = {}

    # --- wiring ---------------------------------------------------------------------------------
    def attach(self) -> LocalBusFaults:
        """Between every port of the bus and the bus: its sends and its receivers."""
        self.bus.add_monitor(self._watch_delivery)
        for port in self.bus.ports:
            state = _PortState(port, port.send)
            self._ports[port.name] = state
            # this port's send, replaced on the instance: the faults sit between it and the bus
            setattr(port, "send", self._sender(state))  # noqa: B010
            port.receivers = [(self._receiver(state, cb), accepts) for cb, accepts in port.receivers]
        return self

    def schedule(self, nf: NodeFault) -> None:
        """A node fault at its time (absolute, on the machine's clock)."""
        if nf.node not in self._ports:
            raise ValueError(f"fault {nf.label}: no port {nf.node!r} on the bus")
        state = self._ports[nf.node]
        start, end = (self._kill, self._revive) if nf.kind == "kill" else (self._freeze, self._thaw)
        self.clock.call_at(nf.at_s, start, state, nf)
        if nf.end_s is not None:
            self.clock.call_at(nf.end_s, end, state, nf)

    def _fault(self, text: str, *, error_frame: bool = False) -> None:
        self.injected += 1
        self.report(text, self.bus.clock.now(), error_frame)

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

    def _sender(self, state: _PortState) -> Callable[[can.Message], None]:
        def send(msg: can.Message) -> None:
            self._on_send(state, msg)

        return send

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
        sender = state.port.name
        rule = self.fire(msg, sender, self.clock.now())
        if rule is None:
            state.send(msg)
            return
        action = rule.action
        if action is FaultAction.DELAY:
            delay_s = self.delay_of(rule)
            self._fault(rule.describe(msg, sender, delay_s=delay_s))
            self.clock.call_later(delay_s, self._send_late, state, msg)
        elif action is FaultAction.SILENT_DROP:
            self._fault(rule.describe(msg, sender))
            self._silenced[id(msg)] = _Silenced(msg, rule.receivers)
            state.send(msg)
        elif action is FaultAction.DUPLICATE:
            # the receivers have the frame when the error comes: the retransmission is a second copy
            self._fault(rule.describe(msg, sender), error_frame=True)
            state.send(msg)
            state.send(msg)
        else:  # DROP, CORRUPT, ERROR: destroyed on the wire, then retransmitted
            self._fault(rule.describe(msg, sender) + ", retransmitted", error_frame=True)
            state.send(msg)

    def _send_late(self, state: _PortState, msg: can.Message) -> None:
        if not state.killed:
            state.send(msg)


def install_on_local_bus(plan: FaultPlan, bus: LocalBus, clock: Clock, *, seed: int = 0,
                         report: FaultReport | None = None) -> LocalBusFaults:
    """The plan on the in-process bus, its times counting from now on ``clock``, the machine's
    clock (in the daemon, its :class:`~fieldbus.clock.FrameTimeClock`: see the module doc).
    Install it after every port of the bus has its receivers."""
    origin_s = clock.now()
    plan = plan.shifted(origin_s)
    faults = LocalBusFaults(bus, clock, plan.rules, seed=seed, report=report, origin_s=origin_s).attach()
    for nf in plan.node_faults:
        faults.schedule(nf)
    return faults
