"""Fault injection for the simulated CAN bus, deterministic under a seed.

A :class:`FaultInjector` holds :class:`FaultRule` s. A rule selects frames by
ID (a set of IDs, or mask/match as in a CAN acceptance filter), optionally by
sender, inside a time window, and fires either with a probability (drawn from
the injector's own seeded ``random.Random``, so the same seed on the same
scenario gives the same faults) or once at/after each scheduled time.

What each action does on the bus -- the realistic effect, never a frame that
vanishes without trace:

* ``DROP``: the frame is destroyed on the wire (a disturbance all receivers
  see as a stuff error mid-frame): error frame, counters move, the
  transmitter retransmits.
* ``CORRUPT``: the frame arrives with a bad CRC (all receivers, or the one
  named in ``detected_by``, which then counts as first to detect): error
  frame after the ACK delimiter, retransmission.
* ``SILENT_DROP``: the frame is fine on the wire (ACKed, counted) but the
  software of the named receivers (all, if none named) never sees it -- a
  receiver whose RX FIFO overflowed. Reported as a fault event.
* ``DELAY``: the frame reaches its controller's TX queue ``delay_s`` (+
  jitter) late -- a slow node, or SYNC jitter when applied to COB-ID 0x80.
* ``DUPLICATE``: a dominant bit in the last EOF bit: receivers have already
  accepted the frame, the transmitter sees an error and retransmits, so
  receivers get it twice (the way CAN really duplicates frames).
* ``ERROR``: any :class:`~fieldbus.can.confinement.ErrorKind` at a chosen bit.

Node faults (kill, freeze) are scheduled on the clock with :meth:`FaultInjector.kill_at`
and :meth:`FaultInjector.freeze_at`. Every fault is reported to the network's
monitors: as an error frame, or as a ``BusEventKind.FAULT`` event with text.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import StrEnum

import can

from fieldbus.can.confinement import ErrorKind
from fieldbus.can.link import SimCanNetwork, SimCanPort, TxFault

SYNC_COB_ID = 0x080


class FaultAction(StrEnum):
    DROP = "drop"
    CORRUPT = "corrupt"
    SILENT_DROP = "silent-drop"
    DELAY = "delay"
    DUPLICATE = "duplicate"
    ERROR = "error"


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
    _next_at: int = 0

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

    def _selects(self, msg: can.Message, sender: str, now_s: float) -> bool:
        if self.max_count is not None and self.count >= self.max_count:
            return False
        if not self.start_s <= now_s < self.stop_s:
            return False
        if self.sender is not None and sender != self.sender:
            return False
        return self.filter.matches(msg.arbitration_id, msg.is_extended_id)

    def _fires(self, rng: random.Random, now_s: float) -> bool:
        if self.at_s:
            if self._next_at < len(self.at_s) and now_s >= self.at_s[self._next_at]:
                while self._next_at < len(self.at_s) and now_s >= self.at_s[self._next_at]:
                    self._next_at += 1  # several times already passed fire once
                return True
            return False
        return self.probability >= 1.0 or rng.random() < self.probability


class FaultInjector:
    """The network's fault hook: ``SimCanNetwork(clock, faults=FaultInjector(seed=1))``."""

    def __init__(self, seed: int = 0, rules: Iterable[FaultRule] = ()) -> None:
        self.seed = seed
        self.rng = random.Random(seed)
        self.rules: list[FaultRule] = list(rules)

    def install(self, network: SimCanNetwork) -> FaultInjector:
        network.faults = self
        return self

    def add(self, rule: FaultRule) -> FaultRule:
        self.rules.append(rule)
        return rule

    # --- convenience constructors ------------------------------------------------------------
    def drop(self, filter: IdFilter | None = None, **kw: object) -> FaultRule:
        return self.add(FaultRule(FaultAction.DROP, filter or IdFilter(), **kw))  # type: ignore[arg-type]

    def corrupt(self, filter: IdFilter | None = None, **kw: object) -> FaultRule:
        return self.add(FaultRule(FaultAction.CORRUPT, filter or IdFilter(), **kw))  # type: ignore[arg-type]

    def silent_drop(self, filter: IdFilter | None = None, **kw: object) -> FaultRule:
        return self.add(FaultRule(FaultAction.SILENT_DROP, filter or IdFilter(), **kw))  # type: ignore[arg-type]

    def delay(self, filter: IdFilter | None = None, **kw: object) -> FaultRule:
        return self.add(FaultRule(FaultAction.DELAY, filter or IdFilter(), **kw))  # type: ignore[arg-type]

    def duplicate(self, filter: IdFilter | None = None, **kw: object) -> FaultRule:
        return self.add(FaultRule(FaultAction.DUPLICATE, filter or IdFilter(), **kw))  # type: ignore[arg-type]

    def inject_error(self, error: ErrorKind, filter: IdFilter | None = None, **kw: object) -> FaultRule:
        return self.add(FaultRule(FaultAction.ERROR, filter or IdFilter(), error=error, **kw))  # type: ignore[arg-type]

    def sync_jitter(
        self, jitter_s: float, *, cob_id: int = SYNC_COB_ID, distribution: str = "uniform", delay_s: float = 0.0
    ) -> FaultRule:
        """Delay every SYNC (COB-ID 0x80) by ``delay_s`` + a random jitter."""
        return self.add(
            FaultRule(
                FaultAction.DELAY, IdFilter.of(cob_id), delay_s=delay_s, jitter_s=jitter_s,
                jitter=distribution, name="SYNC jitter",
            )
        )

    def kill_at(self, port: SimCanPort, at_s: float, *, revive_at_s: float | None = None) -> None:
        clock = port.network.clock
        clock.call_at(at_s, port.kill, "fault injection: node killed")
        if revive_at_s is not None:
            clock.call_at(revive_at_s, port.revive)

    def freeze_at(self, port: SimCanPort, at_s: float, *, thaw_at_s: float | None = None) -> None:
        clock = port.network.clock
        clock.call_at(at_s, port.freeze, "fault injection: node frozen")
        if thaw_at_s is not None:
            clock.call_at(thaw_at_s, port.thaw)

    # --- FaultHook ---------------------------------------------------------------------------
    def on_send(self, msg: can.Message, sender: str, now_s: float) -> tuple[float, str]:
        for rule in self.rules:
            if rule.action is not FaultAction.DELAY or not rule._selects(msg, sender, now_s):
                continue
            if not rule._fires(self.rng, now_s):
                continue
            rule.count += 1
            delay = rule.delay_s
            if rule.jitter_s > 0.0:
                if rule.jitter == "uniform":
                    delay += self.rng.uniform(0.0, rule.jitter_s)
                else:
                    delay += self.rng.gauss(0.0, rule.jitter_s)
            delay = max(0.0, delay)
            return delay, f"fault {rule.label}: 0x{msg.arbitration_id:X} delayed {delay * 1e6:.1f} us"
        return 0.0, ""

    def on_transmit(self, msg: can.Message, sender: str, now_s: float) -> TxFault | None:
        for rule in self.rules:
            if rule.action is FaultAction.DELAY or not rule._selects(msg, sender, now_s):
                continue
            if not rule._fires(self.rng, now_s):
                continue
            rule.count += 1
            text = f"fault {rule.label}: 0x{msg.arbitration_id:X} from {sender}"
            action = rule.action
            if action is FaultAction.DROP:
                return TxFault(ErrorKind.STUFF, text=text + " destroyed on the wire (stuff error)")
            if action is FaultAction.CORRUPT:
                return TxFault(ErrorKind.CRC, detected_by=rule.detected_by, text=text + " corrupted (CRC error)")
            if action is FaultAction.DUPLICATE:
                return TxFault(ErrorKind.EOF_LAST_BIT, text=text + " duplicated (error in last EOF bit)")
            if action is FaultAction.SILENT_DROP:
                if rule.receivers is None:
                    return TxFault(silent_all=True, text=text + " missed by every receiver")
                who = ", ".join(sorted(rule.receivers))
                return TxFault(silent_receivers=rule.receivers, text=text + f" missed by {who}")
            assert rule.error is not None
            return TxFault(
                rule.error, bit_position=rule.bit_position, detected_by=rule.detected_by,
                text=text + f" {rule.error.value} error",
            )
        return None
