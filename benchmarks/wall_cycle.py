"""The daemon's 1 kHz cycle on wall time: SYNC jitter, overruns and the loop's work per cycle.

Runs the machine as ``servonet run`` wires it (:class:`servonetd.daemon.Daemon`: the drives
on a :class:`fieldbus.local_bus.LocalBus` under one :class:`~fieldbus.host.LockstepHost`,
the master, the python-can uplink) with the default gantry, homing by method 37 so the
measurement starts at once, and moves the axes back and forth for ``--duration`` seconds.

Printed: p50/p99/max of ``|SYNC period - cycle_s|``, twice: on wall time (SYNC times as
the loop sent them, what a trace or an external tool sees) and on the machine's time (the
emulated drives' and master's clock, which slips over host stalls: see
``fieldbus.clock.FrameTimeClock``); the host stalls slipped over (count, total,
longest); the overruns and late TPDOs of the measured span; the loop's work per cycle
(frame delivery, drive firmware and plant, the master's step; the spin of ``WallClock``
excluded); and how many drive cycles ran on the drive's own deadline instead of by a SYNC
(each one timer and wake-up more: a SYNC a little late finds its cycle run already unless the
drive waits for it, ``DriveNode.sync_wait_ns``; this count does not depend on the host's speed
the way the work does). ``--stall-probe`` also runs a bare busy loop in a second process for the same
time, which counts the host's stalls with no emulator at all.

``--bus virtual`` measures the alternative the daemon does not use: one python-can
``virtual`` bus per node (each with a ``PythonCanTransport`` and its ``Notifier`` thread
handing frames to the loop), gantry mechanics uncoupled (the coupled drives need one
frame time for all, which separate notifier threads cannot give).

    .venv/bin/python -m benchmarks.wall_cycle --duration 60
    .venv/bin/python -m benchmarks.wall_cycle --duration 20 --bus virtual
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import statistics
import subprocess
import sys
import time
from typing import Any

import can

from drives.node import DriveNode
from emulator.build import build_drives
from emulator.machine_file import load_machine, parse_machine
from fieldbus import host as node_host
from fieldbus import local_bus
from fieldbus.cia301.cobid import COB_ID_SYNC
from fieldbus.clock import WallClock
from fieldbus.transport import PythonCanTransport
from master.config import default_config_path
from master.machine import MachineController, MachineFault
from servonetd.daemon import Daemon, DaemonOptions

MOVES = ({"X1": 0.30, "Y": 0.20}, {"X1": 0.05, "Y": 0.02})


def fast_homing_config() -> Any:
    import tomllib

    with open(default_config_path(), "rb") as fh:
        data = tomllib.load(fh)
    for axis in data["axes"].values():
        axis["homing"]["method"] = 37
    return parse_machine(data, "default_gantry (homing method 37)")


class WorkMeter:
    """Wall time spent inside the wrapped callables (the loop's real work)."""

    def __init__(self) -> None:
        self.total_s = 0.0
        self._depth = 0

    def wrap(self, fn: Any) -> Any:
        def timed(*args: Any, **kw: Any) -> Any:
            if self._depth:
                return fn(*args, **kw)
            self._depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                self.total_s += time.perf_counter() - t0
                self._depth -= 1
        return timed


class OwnDeadlineCycles:
    """Drive cycles run on the drive's own deadline (``DriveNode.process``) rather than by a SYNC:
    each is a timer and a wake-up more (``DriveNode.sync_wait_ns``). Counted while ``counting``."""

    def __init__(self) -> None:
        self.cycles = 0
        self.counting = False

    def wrap(self, process: Any) -> Any:
        def counted(node: DriveNode, now_ns: int) -> Any:
            t_ns = node.t_ns
            out = process(node, now_ns)
            if self.counting and node.t_ns != t_ns:
                self.cycles += 1
            return out
        return counted


async def _exercise(master: MachineController, duration_s: float, periods: list[float],
                    meter: WorkMeter) -> dict[str, Any]:
    s0 = (master.stats.cycles, master.stats.overruns, master.stats.late_tpdos, meter.total_s)
    periods.clear()
    end = time.perf_counter() + duration_s
    k = 0
    fault = ""
    while time.perf_counter() < end:
        try:
            await master.move(MOVES[k % 2], record=False)
        except MachineFault as exc:
            fault = str(exc)
            break
        k += 1
    s1 = (master.stats.cycles, master.stats.overruns, master.stats.late_tpdos, meter.total_s)
    cycles = s1[0] - s0[0]
    return {"cycles": cycles, "overruns": s1[1] - s0[1], "late_tpdos": s1[2] - s0[2], "moves": k,
            "work_us_per_cycle": 1e6 * (s1[3] - s0[3]) / max(1, cycles), "fault": fault}


def _jitter(cycle_s: float, periods: list[float]) -> tuple[float, float, float, float]:
    """p50, p99, max of |period - cycle_s| and the mean period, in us."""
    dev = sorted(abs(p - cycle_s) for p in periods)
    if not dev:
        return (math.nan,) * 4
    q = lambda f: dev[min(len(dev) - 1, int(f * len(dev)))] * 1e6  # noqa: E731
    return q(0.5), q(0.99), dev[-1] * 1e6, statistics.fmean(periods) * 1e6


def _report(name: str, cycle_s: float, periods: list[float], r: dict[str, Any], wall_s: float,
            machine_periods: list[float] | None = None) -> None:
    print(f"{name}: {wall_s:.1f} s wall, {r['cycles']} cycles ({r['cycles'] / wall_s:.0f}/s), {r['moves']} moves")
    rows = [("wall time", periods)] + ([("machine time", machine_periods)] if machine_periods is not None else [])
    p99_wall = math.nan
    for label, ps in rows:
        p50, p99, mx, mean = _jitter(cycle_s, ps)
        p99_wall = p99 if label == "wall time" else p99_wall
        print(f"  SYNC period jitter |T - {cycle_s * 1e6:.0f} us| on {label:12s}: p50 {p50:.0f} us  "
              f"p99 {p99:.0f} us  max {mx:.0f} us  (mean period {mean:.1f} us)")
    print(f"  overruns {r['overruns']}   late TPDOs {r['late_tpdos']}   "
          f"loop work {r['work_us_per_cycle']:.0f} us/cycle")
    if r["fault"]:
        print(f"  stopped early by a FAULT: {r['fault']}")
    # issue 13's targets for the default gantry's 1 ms cycle, each judged on its own: the loop's
    # work under 150 us a cycle, so that the SYNC holds p99 <= 100 us on wall time, no overrun
    for what, ok in (("0 overruns, no fault", not r["fault"] and r["overruns"] == 0),
                     ("p99 <= 100 us on wall time", p99_wall <= 100.0),
                     ("loop work < 150 us/cycle", r["work_us_per_cycle"] < 150.0)):
        print(f"  target {what}: {'met' if ok else 'NOT met'}")


async def run_local(duration_s: float, stall_gap_cycles: float) -> None:
    config = fast_homing_config()
    meter = WorkMeter()
    local_bus.LocalBus.transmit = meter.wrap(local_bus.LocalBus.transmit)  # type: ignore[method-assign]
    node_host.LockstepHost._tick = meter.wrap(node_host.LockstepHost._tick)  # type: ignore[method-assign]
    MachineController._step = meter.wrap(MachineController._step)  # type: ignore[method-assign]
    own = OwnDeadlineCycles()
    DriveNode.process = own.wrap(DriveNode.process)  # type: ignore[method-assign]
    daemon = Daemon(config, DaemonOptions(quiet=True, socketcand_port=None, uplink=True,
                                          stall_gap_cycles=stall_gap_cycles))
    periods: list[float] = []
    machine_periods: list[float] = []
    last: list[float] = []

    def on_frame(msg: can.Message, t_s: float) -> None:
        if msg.arbitration_id == COB_ID_SYNC:
            mc = daemon.machine_clock
            t_m = mc.now() if mc is not None else t_s  # the frame's instant on the machine's clock
            if last:
                periods.append(t_s - last[0])
                machine_periods.append(t_m - last[1])
            last[:] = [t_s, t_m]

    daemon.bus.add_monitor(on_frame)
    await daemon.start()
    await asyncio.wait_for(daemon.ready.wait(), 60)
    assert daemon.master is not None and daemon.machine_clock is not None
    mc = daemon.machine_clock
    s0 = (mc.stalls, mc.slip_ns)
    mc.max_stall_ns = 0
    t0 = time.perf_counter()
    machine_periods.clear()
    own.counting = True
    r = await _exercise(daemon.master, duration_s, periods, meter)
    own.counting = False
    wall_s = time.perf_counter() - t0
    print(f"host stalls slipped over by the machine: {mc.stalls - s0[0]}, "
          f"{(mc.slip_ns - s0[1]) / 1e6:.1f} ms in all ({100 * (mc.slip_ns - s0[1]) / 1e9 / wall_s:.2f} % of "
          f"the time), longest {mc.max_stall_s * 1e3:.1f} ms")
    _report("daemon wiring (LocalBus + LockstepHost, uplink to python-can virtual)", config.cycle_s,
            periods, r, wall_s, machine_periods)
    n_drives = len(config.axes)
    print(f"  drive cycles on their own deadline, not run by a SYNC: {own.cycles} of "
          f"{n_drives * r['cycles']} ({n_drives} drives)")
    await daemon.stop()


STALL_PROBE = """
import sys, time
dur = float(sys.argv[1]); gaps = []
t0 = last = time.perf_counter()
while last - t0 < dur:
    t = time.perf_counter()
    if t - last > 0.001:
        gaps.append(t - last)
    last = t
print(len(gaps), sum(g > 0.003 for g in gaps), max(gaps, default=0.0), sum(gaps))
"""


def start_stall_probe(duration_s: float) -> subprocess.Popen[str]:
    """A bare busy loop in its own process: the host's stalls, with no emulator involved."""
    return subprocess.Popen([sys.executable, "-c", STALL_PROBE, str(duration_s)], stdout=subprocess.PIPE, text=True)


def report_stall_probe(proc: subprocess.Popen[str]) -> None:
    out, _ = proc.communicate()
    n, n3, mx, total = out.split()
    print(f"stall probe (a bare busy loop, same span): {n} gaps > 1 ms, {n3} > 3 ms, longest "
          f"{float(mx) * 1e3:.1f} ms, {float(total) * 1e3:.1f} ms in all")


async def run_virtual(duration_s: float) -> None:
    config = fast_homing_config()
    loop = asyncio.get_running_loop()
    clock = WallClock()
    meter = WorkMeter()
    channel = f"wall_cycle_{time.monotonic_ns()}"
    buses: list[can.BusABC] = []
    transports: list[PythonCanTransport] = []

    def port() -> PythonCanTransport:
        bus = can.Bus(interface="virtual", channel=channel)
        buses.append(bus)
        t = PythonCanTransport(bus, loop)
        transports.append(t)
        return t

    drives = build_drives(config, coupled=False)
    host = node_host.LockstepHost(clock, [(d, port()) for d in drives.values()])
    node_host.LockstepHost._tick = meter.wrap(node_host.LockstepHost._tick)  # type: ignore[method-assign]
    MachineController._step = meter.wrap(MachineController._step)  # type: ignore[method-assign]
    t0_ns = clock.now_ns()
    boots = {d: d.boot(t0_ns) for d in drives.values()}
    host.start()
    for d, frames in boots.items():
        host.emit(d, frames)
    master_port = port()
    periods: list[float] = []
    last: list[float] = []
    sync_port = port()

    def on_sync(msg: can.Message) -> None:
        if msg.arbitration_id == COB_ID_SYNC:
            now = clock.now()
            if last:
                periods.append(now - last[0])
            last[:] = [now]

    sync_port.add_receiver(on_sync)
    master = MachineController(config, master_port, clock)
    t0 = time.perf_counter()
    try:
        await master.boot()
        await master.enable()
        await master.home()
    except (MachineFault, TimeoutError) as exc:
        # Reported as a result: this wiring may not even get through homing on wall time.
        s = master.stats
        dev = sorted(abs(p - config.cycle_s) for p in periods)
        print(f"one python-can virtual bus per node: FAULT before the measurement ({exc}); "
              f"{s.cycles} cycles, {s.overruns} overruns in {time.perf_counter() - t0:.1f} s; "
              f"SYNC jitter p99 {dev[int(0.99 * len(dev))] * 1e6 if dev else float('nan'):.0f} us")
        await master.stop_cycle()
        host.stop()
        for t in transports:
            t.stop()
        for b in buses:
            b.shutdown()
        return
    t0 = time.perf_counter()
    r = await _exercise(master, duration_s, periods, meter)
    _report("one python-can virtual bus per node (Notifier threads)", config.cycle_s, periods, r,
            time.perf_counter() - t0)
    await master.shutdown()
    host.stop()
    for t in transports:
        t.stop()
    for b in buses:
        b.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="measured seconds (default 60)")
    ap.add_argument("--bus", choices=("local", "virtual"), default="local")
    ap.add_argument("--stall-gap-cycles", type=float, default=DaemonOptions.stall_gap_cycles,
                    help="the machine slips over host stalls longer than this (0: never)")
    ap.add_argument("--stall-probe", action="store_true",
                    help="also count the host's stalls with a bare busy loop in a second process")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("servonet.master").setLevel(logging.INFO)
    load_machine(default_config_path())  # the shipped file must load
    probe = start_stall_probe(args.duration + 5.0) if args.stall_probe else None
    asyncio.run(run_local(args.duration, args.stall_gap_cycles) if args.bus == "local" else run_virtual(args.duration))
    if probe is not None:
        report_stall_probe(probe)


if __name__ == "__main__":
    main()
