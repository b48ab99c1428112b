"""A cycle that ends where a SYNC is expected waits for it, up to a plant step
(``DriveNode.sync_wait_ns``, ``next_deadline_ns``).

SYNCs that jitter (the daemon's master on wall time wakes a few microseconds late, a SYNC
waits behind a frame on the wire: CiA 301 7.2.5) came, about every other cycle, a little after
the end of the drive's cycle: its own deadline ran the cycle and the SYNC only locked the
grid, two wake-ups a cycle instead of one. The SYNC now runs the cycle. Nothing the drive does
may change with it: the same whole cycle runs either way, and the grid locks to the same SYNC.
Checked against ``sync_wait_ns = 0`` (every cycle on its own deadline, as before), on every
TPDO (instant and data), the plant's state, and the drive's clock, over SYNCs jittered by up to
40 us, one SYNC dropped (the cycle then runs on its own, a step late at most: the plant is the
same) and one 20 us late, at cycles of 0.5, 1 and 2 ms.
"""

from __future__ import annotations

import math
import random
import struct

import can
import numpy as np
import pytest

from drives.node import DriveConfig, DriveNode
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.service import frame

MS = 1_000_000
US = 1_000
_RPDO = struct.Struct("<HiH")  # RPDO1: controlword, target position, torque offset


def run(wait: bool, jitter_ns: int, syncs: int = 400, seed: int = 3,
        cycle_ns: int = MS) -> tuple[DriveNode, list, int]:
    """One csp drive: SYNC every cycle (jittered, SYNC 150 dropped), its set-point right after.
    Each deadline the drive names is taken in time order before the next frame. Returns the
    drive, its frames (instant, CAN-ID, data) and how many deadlines ran a cycle."""
    drive = DriveNode(1, DriveConfig(start_position_m=0.02, cycle_s=cycle_ns / 1e9))
    if not wait:
        drive.sync_wait_ns = 0
    out: list[tuple[int, int, bytes]] = []

    def keep(frames: list[can.Message], at: int) -> None:
        out.extend((at, m.arbitration_id, bytes(m.data)) for m in frames)

    keep(drive.boot(0), 0)
    keep(drive.on_frame(NmtMaster().command(NmtCommand.START, 1), 0), 0)
    drive.od.find(0x6060).set(8)
    for cw in (0x06, 0x07, 0x0F):
        drive.od.find(0x6040).set(cw)
    rng = random.Random(seed)
    deadline_cycles = 0

    def until(at: int) -> None:
        nonlocal deadline_cycles
        while (d := drive.next_deadline_ns()) is not None and d <= at:
            t = drive.t_ns
            keep(drive.process(d), d)
            deadline_cycles += drive.t_ns != t

    for k in range(1, syncs + 1):
        at = k * cycle_ns + (20 * US if k == 300 else rng.randint(0, jitter_ns))
        until(at)
        if k != 150:
            keep(drive.on_frame(frame(0x080), at), at)
        x = 0.01 * (1.0 - math.cos(2.0 * math.pi * 2.0 * k * cycle_ns * 1e-9))
        target = round(0.02 * drive.cpm + x * drive.cpm)
        keep(drive.on_frame(frame(0x201, _RPDO.pack(0x000F, target, 0)), at + 50 * US), at + 50 * US)
    until((syncs + 2) * cycle_ns)
    return drive, out, deadline_cycles


@pytest.mark.parametrize("cycle_ns", [MS, MS // 2, 2 * MS])
def test_jittered_syncs_run_the_cycle_and_nothing_the_drive_does_changes(cycle_ns: int) -> None:
    waits, frames_w, deadline_w = run(wait=True, jitter_ns=40 * US, cycle_ns=cycle_ns)
    free, frames_f, deadline_f = run(wait=False, jitter_ns=40 * US, cycle_ns=cycle_ns)
    assert waits.state.name == "OPERATION_ENABLED" and abs(waits.sim.truth().load_position_m - 0.02) > 1e-3
    tpdos = [f for f in frames_w if f[1] == 0x181]
    assert len(tpdos) == 399  # one a SYNC: none for the dropped one
    assert frames_w == frames_f
    np.testing.assert_array_equal(waits.sim._x, free.sim._x)
    assert waits.t_ns == free.t_ns
    # the cost: without the wait about every other cycle ran on its own deadline; with it only
    # cycles no SYNC could run: the first two (before two SYNCs give the drive their period),
    # those around the dropped one, and the one after the last SYNC
    assert deadline_f > 150, deadline_f
    assert deadline_w <= 6, deadline_w


def test_exact_syncs_are_as_before() -> None:
    """SYNCs on the grid: the SYNC ran the cycle before (it waited 1 ns) and still does; with no
    wait at all every cycle runs on its deadline at the SYNC's instant, to the same effect."""
    waits, frames_w, deadline_w = run(wait=True, jitter_ns=0)
    free, frames_f, deadline_f = run(wait=False, jitter_ns=0)
    assert frames_w == frames_f
    np.testing.assert_array_equal(waits.sim._x, free.sim._x)
    assert deadline_w <= 6 and deadline_f > 390, (deadline_w, deadline_f)


def test_the_wait_is_below_a_plant_step_and_half_a_cycle() -> None:
    drive = DriveNode(1, DriveConfig())
    assert 0 < drive.sync_wait_ns <= min(drive.step_ns, drive.cycle_ns // 2)
