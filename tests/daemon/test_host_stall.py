"""The daemon's emulated machine over host stalls: the machine's time stands still, nothing faults.

On wall time the host can stop the process for tens of milliseconds (on this project's
2-core VM a bare busy loop sees 3..50 ms gaps a few times a minute). The emulated drives
and master share one clock (:class:`fieldbus.clock.FrameTimeClock`) that slips over
such a stall, so the master's cycle (CiA 301 SYNC, 7.2.5), the heartbeats both ways
(CiA 301, 7.2.8.3.2: 150 ms / 200 ms consumer times) and the drives' following-error
supervision (CiA 402 0x6065/0x6066) never see it. The stalls here are injected with a
blocking ``time.sleep`` on the loop, which is what a preempted process looks like from
inside; the trace, on wall time, still shows them as gaps between SYNCs.
"""

from __future__ import annotations

import asyncio
import time

import can

from benchmarks.wall_cycle import fast_homing_config
from fieldbus.cia301.cobid import COB_ID_SYNC
from master.commands import MachineState
from servonetd.daemon import Daemon, DaemonOptions

STALLS_S = (0.03, 0.12, 0.25)  # the last one longer than the master's heartbeat consumer time


async def _run_with_stalls() -> dict[str, object]:
    config = fast_homing_config()
    daemon = Daemon(config, DaemonOptions(quiet=True, socketcand_port=None, uplink=False, status_hz=0.0))
    sync_wall_s: list[float] = []

    def on_frame(msg: can.Message, t_s: float) -> None:
        if msg.arbitration_id == COB_ID_SYNC:
            sync_wall_s.append(t_s)

    daemon.bus.add_monitor(on_frame)
    await daemon.start()
    try:
        await asyncio.wait_for(daemon.ready.wait(), 60)
        master = daemon.master
        assert master is not None and daemon.machine_clock is not None
        loop = asyncio.get_running_loop()
        for k, stall_s in enumerate(STALLS_S):
            loop.call_later(0.15 + 0.2 * k, time.sleep, stall_s)
        await master.move({"X1": 0.12, "Y": 0.08}, record=True)
        await master.move({"X1": 0.05, "Y": 0.02}, record=True)
        fe_peak_m = max(ax.figures.peak_m for ax in master.axes.values())
        return {
            "state": master.state, "fault": master.fault_reason, "stalls": daemon.machine_clock.stalls,
            "max_stall_s": daemon.machine_clock.max_stall_s, "slipped_s": daemon.machine_clock.slipped_s,
            "fe_peak_m": fe_peak_m,
            "fe_window_m": min(ax.config.limits.following_error_window_m for ax in master.axes.values()),
            "max_sync_gap_s": max(b - a for a, b in zip(sync_wall_s, sync_wall_s[1:], strict=False)),
        }
    finally:
        await daemon.stop()


def test_host_stalls_up_to_250_ms_reach_neither_heartbeats_nor_following_error_cia301_7_2_8() -> None:
    r = asyncio.run(_run_with_stalls())
    assert r["fault"] == "" and r["state"] is MachineState.OPERATIONAL, r
    # the machine slipped over each injected stall (and perhaps over the host's own ones)
    assert r["stalls"] >= len(STALLS_S), r
    assert r["max_stall_s"] >= 0.9 * max(STALLS_S), r
    assert r["slipped_s"] >= 0.9 * sum(STALLS_S), r
    # (how many cycles a loaded host still makes overrun is a timing figure: it is measured by
    # benchmarks/wall_cycle.py, not asserted here)
    # the moves ran as on a quiet host: the following error stayed far inside its window
    assert r["fe_peak_m"] < 0.8 * r["fe_window_m"], r
    # ... while the wall-time trace still shows the longest stall as a gap between SYNCs
    assert r["max_sync_gap_s"] >= 0.9 * max(STALLS_S), r
