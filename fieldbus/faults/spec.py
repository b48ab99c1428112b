"""Fault injection from the command line: one ``--fault SPEC`` per rule or node fault.

A spec is ``ACTION`` or ``ACTION:KEY=VALUE,KEY=VALUE,...``. The frame actions are
those of :class:`fieldbus.faults.rules.FaultAction` (``drop``, ``corrupt``, ``silent-drop``,
``delay``, ``duplicate``, ``error``) plus ``sync-jitter`` (a ``delay`` of COB-ID
0x080 by a random jitter); the node actions are ``kill`` and ``freeze``. A spec becomes a
:class:`~fieldbus.faults.rules.FaultRule` or a :class:`~fieldbus.faults.rules.NodeFault`; the
specs of one run a :class:`~fieldbus.faults.rules.FaultPlan`, which goes on a bus with
:func:`fieldbus.faults.link.install_on_link` (the simulated CAN link layer) or
:func:`fieldbus.faults.local.install_on_local_bus` (the daemon's in-process bus).

Keys (times take a unit: ``s``, ``ms``, ``us``; a bare number is seconds):

=================  ==============================================================
``id``             ``0x181``, a list ``0x181+0x182``, or ``MATCH/MASK`` (``0x180/0x780``:
                   every TPDO1); default every frame
``p``              probability per matching frame, 0..1 (default 1)
``at``             scheduled instead: the first matching frame at/after each time,
                   ``at=1.5s;2.5s`` (every time counts from the moment the plan is
                   installed, on the machine's clock)
``from``/``until`` the window in which the rule is active
``count``          fire at most this often
``sender``         only frames sent by this node (a port name such as ``X1``, or a
                   node ID)
``delay``          ``delay``/``sync-jitter``: fixed delay added
``jitter``         ``delay``/``sync-jitter``: random part, ``dist=uniform`` (0..jitter)
                   or ``dist=normal`` (sigma)
``kind``           ``error``: ``bit``, ``stuff``, ``crc``, ``form``, ``ack``, ``eof-last-bit``
``bit``            ``error``: the stuffed bit position from SOF
``to``             ``silent-drop``: the receivers that miss it (``master+X2``; default all)
``detected-by``    ``corrupt``/``error``: the receiver that detects first
``node``           ``kill``/``freeze``: the node (port name or node ID)
``for``            ``kill``/``freeze``: revive/thaw after this long (default never)
``name``           a label for the trace and the log
=================  ==============================================================

Examples::

    --fault drop:id=0x181,p=0.01            # 1 % of node 1's TPDO1 destroyed on the wire
    --fault sync-jitter:jitter=200us,dist=normal
    --fault kill:node=X2,at=5s              # X2 goes silent at 5 s: heartbeat loss follows
    --fault freeze:node=3,at=2s,for=300ms
    --fault error:kind=ack,id=0x201,at=1s   # one frame without ACK

A spec that cannot be understood is refused with a :class:`FaultSpecError` that
names the spec and the key.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import replace
from typing import Any

from fieldbus.can.confinement import ErrorKind
from fieldbus.cia301.cobid import COB_ID_SYNC
from fieldbus.faults.rules import FaultAction, FaultPlan, FaultRule, IdFilter, NodeFault

FRAME_ACTIONS = {a.value: a for a in FaultAction}
NODE_ACTIONS = ("kill", "freeze")
ALL_ACTIONS = (*FRAME_ACTIONS, "sync-jitter", *NODE_ACTIONS)

_KEYS_FRAME = {"id", "p", "at", "from", "until", "count", "sender", "name"}
_KEYS_BY_ACTION: dict[str, set[str]] = {
    "drop": _KEYS_FRAME,
    "corrupt": _KEYS_FRAME | {"detected-by"},
    "silent-drop": _KEYS_FRAME | {"to"},
    "delay": _KEYS_FRAME | {"delay", "jitter", "dist"},
    "duplicate": _KEYS_FRAME,
    "error": _KEYS_FRAME | {"kind", "bit", "detected-by"},
    "sync-jitter": {"delay", "jitter", "dist", "from", "until", "name"},
    "kill": {"node", "at", "for", "name"},
    "freeze": {"node", "at", "for", "name"},
}
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}
_TIME = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(s|ms|us|µs|ns)?\s*$")


class FaultSpecError(ValueError):
    """A ``--fault`` spec that cannot be understood; the message names the spec and the key."""


def parse_time(text: str, *, spec: str, key: str) -> float:
    m = _TIME.match(text)
    if m is None:
        raise FaultSpecError(f"--fault {spec!r}: {key}: {text!r} is not a time (like 2s, 300ms, 50us)")
    return float(m.group(1)) * _UNITS[m.group(2) or "s"]


def _int(text: str, *, spec: str, key: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise FaultSpecError(f"--fault {spec!r}: {key}: {text!r} is not an integer (decimal or 0x..)") from None


def parse_id_filter(text: str, *, spec: str) -> IdFilter:
    if "/" in text:
        match, mask = text.split("/", 1)
        return IdFilter(mask=_int(mask, spec=spec, key="id"), match=_int(match, spec=spec, key="id"))
    ids = [_int(part, spec=spec, key="id") for part in text.split("+")]
    for can_id in ids:
        if not 0 <= can_id <= 0x1FFFFFFF:
            raise FaultSpecError(f"--fault {spec!r}: id: 0x{can_id:X} is not a CAN identifier")
    return IdFilter(ids=frozenset(ids))


def _fields(spec: str) -> tuple[str, dict[str, str]]:
    action, _, rest = spec.strip().partition(":")
    action = action.strip().lower()
    if action not in ALL_ACTIONS:
        raise FaultSpecError(f"--fault {spec!r}: unknown action {action!r} (one of {', '.join(ALL_ACTIONS)})")
    fields: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = part.partition("=")
        key = key.strip().lower()
        if not eq or not value.strip():
            raise FaultSpecError(f"--fault {spec!r}: {key or part!r} needs a value (KEY=VALUE)")
        if key not in _KEYS_BY_ACTION[action]:
            allowed = ", ".join(sorted(_KEYS_BY_ACTION[action]))
            raise FaultSpecError(f"--fault {spec!r}: unknown key {key!r} for {action} (keys: {allowed})")
        if key in fields:
            raise FaultSpecError(f"--fault {spec!r}: {key} given twice")
        fields[key] = value.strip()
    return action, fields


def parse_fault(spec: str) -> FaultRule | NodeFault:
    """One ``--fault`` spec as a :class:`FaultRule` or a :class:`NodeFault`."""
    action, f = _fields(spec)

    def t(key: str, default: float | None = None) -> float | None:
        return parse_time(f[key], spec=spec, key=key) if key in f else default

    name = f.get("name", "")
    if action in NODE_ACTIONS:
        if "node" not in f:
            raise FaultSpecError(f"--fault {spec!r}: node: missing (the node to {action}, e.g. node=X2)")
        at = t("at", 0.0)
        assert at is not None
        return NodeFault(action, f["node"], at, t("for"), name)
    kw: dict[str, Any] = {"name": name}
    if "from" in f:
        kw["start_s"] = t("from")
    if "until" in f:
        kw["stop_s"] = t("until")
    if action == "sync-jitter":
        filt = IdFilter.of(COB_ID_SYNC)
        kw["name"] = name or "SYNC jitter"
        fa = FaultAction.DELAY
        if "jitter" not in f and "delay" not in f:
            raise FaultSpecError(f"--fault {spec!r}: jitter: missing (e.g. jitter=100us)")
    else:
        fa = FRAME_ACTIONS[action]
        filt = parse_id_filter(f["id"], spec=spec) if "id" in f else IdFilter()
    if "p" in f:
        try:
            p = float(f["p"])
        except ValueError:
            raise FaultSpecError(f"--fault {spec!r}: p: {f['p']!r} is not a number") from None
        if not 0.0 <= p <= 1.0 or math.isnan(p):
            raise FaultSpecError(f"--fault {spec!r}: p: probability {p} is outside 0..1")
        kw["probability"] = p
    if "at" in f:
        kw["at_s"] = tuple(parse_time(x, spec=spec, key="at") for x in f["at"].split(";") if x.strip())
    if "count" in f:
        n = _int(f["count"], spec=spec, key="count")
        if n < 1:
            raise FaultSpecError(f"--fault {spec!r}: count: {n} must be at least 1")
        kw["max_count"] = n
    if "sender" in f:
        kw["sender"] = f["sender"]
    if "delay" in f:
        kw["delay_s"] = t("delay")
    if "jitter" in f:
        kw["jitter_s"] = t("jitter")
    if "dist" in f:
        if f["dist"] not in ("uniform", "normal"):
            raise FaultSpecError(f"--fault {spec!r}: dist: {f['dist']!r} is not 'uniform' or 'normal'")
        kw["jitter"] = f["dist"]
    if action == "delay" and "delay" not in f and "jitter" not in f:
        raise FaultSpecError(f"--fault {spec!r}: delay: missing (e.g. delay=500us)")
    if action == "error":
        kinds = {k.value: k for k in ErrorKind}
        if "kind" not in f:
            raise FaultSpecError(f"--fault {spec!r}: kind: missing (one of {', '.join(kinds)})")
        if f["kind"] not in kinds:
            raise FaultSpecError(f"--fault {spec!r}: kind: {f['kind']!r} is not one of {', '.join(kinds)}")
        kw["error"] = kinds[f["kind"]]
    if "bit" in f:
        kw["bit_position"] = _int(f["bit"], spec=spec, key="bit")
    if "detected-by" in f:
        kw["detected_by"] = f["detected-by"]
    if "to" in f:
        kw["receivers"] = frozenset(x.strip() for x in f["to"].split("+") if x.strip())
    try:
        return FaultRule(fa, filt, **kw)
    except ValueError as exc:
        raise FaultSpecError(f"--fault {spec!r}: {exc}") from None


def parse_faults(specs: Iterable[str]) -> FaultPlan:
    rules: list[FaultRule] = []
    nodes: list[NodeFault] = []
    for spec in specs:
        parsed = parse_fault(spec)
        if isinstance(parsed, NodeFault):
            nodes.append(parsed)
        else:
            rules.append(parsed)
    return FaultPlan(tuple(rules), tuple(nodes))


def resolve_names(plan: FaultPlan, ports: Iterable[str], node_names: Mapping[int, str]) -> FaultPlan:
    """A copy of ``plan`` with the node IDs in ``sender``/``to``/``detected-by``/``node`` turned into
    port names, every name checked against the ports that exist (so a typo is refused, not
    silently inert)."""
    known = set(ports)

    def name(text: str, key: str, label: str) -> str:
        if text in known:
            return text
        try:
            node_id = int(text, 0)
        except ValueError:
            node_id = None
        if node_id is not None and node_id in node_names:
            return node_names[node_id]
        raise FaultSpecError(f"--fault {label}: {key}: no node {text!r} on this bus "
                             f"(nodes: {', '.join(sorted(known))}; or a node ID of {sorted(node_names)})")

    rules = tuple(replace(
        r,
        sender=None if r.sender is None else name(r.sender, "sender", r.label),
        detected_by=None if r.detected_by is None else name(r.detected_by, "detected-by", r.label),
        receivers=None if r.receivers is None else frozenset(name(x, "to", r.label) for x in r.receivers),
    ) for r in plan.rules)
    nodes = tuple(replace(n, node=name(n.node, "node", n.label)) for n in plan.node_faults)
    return FaultPlan(rules, nodes)
