"""Real-time factor of three CiA 402 drives behind one 1 kHz SYNC cycle, on simulated time.

Per cycle: SYNC, 3 RPDO1 (controlword, target position, torque offset), 3 TPDO1.
The drives run all three loops at their default rates (current 16 kHz, velocity
4 kHz, position 1 kHz) on a rigid plant with Coulomb and viscous friction. The
master is a plain cyclic task that sends each axis a CSP set-point per cycle.

Reported: simulated seconds per wall second, side by side in one run, for

* the simulated CAN link layer (bit-exact frame timing and arbitration,
  ``SimCanNetwork``), each node on its own ``NodeHost``;
* the in-process ``LocalBus`` (no bit timing: every frame delivered at the instant
  it is sent) on the same ``SimClock``, the drives under one ``LockstepHost`` as the
  daemon runs them and the master on a ``NodeHost``;
* the drives' compiled cascades alone (the floor set by the physics).

In the steady regime each drive's SYNC is one compiled call (``drives.cyclic.CompiledSync``:
the cycle, the lock, the RPDOs and TPDOs on the drive's process image); what the ratio of (b) to
(c) still shows is the per-frame delivery, the RPDO's route and the master's step in Python.

Each case is run ``--repeat`` times (default 3) and the median is printed.
"""

from __future__ import annotations

import argparse
import cProfile
import math
import statistics
import struct
import time
from collections.abc import Callable

from drives.axis_sim import AxisCommand, ServoAxisSim
from drives.node import DriveNode
from fieldbus.can.link import SimCanNetwork
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.service import frame
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import SimClock
from fieldbus.host import LockstepHost, NodeHost
from fieldbus.local_bus import LocalBus

NODE_IDS = (1, 2, 3)
CYCLE_S = 0.001
_RPDO = struct.Struct("<HiH")


class CyclicMaster:
    """SYNC producer plus one CSP set-point per axis per cycle (sent right after SYNC)."""

    def __init__(self, cpm: float) -> None:
        self.sync = SyncProducer(period_s=CYCLE_S)
        self.cpm = cpm
        self.k = 0

    def accepts(self, cob_id: int) -> bool:
        return False

    def on_frame(self, msg, now_ns):  # type: ignore[no-untyped-def]
        return []

    def process(self, now_ns: int):  # type: ignore[no-untyped-def]
        out = self.sync.process(now_ns)
        if out:
            self.k += 1
            x = 0.05 * (1.0 - math.cos(2.0 * math.pi * 0.5 * self.k * CYCLE_S))
            target = round(x * self.cpm)
            out += [frame(0x200 + n, _RPDO.pack(0x000F, target, 0)) for n in NODE_IDS]
        return out

    def next_deadline_ns(self) -> int | None:
        return self.sync.next_deadline_ns()


def _bring_up(drives: list[DriveNode]) -> None:
    """Operational, CSP, enabled (through the OD), the way a master brings the drives up."""
    nmt = NmtMaster()
    for d in drives:
        d.on_frame(nmt.command(NmtCommand.START, d.node_id), 0)
        d.od.find(0x6060).set(8)
        for cw in (0x06, 0x07, 0x0F):
            d.od.find(0x6040).set(cw)


def _timed_run(clock: SimClock, drives: list[DriveNode], sim_s: float,
               profile: cProfile.Profile | None = None) -> float:
    clock.advance(0.01)  # warm-up (numba cache load happens in the first advance)
    if profile is not None:
        profile.enable()
    t0 = time.perf_counter()
    clock.advance(sim_s)
    wall = time.perf_counter() - t0
    if profile is not None:
        profile.disable()
    assert all(d.state.name == "OPERATION_ENABLED" for d in drives), [d.state for d in drives]
    return sim_s / wall


def network_rtf(sim_s: float, profile: cProfile.Profile | None = None) -> tuple[float, float]:
    """3 drives + master on ``SimCanNetwork``: (real-time factor, bus load)."""
    clock = SimClock()
    net = SimCanNetwork(clock, bitrate=1_000_000)
    drives = []
    for n in NODE_IDS:
        d = DriveNode(n)
        host = NodeHost(d, clock, net.attach(f"drive{n}"))
        host.start()
        host.emit(d.boot(0))
        drives.append(d)
    _bring_up(drives)
    master = CyclicMaster(drives[0].cpm)
    mhost = NodeHost(master, clock, net.attach("master"))
    mhost.start()
    rtf = _timed_run(clock, drives, sim_s, profile)
    return rtf, net.bus_load()


def local_bus_rtf(sim_s: float, profile: cProfile.Profile | None = None) -> tuple[float, int]:
    """3 drives (one ``LockstepHost``) + master (``NodeHost``) on ``LocalBus``: (RTF, frames)."""
    clock = SimClock()
    bus = LocalBus(clock)
    drives = [DriveNode(n) for n in NODE_IDS]
    host = LockstepHost(clock, [(d, bus.attach(f"drive{d.node_id}")) for d in drives])
    host.start()
    for d in drives:
        host.emit(d, d.boot(0))
    _bring_up(drives)
    master = CyclicMaster(drives[0].cpm)
    mhost = NodeHost(master, clock, bus.attach("master"))
    mhost.start()
    rtf = _timed_run(clock, drives, sim_s, profile)
    return rtf, bus.frames


def kernel_only_rtf(sim_s: float) -> float:
    sims = [ServoAxisSim() for _ in NODE_IDS]
    for s in sims:
        s.advance(CYCLE_S, AxisCommand.position(0.0))
    n = round(sim_s / CYCLE_S)
    t0 = time.perf_counter()
    for k in range(n):
        x = 0.05 * (1.0 - math.cos(math.pi * k * CYCLE_S))
        for s in sims:
            s.advance(CYCLE_S, AxisCommand.position(x))
    return sim_s / (time.perf_counter() - t0)


def _median(run: Callable[[], float], repeat: int) -> float:
    return statistics.median(run() for _ in range(repeat))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-s", type=float, default=5.0, help="simulated seconds per run")
    parser.add_argument("--repeat", type=int, default=3, help="runs per case (the median is printed)")
    args = parser.parse_args()
    sim_s, repeat = args.sim_s, args.repeat
    loads: list[float] = []

    def can_run() -> float:
        rtf, load = network_rtf(sim_s)
        loads.append(load)
        return rtf

    rtf_can = _median(can_run, repeat)
    rtf_local = _median(lambda: local_bus_rtf(sim_s)[0], repeat)
    floor = _median(lambda: kernel_only_rtf(sim_s), repeat)
    print(f"3 drives + master, SYNC + 3 RPDO + 3 TPDO per 1 ms cycle, {sim_s:g} s simulated, "
          f"median of {repeat}:")
    print(f"  {'case':<52} {'RTF':>7} {'physics share':>14}")
    for name, rtf in (
        (f"(a) SimCanNetwork 1 Mbit/s, bit-exact (load {100 * loads[-1]:.1f} %)", rtf_can),
        ("(b) LocalBus on SimClock, LockstepHost", rtf_local),
        ("(c) compiled cascades alone (physics floor)", floor),
    ):
        print(f"  {name:<52} {rtf:>6.1f}x {100 * rtf / floor:>13.0f} %")
    # (issue 13: the in-process bus within 2x of the physics, the bit-exact link within 4x)
    print(f"  wall time over the physics' alone: (b) {floor / rtf_local:.1f}x (target <= 2), "
          f"(a) {floor / rtf_can:.1f}x (target <= 4)")


if __name__ == "__main__":
    main()
