"""One drive fed frames and time by hand, as its firmware main loop would be: boot, NMT start,
then per 1 ms cycle a SYNC and the drive's own processing (the tests of tests/drives share it)."""

from __future__ import annotations

import struct
from collections.abc import Callable

import can

from drives.node import DriveConfig, DriveNode
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.service import frame
from fieldbus.cia402.pds import PdsState

CYCLE_S = 0.001
CYCLE_NS = 1_000_000


class Harness:
    def __init__(self, config: DriveConfig | None = None, node_id: int = 4) -> None:
        self.drive = DriveNode(node_id, config)
        self.t_ns = 0
        self.sent: list[can.Message] = []
        self.sent += self.drive.boot(0)
        self.feed(NmtMaster().command(NmtCommand.START, node_id))

    def feed(self, msg: can.Message) -> None:
        self.sent += self.drive.on_frame(msg, self.t_ns)

    def cycle(self, rpdo: can.Message | None = None, *, sync: bool = True,
              each: Callable[[Harness], object] | None = None) -> None:
        """One cycle: ``each(self)`` at its start, ``rpdo`` half a cycle before the SYNC (if
        given), the SYNC, the drive's processing."""
        self.t_ns += CYCLE_NS
        if each is not None:
            each(self)
        if rpdo is not None:
            self.sent += self.drive.on_frame(rpdo, self.t_ns - CYCLE_NS // 2)
        if sync:
            self.feed(frame(0x080))
        self.sent += self.drive.process(self.t_ns)

    def run(self, seconds: float, *, sync: bool = True,
            each: Callable[[Harness], object] | None = None) -> None:
        for _ in range(round(seconds / CYCLE_S)):
            self.cycle(sync=sync, each=each)

    def enable(self, mode: int) -> None:
        """Modes of operation 0x6060, then CiA 402 transitions 2, 3, 4 by the controlword."""
        od = self.drive.od
        od.find(0x6060).set(mode)
        for cw in (0x06, 0x07, 0x0F):
            od.find(0x6040).set(cw)
        self.run(0.01)
        assert self.drive.state is PdsState.OPERATION_ENABLED

    def emcy_codes(self) -> list[int]:
        nid = self.drive.node_id
        return [struct.unpack_from("<H", bytes(m.data))[0] for m in self.sent if m.arbitration_id == 0x80 + nid]

    def velocity(self) -> float:
        return self.drive.sim.truth().motor_velocity_m_s

    def position(self) -> float:
        return self.drive.sim.truth().motor_position_m
