"""A SYNC a little late (a frame was on the wire when it was due, CiA 301 7.2.5: SYNC is a
frame like any other and waits for the bus) must not cost the plant time: the drive's cycle
already ran to the expected instant, and its synchronisation keeps the grid. Re-locking to the
late SYNC dropped the part-step between, one plant step of motion missing at every such SYNC."""

from __future__ import annotations

from drives.node import DriveConfig, DriveNode
from fieldbus.cia301.nmt import NmtCommand, NmtMaster
from fieldbus.cia301.service import frame

MS = 1_000_000
LATE_NS = 38_000  # the late SYNC of the default gantry: a heartbeat on the wire at its instant


def run(late_every: int, sync_count: int = 200) -> tuple[DriveNode, int]:
    """SYNC every 1 ms (every ``late_every``-th one LATE_NS late); each deadline the drive names
    taken in time order. Returns the drive and the instant of the last SYNC's grid point."""
    drive = DriveNode(1, DriveConfig(start_position_m=0.02))
    drive.boot(0)
    drive.on_frame(NmtMaster().command(NmtCommand.START, 1), 0)
    sync = frame(0x080)
    now = 0
    for k in range(1, sync_count + 1):
        at = k * MS + (LATE_NS if late_every and k % late_every == 0 else 0)
        while (d := drive.next_deadline_ns()) is not None and d <= at:
            now = d
            drive.process(now)
        now = at
        drive.on_frame(sync, now)
    return drive, sync_count * MS


def test_late_syncs_cost_the_plant_no_time() -> None:
    """Twenty SYNCs 38 us late in 200 ms: the plant's time is the grid's, to within a step
    (it lost 20 x 38 us = 0.76 ms when the drive re-locked to each late SYNC)."""
    drive, grid_ns = run(late_every=10)
    step_s = drive.sim.plant_step_s
    plant_s = drive.sim.truth().time_s
    assert abs(plant_s - grid_ns / 1e9) <= step_s, (plant_s, grid_ns / 1e9)


def test_a_sync_later_than_a_step_still_relocks_the_grid() -> None:
    """A SYNC later than a plant step is a new phase: the drive locks to it (the plant runs
    on to it as before), so its cycles follow the master's."""
    drive, _ = run(late_every=0, sync_count=50)
    late = 50 * MS + MS + drive.step_ns * 3
    while (d := drive.next_deadline_ns()) is not None and d <= late:
        drive.process(d)
    drive.on_frame(frame(0x080), late)
    assert drive.t_ns == late
