"""The fault rules themselves, whichever bus they act on: what a rule selects, when it fires,
what each action does to a frame, and when a node fault happens.

A :class:`FaultRule` selects frames by ID (a set of IDs, or mask/match as in a CAN
acceptance filter), optionally by sender, inside a time window, and fires either with a
probability (drawn from its rule set's own seeded ``random.Random``, so the same seed on the
same scenario gives the same faults) or once at/after each scheduled time. A
:class:`NodeFault` kills or freezes a node at a time. A :class:`FaultPlan` holds both, as
parsed from ``--fault`` specs by :mod:`fieldbus.faults.spec`.

The actions, with the realistic effect each has -- never a frame that vanishes without
trace (ISO 11898-1: an error frame makes every receiver discard the frame and the
transmitter retransmit it):

* ``DROP``: the frame is destroyed on the wire (a disturbance all receivers see as a stuff
  error mid-frame): error frame, retransmission.
* ``CORRUPT``: the frame arrives with a bad CRC (all receivers, or the one named in
  ``detected_by``, which then counts as first to detect): error frame, retransmission.
* ``ERROR``: any :class:`~fieldbus.can.confinement.ErrorKind`, at a chosen bit.
* ``DUPLICATE``: a dominant bit in the last EOF bit: receivers have already accepted the
  frame, the transmitter sees an error and retransmits, so receivers get it twice (the way
  CAN really duplicates frames).
* ``SILENT_DROP``: the frame is fine on the wire but the software of the named receivers (all,
  if none named) never sees it -- a receiver whose RX FIFO overflowed.
* ``DELAY``: the frame reaches the bus ``delay_s`` (+ jitter) late -- a slow node, or SYNC
  jitter when applied to COB-ID 0x080.

A :class:`FaultRules` is one bus's rule set with its random draw: :meth:`FaultRules.fire`
finds the rule a frame meets, :meth:`FaultRules.delay_of` draws a delay. The two
installations use it: :mod:`fieldbus.faults.link` on the bit-exact CAN link layer,
:mod:`fieldbus.faults.local` on the daemon's in-process bus.

Times: every time in a plan (``at``, ``from``, ``until``) is on the clock of the machine the
faults act on, and counts from the moment the plan is installed (:meth:`FaultPlan.shifted`).
They are scheduled on that clock's plain ``call_at``: a timer on the daemon's machine clock
(:class:`fieldbus.clock.FrameTimeClock`) fires at its machine time, however the machine
slipped over host stalls after it was armed.
"""

from __future__ import annotations

import math
import random
from collections.abc import Container, Iterable
from dataclasses import dataclass, field, replace
from enum import StrEnum

import can

from fieldbus.can.confinement import ErrorKind


class FaultAction(StrEnum):
    DROP = "drop"
    CORRUPT = "corrupt"
    SILENT_DROP = "silent-drop"
    DELAY = "delay"
    DUPLICATE = "duplicate"
    ERROR = "error"


#: The error each action puts on the wire (ISO 11898-1 error kinds); ``ERROR`` takes its rule's.
WIRE_ERROR: dict[FaultAction, ErrorKind] = {
    FaultAction.DROP: ErrorKind.STUFF,
    FaultAction.CORRUPT: ErrorKind.CRC,
    FaultAction.DUPLICATE: ErrorKind.EOF_LAST_BIT,
}
#: The actions that act as a frame is sent (it reaches the bus late) ...
SEND_ACTIONS = frozenset({FaultAction.DELAY})
#: ... and those that act on its transmission on the wire.
WIRE_ACTIONS = frozenset(FaultAction) - SEND_ACTIONS


@dataclass(frozen=True, slots=True)
class IdFilter:
    """Which frames a rule applies to: ``ids`` if given, else ``(id & mask) == match``.

    The default (mask 0) matches every frame. ``extended`` restricts to base
    (False) or extended (True) frames.
    """

    ids: frozenset[int] | None = None
    mask: int = 0
    match: int = 0
    extended: bool | None = None

    @classmethod
    def of(cls, *ids: int) -> IdFilter:
        return cls(ids=frozenset(ids))

    def matches(self, can_id: int, extended: bool) -> bool:
        if self.extended is not None and extended != self.extended:
            return False
        if self.ids is not None:
            return can_id in self.ids
        return (can_id & self.mask) == (self.match & self.mask)


