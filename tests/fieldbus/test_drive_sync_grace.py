"""A SYNC-locked drive's cycle is run by the SYNC (CiA 301 7.2.5), not by a call of its own.

``DriveNode.next_deadline_ns`` puts the end of a cycle that ends where the next SYNC is
expected ``DriveNode.sync_wait_ns`` after it, so the host makes no separate ``process`` call
at the SYNC instant. These tests hold that this changes nothing a bus or the plant can see:
with and without the wait, the same frames at the same instants with the same data, and the
same plant state, through steady SYNC, a SYNC outage (the drive runs free on its grid) and
the SYNC's return. (SYNCs that jitter: ``tests/drives/test_sync_wait.py``.)
"""

from __future__ import annotations

import math
import struct

import can

from drives.node import DriveNode
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.service import frame
from fieldbus.cia301.sync import SyncProducer
from fieldbus.clock import SimClock
from fieldbus.host import NodeHost
from fieldbus.local_bus import LocalBus

CYCLE_S = 0.001
NODE = 1


class _CspMaster:
    """SYNC every 1 ms, then a CSP set-point (controlword, 0x607A, 0x60B2) by RPDO1."""

    def __init__(self, cpm: float) -> None:
        self.sync = SyncProducer(period_s=CYCLE_S)
        self.cpm = cpm
        self.k = 0

    def accepts(self, cob_id: int) -> bool:
        return False

    def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        return []

    def process(self, now_ns: int) -> list[can.Message]:
        out = self.sync.process(now_ns)
        if out:
            self.k += 1
            x = 0.02 * (1.0 - math.cos(math.pi * self.k * CYCLE_S))
            out.append(frame(0x200 + NODE, struct.pack("<HiH", 0x000F, round(x * self.cpm), 0)))
        return out

    def next_deadline_ns(self) -> int | None:
        return self.sync.next_deadline_ns()


def _run(wait: bool) -> tuple[list[tuple[int, int, bytes]], list[str], int]:
    clock = SimClock()
    bus = LocalBus(clock)
    seen: list[tuple[int, int, bytes]] = []
    bus.add_monitor(lambda msg, t_s: seen.append((round(t_s * 1e9), msg.arbitration_id, bytes(msg.data))))
    drive = DriveNode(NODE)
    if not wait:
        drive.sync_wait_ns = 0
    calls = [0]
    process = drive.process

    def counted(now_ns: int) -> list[can.Message]:
        calls[0] += 1
        return process(now_ns)

    drive.process = counted  # type: ignore[method-assign]
    host = NodeHost(drive, clock, bus.attach("drive"))
    host.start()
    host.emit(drive.boot(0))
    drive.on_frame(NmtMaster().command(NmtCommand.START, NODE), 0)
    drive.od.find(0x6060).set(8)
    for cw in (0x06, 0x07, 0x0F):
        drive.od.find(0x6040).set(cw)
    master_host = NodeHost(_CspMaster(drive.cpm), clock, bus.attach("master"))
    master_host.start()
    states: list[str] = []
    clock.advance(0.2005)
    states.append(repr((drive.t_ns, drive.sim.truth(), drive.actuals)))
    master_host.stop()  # SYNC outage: the drive runs free on its grid
    clock.advance(0.0125)
    states.append(repr((drive.t_ns, drive.sim.truth(), drive.actuals)))
    master_host.start()
    clock.advance(0.05)
    states.append(repr((drive.t_ns, drive.sim.truth(), drive.actuals)))
    return seen, states, calls[0]


def test_sync_wait_changes_no_frame_and_no_plant_state() -> None:
    frames_plain, states_plain, calls_plain = _run(False)
    frames_wait, states_wait, calls_wait = _run(True)
    assert frames_wait == frames_plain
    assert states_wait == states_plain
    # steady SYNC: no process call of the drive's own (only the outage's cycles and the start)
    assert calls_plain > 250
    assert calls_wait < 30


def test_free_running_drive_keeps_its_cycle_grid_after_the_sync_stops() -> None:
    """With the SYNC gone, whole cycles on the grid of the last SYNC (a missing SYNC costs no step)."""
    clock = SimClock()
    bus = LocalBus(clock)
    drive = DriveNode(NODE)
    host = NodeHost(drive, clock, bus.attach("drive"))
    host.start()
    host.emit(drive.boot(0))
    master_host = NodeHost(_CspMaster(drive.cpm), clock, bus.attach("master"))
    master_host.start()
    clock.advance(0.0101)
    last_sync_ns = drive.t_ns
    assert last_sync_ns == 10_000_000
    master_host.stop()
    clock.advance(0.0050)  # to 15.1 ms
    assert drive.t_ns == last_sync_ns + 5_000_000
