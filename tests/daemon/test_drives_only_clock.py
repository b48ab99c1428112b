"""``servonet run --drives-only``: the drives keep wall time against an external master (issue 12, defect 3).

An external master runs on wall time; CiA 301's SYNC (7.2.5) and heartbeat (7.2.8.3.2) timing
it relies on is on that time. Before: the daemon's machine clock applied the slip rules made
for a master in the process to idle drives (which read the clock only at their timers, so every
gap between heartbeats counted as a "stall") and re-gridded an external 10 ms SYNC onto the
machine file's 1 ms cycle: measured, 5 s of wall time were 1.8 s of machine time idle and 0.5 s
with a 10 ms SYNC. Now the machine's time is wall time there, and what the host costs is
measured by a loop-lag monitor, per second, without touching any clock.
"""

from __future__ import annotations

import asyncio
import time

import can

from fieldbus.cia301.cobid import COB_ID_SYNC
from master.config import default_config_path, load_config
from servonetd.daemon import Daemon, DaemonOptions
from servonetd.host_lag import LagWindow

MS = 1_000_000


def _daemon() -> Daemon:
    return Daemon(load_config(default_config_path()),
                  DaemonOptions(drives_only=True, quiet=True, socketcand_port=None, uplink=False,
                                status_hz=0.0, gc_interval_s=0.0))


async def _idle_then_sync(sync_period_s: float, idle_s: float, synced_s: float,
                          stall_s: float) -> dict[str, object]:
    daemon = _daemon()
    await daemon.start()
    try:
        mc = daemon.machine_clock
        assert mc is not None
        await asyncio.sleep(idle_s)  # no master: only the drives' own timers read the clock
        idle_slip_ns = mc.slip_ns
        master = daemon.bus.attach("external master")
        sync = can.Message(arbitration_id=COB_ID_SYNC, is_extended_id=False, data=b"")
        loop = asyncio.get_running_loop()
        loop.call_later(synced_s / 2, time.sleep, stall_s)  # the host stops the process
        end = loop.time() + synced_s
        while loop.time() < end:
            master.send(sync)
            await asyncio.sleep(sync_period_s)
        wall_before_ns = daemon.clock.now_ns()
        machine_ns = mc.now_ns()
        wall_after_ns = daemon.clock.now_ns()
        return {"idle_slip_ns": idle_slip_ns, "slip_ns": mc.slip_ns, "stalls": mc.stalls,
                "on_wall_time": wall_before_ns <= machine_ns <= wall_after_ns,
                "lag_longest_ns": daemon.host_lag.longest_ns, "lag_lost_ns": daemon.host_lag.total_lost_ns}
    finally:
        await daemon.stop()


def test_drives_only_machine_time_is_wall_time_idle_and_under_a_10_ms_sync() -> None:
    r = asyncio.run(_idle_then_sync(0.010, idle_s=0.5, synced_s=0.6, stall_s=0.06))
    assert r["idle_slip_ns"] == 0
    assert r["slip_ns"] == 0 and r["stalls"] == 0 and r["on_wall_time"]
    # the 60 ms stall the host made is not hidden: the loop-lag monitor saw it, whole
    assert isinstance(r["lag_longest_ns"], int) and r["lag_longest_ns"] >= 55 * MS
    assert isinstance(r["lag_lost_ns"], int) and r["lag_lost_ns"] >= r["lag_longest_ns"]


def test_status_line_names_the_external_masters_sync_period_and_its_jitter() -> None:
    daemon = _daemon()  # not started: the status line of its bus statistics alone
    sync = can.Message(arbitration_id=COB_ID_SYNC, is_extended_id=False, data=b"")
    t_s = 0.0
    for k in range(101):  # a 10 ms SYNC, every fourth 0.2 ms late
        daemon.stats.monitor(sync, t_s + (0.0002 if k % 4 == 1 else 0.0))
        t_s += 0.010
    line = daemon.status_line()
    # jitter against the master's own period (before: against the file's 1 ms cycle, ~9 ms)
    assert "SYNC 10.00 ms, jitter p99 200 us" in line, line
    assert "host lag: measuring" in line


def test_lag_window_counts_each_wall_second_stalls_lost_time_longest() -> None:
    w = LagWindow(threshold_ns=2 * MS)
    due = 0
    for late_ms in (0, 1, 30, 0, 5, 0):  # 5 ms wake-ups, two of them stalls (1 ms is asyncio's own)
        due += 5 * MS
        w.observe(due, due + late_ms * MS)
        due += late_ms * MS
    assert w.last_second is None and w.total_stalls == 2 and w.total_lost_ns == 35 * MS
    w.observe(1_200 * MS, 1_200 * MS)  # the next second begins: the first one closes
    first = w.last_second
    assert first is not None and (first.stalls, first.lost_ns, first.longest_ns) == (2, 35 * MS, 30 * MS)
    assert "35.0 ms in the last s (2 stalls > 2 ms, longest 30.0 ms" in w.describe()
