"""Bus capacity of CAN vs an EtherCAT-like bus, and the speed of the CAN link simulator.

Run: ``python -m benchmarks.bus_capacity [--sim-seconds 5]``

1. The capacity table: N axes, each with 2 RPDO + 2 TPDO of 8 bytes, plus one SYNC per cycle.
   CAN bits per frame come from the exact frame construction (fieldbus.can.bits), both for a
   typical payload snapshot (exact stuffing) and at the worst-case stuffing bound; frame lengths
   include the 3 intermission bits. The EtherCAT-like column is the LRW frames of the process
   image on the wire (fieldbus.ethercat.capacity; the table is fieldbus.capacity).
2. Simulator speed: master + 3 echoing drives on a SimCanNetwork at 1 Mbit/s, SYNC + 3 RPDO +
   3 TPDO per 1 ms cycle, in simulated seconds per wall second.
"""

from __future__ import annotations

import argparse
import struct
import time

import can

from fieldbus.can.link import SimCanNetwork
from fieldbus.capacity import CYCLE_S, capacity_table, format_capacity_table
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock, s_to_ns
from fieldbus.host import NodeHost


class _Master:
    """SYNC + one RPDO per drive every cycle; the target position ramps so stuffing varies."""

    def __init__(self, drives: int, period_s: float = CYCLE_S) -> None:
        self.drives = drives
        self.period_ns = s_to_ns(period_s)
        self.next_ns = 0
        self.k = 0
        self.tpdos = 0

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if 0x181 <= msg.arbitration_id <= 0x180 + self.drives:
            self.tpdos += 1
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        self.k += 1
        self.next_ns = self.k * self.period_ns
        pos = 1000 * self.k
        out = [frame(0x080)]
        out += [frame(0x200 + n, struct.pack("<ii", pos + n, 1000)) for n in range(1, self.drives + 1)]
        return out

    def next_deadline_ns(self) -> int | None:
        return self.next_ns


class _EchoDrive:
    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.last = bytes(8)

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if msg.arbitration_id == 0x200 + self.node_id:
            self.last = bytes(msg.data)
        elif msg.arbitration_id == 0x080:
            return [frame(0x180 + self.node_id, self.last)]
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        return []

    def next_deadline_ns(self) -> int | None:
        return None


def simulator_speed(sim_seconds: float, drives: int = 3) -> dict[str, float]:
    clock = SimClock()
    net = SimCanNetwork(clock, 1_000_000)
    master = _Master(drives)
    NodeHost(master, clock, net.attach("master")).start()
    for n in range(1, drives + 1):
        NodeHost(_EchoDrive(n), clock, net.attach(f"drive{n}")).start()
    t0 = time.perf_counter()
    clock.advance_to(sim_seconds)
    wall = time.perf_counter() - t0
    return {
        "sim_s": sim_seconds,
        "wall_s": wall,
        "sim_per_wall": sim_seconds / wall,
        "frames": net.frames,
        "us_per_frame": wall / net.frames * 1e6,
        "bus_load": net.bus_load(),
        "tpdo_latency_max_us": max(net.latency(0x180 + n).max_s for n in range(1, drives + 1)) * 1e6,
        "tpdos_received": master.tpdos,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-seconds", type=float, default=5.0)
    args = parser.parse_args()
    rows = capacity_table()
    print(format_capacity_table(rows))
    last_1m = max((r.axes for r in rows if r.can_1m_cycle_worst_s <= CYCLE_S), default=0)
    last_500k = max((r.axes for r in rows if r.can_500k_cycle_worst_s <= CYCLE_S), default=0)
    r64 = rows[-1]
    print()
    print(f"CAN 1 Mbit/s runs out above {last_1m} axis/axes at 1 kHz (worst-case stuffing); "
          f"500 kbit/s: {last_500k}.")
    print(f"64 axes: CAN 1 Mbit/s needs {r64.can_1m_cycle_worst_s * 1e3:.1f} ms per cycle "
          f"({r64.can_1m_cycle_worst_s / CYCLE_S:.0f}x the 1 ms period); the EtherCAT-like bus needs "
          f"{r64.ethercat_cycle_s * 1e6:.0f} us ({r64.ethercat_load_1khz * 100:.1f} % of it, frame time only, "
          f"no slave forwarding delay).")
    s = simulator_speed(args.sim_seconds)
    print()
    print(f"simulator: master + 3 echo drives, SYNC + 3 RPDO + 3 TPDO per 1 ms at 1 Mbit/s, "
          f"{s['sim_s']:.1f} s simulated")
    print(f"  {s['frames']} frames in {s['wall_s']:.2f} s wall -> {s['sim_per_wall']:.2f} simulated s per wall s, "
          f"{s['us_per_frame']:.1f} us wall per frame")
    print(f"  bus load {s['bus_load'] * 100:.1f} %, TPDO latency max {s['tpdo_latency_max_us']:.0f} us, "
          f"TPDOs at master {s['tpdos_received']}")


if __name__ == "__main__":
    main()