@dataclass(slots=True)
class FaultRule:
    action: FaultAction
    filter: IdFilter = field(default_factory=IdFilter)
    probability: float = 1.0
    sender: str | None = None
    at_s: tuple[float, ...] = ()  # if given: once per time, first matching frame at/after it
    start_s: float = 0.0
    stop_s: float = math.inf
    max_count: int | None = None
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter: str = "uniform"  # "uniform": + U(0, jitter_s); "normal": + N(0, jitter_s), total clipped at 0
    error: ErrorKind | None = None  # for ERROR
    bit_position: int | None = None  # stuffed bit index from SOF, for ERROR
    detected_by: str | None = None  # CORRUPT/ERROR: the one receiver that detects first
    receivers: frozenset[str] | None = None  # SILENT_DROP: who misses it (None = all)
    name: str = ""
    count: int = 0  # how often it fired
    _next_at: int = 0  # the first time of ``at_s`` not yet passed

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"fault rule {self.label}: probability {self.probability} is outside 0..1")
        if self.action is FaultAction.ERROR and self.error is None:
            raise ValueError(f"fault rule {self.label}: an ERROR rule needs error=ErrorKind.<kind>")
        if self.jitter not in ("uniform", "normal"):
            raise ValueError(f"fault rule {self.label}: jitter must be 'uniform' or 'normal', not {self.jitter!r}")
        self.at_s = tuple(sorted(self.at_s))

    @property
    def label(self) -> str:
        return self.name or self.action.value

    @property
    def wire_error(self) -> ErrorKind | None:
        """The error this rule's action puts on the wire; None for a delay or a silent drop."""
        return self.error if self.action is FaultAction.ERROR else WIRE_ERROR.get(self.action)

    def selects(self, msg: can.Message, sender: str, now_s: float) -> bool:
        """Whether the rule applies to ``msg`` from ``sender`` at ``now_s``: not used up, inside
        its window, the sender and ID it names."""
        if self.max_count is not None and self.count >= self.max_count:
            return False
        if not self.start_s <= now_s < self.stop_s:
            return False
        if self.sender is not None and sender != self.sender:
            return False
        return self.filter.matches(msg.arbitration_id, msg.is_extended_id)

    def fires(self, rng: random.Random, now_s: float) -> bool:
        """Whether a frame the rule selects at ``now_s`` is hit: the first at/after each of its
        times ``at_s``, or else with its probability (a draw of ``rng`` unless it is 1)."""
        if self.at_s:
            if self._next_at < len(self.at_s) and now_s >= self.at_s[self._next_at]:
                while self._next_at < len(self.at_s) and now_s >= self.at_s[self._next_at]:
                    self._next_at += 1  # several times already passed fire once
                return True
            return False
        return self.probability >= 1.0 or rng.random() < self.probability

    def describe(self, msg: can.Message, sender: str, *, delay_s: float = 0.0) -> str:
        """What one firing did to ``msg``, in the same words on either bus."""
        what = f"fault {self.label}: 0x{msg.arbitration_id:X} from {sender}"
        action = self.action
        if action is FaultAction.DELAY:
            return f"{what} delayed {delay_s * 1e6:.1f} us"
        if action is FaultAction.SILENT_DROP:
            who = "every receiver" if self.receivers is None else ", ".join(sorted(self.receivers))
            return f"{what} missed by {who}"
        if action is FaultAction.DROP:
            return f"{what} destroyed on the wire (stuff error)"
        if action is FaultAction.CORRUPT:
            return f"{what} corrupted (CRC error)"
        if action is FaultAction.DUPLICATE:
            return f"{what} duplicated (error in the last EOF bit)"
        assert self.error is not None
        return f"{what} {self.error.value} error"


@dataclass(frozen=True)
class NodeFault:
    """A node killed (silent, its transmissions lost) or frozen (deaf and mute) at ``at_s``."""

    kind: str  # "kill" | "freeze"
    node: str  # a port name, or a node ID as text
    at_s: float
    for_s: float | None = None  # revive/thaw after this long; None: never
    name: str = ""

    @property
    def label(self) -> str:
        return self.name or f"{self.kind} {self.node}"

    @property
    def end_s(self) -> float | None:
        """When the node is revived or thawed; None: never."""
        return None if self.for_s is None else self.at_s + self.for_s


@dataclass(frozen=True)
class FaultPlan:
    """Every ``--fault`` of one run, parsed: frame rules and node faults."""

    rules: tuple[FaultRule, ...] = ()
    node_faults: tuple[NodeFault, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.rules or self.node_faults)

    def shifted(self, t0_s: float) -> FaultPlan:
        """The plan with its times (``at``, ``from``, ``until``), which count from the moment it
        is installed, on the clock's own scale: ``t0_s`` is that moment."""
        rules = tuple(replace(r, at_s=tuple(t + t0_s for t in r.at_s), start_s=r.start_s + t0_s,
                              stop_s=r.stop_s + t0_s) for r in self.rules)
        nodes = tuple(replace(n, at_s=n.at_s + t0_s) for n in self.node_faults)
        return FaultPlan(rules, nodes)


class FaultRules:
    """One bus's fault rules and their random draw (seeded: the same seed on the same scenario
    gives the same faults)."""

    def __init__(self, seed: int = 0, rules: Iterable[FaultRule] = ()) -> None:
        self.seed = seed
        self.rng = random.Random(seed)
        self.rules: list[FaultRule] = list(rules)

    def add(self, rule: FaultRule) -> FaultRule:
        self.rules.append(rule)
        return rule

    def fire(self, msg: can.Message, sender: str, now_s: float,
             actions: Container[FaultAction] = frozenset(FaultAction)) -> FaultRule | None:
        """The first rule with one of ``actions`` that selects ``msg`` and fires (counted), or None.

        Rules are tried in order and each draws only when it selects the frame, so the draws,
        and with them the faults, depend on the seed and the scenario alone."""
        for rule in self.rules:
            if rule.action in actions and rule.selects(msg, sender, now_s) and rule.fires(self.rng, now_s):
                rule.count += 1
                return rule
        return None

    def delay_of(self, rule: FaultRule) -> float:
        """A ``DELAY`` rule's delay for one frame: its fixed part plus a draw of its jitter
        (``uniform``: U(0, jitter); ``normal``: N(0, jitter)), never below zero."""
        delay = rule.delay_s
        if rule.jitter_s > 0.0:
            if rule.jitter == "uniform":
                delay += self.rng.uniform(0.0, rule.jitter_s)
            else:
                delay += self.rng.gauss(0.0, rule.jitter_s)
        return max(0.0, delay)
