"""Real-time factor of three CiA 402 drives behind one 1 kHz SYNC cycle, on simulated time.

Per cycle: SYNC, 3 RPDO1 (controlword, target position, torque offset), 3 TPDO1.
The drives run all three loops at their default rates (current 16 kHz, velocity
4 kHz, position 1 kHz) on a rigid plant with Coulomb and viscous friction. The
master is a plain cyclic task that sends each axis a CSP set-point per cycle.

Reported: simulated seconds per wall second, on the simulated CAN link layer
(bit-exact frame timing and arbitration, ``SimCanNetwork``), side by side with the
drives' compiled cascade alone (the floor set by the physics).
"""

from __future__ import annotations

import math
import struct
import time

from drives.axis_sim import AxisCommand, ServoAxisSim
from drives.node import DriveNode
from fieldbus.can.link import SimCanNetwork
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.service import frame
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import SimClock
from fieldbus.host import NodeHost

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

    def on_frame(self, msg, now_s):  # type: ignore[no-untyped-def]
        return []

    def process(self, now_s: float):  # type: ignore[no-untyped-def]
        out = self.sync.process(now_s)
        if out:
            self.k += 1
            x = 0.05 * (1.0 - math.cos(2.0 * math.pi * 0.5 * self.k * CYCLE_S))
            target = round(x * self.cpm)
            out += [frame(0x200 + n, _RPDO.pack(0x000F, target, 0)) for n in NODE_IDS]
        return out

    def next_deadline_s(self) -> float | None:
        return self.sync.next_deadline_s()


def network_rtf(sim_s: float) -> tuple[float, float]:
    clock = SimClock()
    net = SimCanNetwork(clock, bitrate=1_000_000)
    drives = []
    for n in NODE_IDS:
        d = DriveNode(n)
        host = NodeHost(d, clock, net.attach(f"drive{n}"))
        host.start()
        host.emit(d.boot(0.0))
        drives.append(d)
    nmt = NmtMaster()
    # Bring the drives up the way a master does: operational, CSP, enable (through the OD).
    for d in drives:
        d.on_frame(nmt.command(NmtCommand.START, d.node_id), 0.0)
        d.od.find(0x6060).set(8)
        for cw in (0x06, 0x07, 0x0F):
            d.od.find(0x6040).set(cw)
    master = CyclicMaster(drives[0].cpm)
    mhost = NodeHost(master, clock, net.attach("master"))
    mhost.start()
    clock.advance(0.01)  # warm-up (numba cache load happens in the first advance)
    t0 = time.perf_counter()
    clock.advance(sim_s)
    wall = time.perf_counter() - t0
    assert all(d.state.name == "OPERATION_ENABLED" for d in drives), [d.state for d in drives]
    return sim_s / wall, net.bus_load()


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


def main() -> None:
    sim_s = 5.0
    rtf, load = network_rtf(sim_s)
    floor = kernel_only_rtf(sim_s)
    print(f"3 drives + master on SimCanNetwork (1 Mbit/s, SYNC + 3 RPDO + 3 TPDO per 1 ms): "
          f"real-time factor {rtf:.1f}x (target >= 10x), bus load {100 * load:.1f} %")
    print(f"3 drives' compiled cascades alone:                                          "
          f"real-time factor {floor:.1f}x")
    print(f"share of wall time in the physics: {100 * rtf / floor:.0f} %")


if __name__ == "__main__":
    main()
