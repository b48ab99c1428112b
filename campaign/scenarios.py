"""Random fault scenarios, written in the ``--fault`` language (:mod:`fieldbus.faults.spec`).

A scenario is a list of spec strings and the seed of the injector's own draws. It is drawn
from a :class:`numpy.random.Generator` seeded with ``SeedSequence([campaign_seed, run_index])``:
the draw of run ``k`` depends on nothing but those two numbers, so a campaign's table is the
same whichever worker runs which run, in whatever order. The specs are kept as text in the
table, so any run can be replayed alone (``servonet demo --fault SPEC ... --fault-seed N``).

What is drawn: one to three faults, each of the actions of the language with equal weight
(drop, corrupt, error, silent-drop, delay, duplicate, sync-jitter, kill, freeze); the frames by
one COB-ID of the machine (its TPDO1, RPDO1, heartbeats, EMCY, SYNC), a CANopen function-code
mask (every TPDO1, every RPDO1, every heartbeat) or a sender; a firing by probability
(log-uniform 0.1 % .. 30 %), at one to three random times, or as a burst of consecutive hits
(``count=``, enough of them to take a transmitter error-passive or bus-off, ISO 11898-1
12.1.4); node faults at a random time, for ever or for 5 .. 400 ms. Times fall inside the
motion (``window_s``, measured on the no-fault baseline).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

#: The actions of the language, in a fixed order (the draw depends on it).
ACTIONS: tuple[str, ...] = ("drop", "corrupt", "error", "silent-drop", "delay", "duplicate",
                            "sync-jitter", "kill", "freeze")
#: ISO 11898-1 error kinds an ``error`` rule can put on the wire (fieldbus.can.confinement).
ERROR_KINDS: tuple[str, ...] = ("bit", "stuff", "crc", "form", "ack", "eof-last-bit")
#: CANopen pre-defined connection set (CiA 301, 7.3.5): function code masks.
FUNCTION_MASKS: tuple[str, ...] = ("0x180/0x780", "0x200/0x780", "0x700/0x780")
COB_SYNC, COB_EMCY, COB_TPDO1, COB_RPDO1, COB_HEARTBEAT = 0x080, 0x080, 0x180, 0x200, 0x700


@dataclass(frozen=True)
class Nodes:
    """The machine as the fault language names it: axis name -> node ID, and the master's ID."""

    axes: Mapping[str, int]
    master_id: int

    @property
    def names(self) -> list[str]:
        return [*self.axes, "master"]


@dataclass(frozen=True)
class Scenario:
    run: int
    specs: tuple[str, ...]
    fault_seed: int


def _ms(t_s: float) -> str:
    # microsecond resolution, in the language's own unit syntax
    return f"{round(t_s * 1e6) / 1e3:g}ms"


class _Draw:
    def __init__(self, rng: np.random.Generator, nodes: Nodes, window_s: float) -> None:
        self.rng = rng
        self.nodes = nodes
        self.window_s = window_s

    def pick(self, options: Sequence[str]) -> str:
        return options[int(self.rng.integers(len(options)))]

    def time(self) -> float:
        return float(self.rng.uniform(0.0, self.window_s))

    def frames(self) -> list[str]:
        """Which frames: one COB-ID, a function-code mask, or every frame of one sender."""
        u = self.rng.random()
        if u < 0.6:
            ids = [COB_SYNC, self.nodes.master_id + COB_HEARTBEAT]
            for n in self.nodes.axes.values():
                ids += [COB_TPDO1 + n, COB_RPDO1 + n, COB_HEARTBEAT + n, COB_EMCY + n]
            return [f"id=0x{ids[int(self.rng.integers(len(ids)))]:X}"]
        if u < 0.8:
            return [f"id={self.pick(FUNCTION_MASKS)}"]
        return [f"sender={self.pick(self.nodes.names)}"]

    def firing(self) -> list[str]:
        """When a selected frame is hit: by probability, at times, or a burst."""
        u = self.rng.random()
        if u < 0.6:
            p = float(np.exp(self.rng.uniform(np.log(1e-3), np.log(0.3))))
            return [f"p={p:.4g}"]
        if u < 0.85:
            times = sorted(self.time() for _ in range(int(self.rng.integers(1, 4))))
            return ["at=" + ";".join(_ms(t) for t in times)]
        # a burst: every matching frame from a time on, a number of times; 16 hits take an
        # error-active transmitter error-passive (TEC 128), 32 bus-off (TEC > 255)
        return [f"from={_ms(self.time())}", f"count={int(self.rng.integers(1, 49))}"]

    def fault(self, action: str) -> str:
        keys: list[str]
        if action in ("kill", "freeze"):
            keys = [f"node={self.pick(self.nodes.names)}", f"at={_ms(self.time())}"]
            if self.rng.random() < 0.5:
                keys.append(f"for={_ms(float(self.rng.uniform(0.005, 0.4)))}")
        elif action == "sync-jitter":
            keys = [f"jitter={round(float(self.rng.uniform(10, 400)))}us",
                    f"dist={self.pick(('uniform', 'normal'))}"]
            if self.rng.random() < 0.5:
                a = self.time()
                keys += [f"from={_ms(a)}", f"until={_ms(a + float(self.rng.uniform(0.01, 0.5)))}"]
        else:
            keys = self.frames() + self.firing()
            if action == "delay":
                keys.append(f"delay={round(float(self.rng.uniform(20, 3000)))}us")
                if self.rng.random() < 0.5:
                    keys.append(f"jitter={round(float(self.rng.uniform(10, 500)))}us")
            elif action == "error":
                keys.append(f"kind={self.pick(ERROR_KINDS)}")
            elif action == "silent-drop" and self.rng.random() < 0.5:
                receivers = [n for n in self.nodes.names if self.rng.random() < 0.5] or ["master"]
                keys.append("to=" + "+".join(receivers))
            elif action == "corrupt" and self.rng.random() < 0.2:
                keys.append(f"detected-by={self.pick(self.nodes.names)}")
        return f"{action}:" + ",".join(keys)


def draw_scenario(campaign_seed: int, run: int, nodes: Nodes, window_s: float,
                  actions: Sequence[str] = ACTIONS) -> Scenario:
    """Run ``run``'s fault scenario: its specs and its injector seed (see the module text)."""
    if not actions:
        raise ValueError("no fault actions to draw from")
    for a in actions:
        if a not in ACTIONS:
            raise ValueError(f"unknown fault action {a!r} (one of {', '.join(ACTIONS)})")
    rng = np.random.default_rng(np.random.SeedSequence([campaign_seed, run]))
    d = _Draw(rng, nodes, window_s)
    n = 1 + int(rng.choice(3, p=[0.6, 0.3, 0.1]))
    specs = tuple(d.fault(d.pick(actions)) for _ in range(n))
    return Scenario(run, specs, int(rng.integers(2**31)))
