"""Frames per second through one CiA 301 node in simulated-time mode: SYNC in, TPDO out.

Two measurements, side by side in one run:
* the node alone: ``CanopenDevice.on_frame(SYNC)`` returning its TPDOs (protocol cost);
* the same node hosted on the simulated CAN link layer (``SimCanNetwork`` at 1 Mbit/s)
  with a SYNC producer, so arbitration, frame timing and delivery are included.
"""

from __future__ import annotations

import time

from fieldbus.can.link import SimCanNetwork
from fieldbus.cia301.device import CanopenDevice, add_communication_profile
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.od import AccessType, DataType, ObjectDictionary
from fieldbus.cia301.pdo import configure_pdo
from fieldbus.cia301.service import frame
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import SimClock
from fieldbus.host import NodeHost

NODE_ID = 1


def make_device() -> CanopenDevice:
    od = ObjectDictionary(NODE_ID)
    add_communication_profile(od, NODE_ID)
    od.add_variable(0x6041, "Statusword", DataType.UNSIGNED16, access=AccessType.RO, pdo_mappable=True)
    od.add_variable(0x6064, "Position actual value", DataType.INTEGER32, access=AccessType.RO,
                    pdo_mappable=True)
    od.add_variable(0x6077, "Torque actual value", DataType.INTEGER16, access=AccessType.RO,
                    pdo_mappable=True)
    configure_pdo(od, "tpdo", 1, [(0x6041, 0, 16), (0x6064, 0, 32), (0x6077, 0, 16)], transmission_type=1)
    device = CanopenDevice(od, NODE_ID)
    device.boot(0)
    device.on_frame(NmtMaster().command(NmtCommand.START), 0)
    return device


def node_alone(n: int) -> tuple[float, int]:
    device = make_device()
    sync = frame(0x080)
    out = 0
    t0 = time.perf_counter()
    for k in range(n):
        out += len(device.on_frame(sync, k * 1_000_000))
    return time.perf_counter() - t0, out


def node_on_link_layer(cycles: int) -> tuple[float, int, float]:
    clock = SimClock()
    net = SimCanNetwork(clock, bitrate=1_000_000)
    device = make_device()
    host = NodeHost(device, clock, net.attach("node"))
    host.start()
    producer = NodeHost(SyncProducer(period_s=1e-3), clock, net.attach("master"))
    producer.start()
    t0 = time.perf_counter()
    clock.advance(cycles * 1e-3)
    return time.perf_counter() - t0, net.frames, clock.now()


def main() -> None:
    n = 20000
    wall, tpdos = node_alone(n)
    print(f"node alone:        {n} SYNC -> {tpdos} TPDO in {wall:.3f} s: "
          f"{2 * n / wall:,.0f} frames/s ({1e6 * wall / n:.1f} us per SYNC+TPDO)")
    wall2, frames, sim_s = node_on_link_layer(n)
    print(f"on SimCanNetwork:  {frames} frames in {wall2:.3f} s wall for {sim_s:.1f} s simulated: "
          f"{frames / wall2:,.0f} frames/s, real-time factor {sim_s / wall2:.1f}x")
    print(f"ratio (link layer cost): {wall2 / wall:.2f}x the node-alone time")


if __name__ == "__main__":
    main()
