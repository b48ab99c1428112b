"""What one cycle of the cyclic path costs in Python calls and clock events, layer by layer.

Run: ``.venv/bin/python -m benchmarks.cycle_cost``

The real-time factors of ``drive_network_rtf``, ``bus_rtf`` and ``up_axis_rtf`` move with the
host: on this machine the same run gives 0.21x or 0.29x real time from one minute to the next.
What the cyclic path does per cycle does not: the Python function calls it makes (every call,
C built-ins included, as ``cProfile`` counts them) and the events it puts on the clock are the
same on any host for the same code. They are the figure a fast path (issue 13) has to bring
down, and this prints them for each case of those benchmarks, by the layer that makes them:

* ``3 drives, LocalBus`` and ``3 drives, CAN``: ``drive_network_rtf``'s (b) and (a), 1 kHz
  SYNC, 3 RPDOs and 3 TPDOs per cycle, a plain cyclic master;
* ``gantry, CAN`` and ``gantry, EtherCAT``: ``bus_rtf``'s gantry move with its master;
* ``up-axis, EtherCAT 16 kHz``: ``up_axis_rtf``'s bus line, the steady cost per cycle taken as
  the difference of two lines of different length (5000 and 2000 mm/min, unshaped, after a
  first line run unprofiled), so that boot and enable, the same in both, drop out.

The calls are counted under the profiler, which slows the run but not what it calls; the
compiled kernels (numba) count as the one call into them.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import pstats
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

#: (path fragment, layer), the first that matches names the layer of a function.
LAYERS = (
    ("/fieldbus/ethercat/", "fieldbus/ethercat"),
    ("/fieldbus/can/", "fieldbus/can (bit-exact link)"),
    ("/fieldbus/cia301/", "fieldbus/cia301"),
    ("/fieldbus/cia402/", "fieldbus/cia402"),
    ("/fieldbus/", "fieldbus (clock, hosts, local bus)"),
    ("/drives/plant/", "drives/plant"),
    ("/drives/", "drives"),
    ("/master/controllers/", "master/controllers"),
    ("/master/", "master"),
    ("/benchmarks/", "benchmark's own master"),
    ("/emulator/", "emulator"),
    ("/asyncio/", "asyncio"),
    ("/site-packages/can/", "python-can (Message)"),
)


@dataclass
class CycleCost:
    cycles: float
    calls: float
    timers: float
    by_layer: dict[str, float]


def _layer(path: str) -> str:
    for fragment, name in LAYERS:
        if fragment in path:
            return name
    return "built-ins and the rest"


def _counts(prof: cProfile.Profile) -> tuple[Counter[str], int, int]:
    """Calls by layer, all calls, and the clock events scheduled (``call_at_ns``)."""
    by_layer: Counter[str] = Counter()
    total = timers = 0
    raw = pstats.Stats(prof).stats  # type: ignore[attr-defined]
    for (path, _line, name), (_cc, nc, _tt, _ct, _callers) in raw.items():
        by_layer[_layer(path)] += nc
        total += nc
        if name == "call_at_ns" and path.endswith("fieldbus/clock.py"):
            timers += nc
    return by_layer, total, timers


def _cost(prof: cProfile.Profile, cycles: float, minus: tuple[cProfile.Profile, float] | None = None) -> CycleCost:
    layers, calls, timers = _counts(prof)
    if minus is not None:
        other, other_cycles = minus
        o_layers, o_calls, o_timers = _counts(other)
        layers.subtract(o_layers)
        calls, timers, cycles = calls - o_calls, timers - o_timers, cycles - other_cycles
    return CycleCost(cycles, calls / cycles, timers / cycles, {k: v / cycles for k, v in layers.items()})


@contextmanager
def _no_collector() -> Iterator[None]:
    """The cyclic garbage collected first and the collector off while a case runs: what it would
    collect in the profiled window is an earlier run's garbage (in a test session, other tests'),
    whose finalizers and weakref callbacks would count as calls of the cycle."""
    gc.collect()
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def drive_network(kind: str, sim_s: float) -> CycleCost:
    from benchmarks import drive_network_rtf as D

    prof = cProfile.Profile()
    with _no_collector():
        (D.local_bus_rtf if kind == "local" else D.network_rtf)(sim_s, prof)
    return _cost(prof, sim_s / D.CYCLE_S)


def gantry(bus: str) -> CycleCost:
    from benchmarks import bus_rtf as B

    prof = cProfile.Profile()
    with _no_collector():
        run = B.measure(bus, "37", prof)
    return _cost(prof, run["sim_s"] / 1e-3)


def up_axis() -> CycleCost:
    from benchmarks.up_axis_rtf import JERK_M_S3
    from emulator.reproduce.up_axis import bus_line
    from emulator.reproduce.up_axis import up_axis as machine

    bus_line(machine(), 5000.0 / 6e4, JERK_M_S3, "none")  # first-run costs (imports, caches) out of both
    runs = []
    for v_mm_min in (2000.0, 5000.0):
        m = machine()
        prof = cProfile.Profile()
        with _no_collector():
            prof.enable()
            run = bus_line(m, v_mm_min / 6e4, JERK_M_S3, "none")
            prof.disable()
        runs.append((prof, run.simulated_s / m.cycle_s))
    (long_prof, long_cycles), short = runs
    return _cost(long_prof, long_cycles, minus=short)


CASES: dict[str, Callable[[float], CycleCost]] = {
    "3 drives, LocalBus": lambda s: drive_network("local", s),
    "3 drives, CAN": lambda s: drive_network("can", s),
    "gantry, CAN": lambda _s: gantry("can"),
    "gantry, EtherCAT": lambda _s: gantry("ethercat"),
    "up-axis, EtherCAT 16 kHz": lambda _s: up_axis(),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=1.0, help="simulated seconds of the 3-drive cases")
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="only these (repeatable)")
    args = ap.parse_args()
    names = args.case or list(CASES)
    costs = {name: CASES[name](args.sim_s) for name in names}
    print("Python calls and clock events per cycle of the cyclic path (host-independent)")
    print(f"  {'case':<26}{'cycles':>8}{'calls/cycle':>13}{'events/cycle':>14}")
    for name, c in costs.items():
        print(f"  {name:<26}{c.cycles:>8.0f}{c.calls:>13.0f}{c.timers:>14.1f}")
    for name, c in costs.items():
        print(f"{name}: calls per cycle by layer")
        for layer, n in sorted(c.by_layer.items(), key=lambda kv: -kv[1]):
            if n >= 0.5:
                print(f"  {layer:<36}{n:>8.0f}  {100 * n / c.calls:5.1f} %")


if __name__ == "__main__":
    main()
