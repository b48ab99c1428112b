"""``servonet run --fault``: a node killed on the running machine is seen through heartbeat loss
(CiA 301, 7.2.8.3.2) and the master's fault reaction follows; every injected fault is in the trace.
The fault times count from the moment the machine is ready, on the machine's clock, which stands
still over host stalls (the bus and the trace keep wall time). A spec that cannot be understood
is refused at start-up, naming the key."""

from __future__ import annotations

import asyncio
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
from daemon_kit import SERVONET

from benchmarks.wall_cycle import fast_homing_config
from fieldbus.faults.spec import parse_faults
from master.commands import MachineState
from servonetd.daemon import Daemon, DaemonOptions

#: How long a wait on the machine's time may take on the wall clock before the test gives up (a
#: machine whose time no longer runs); on a quiet host these waits take about as long as they wait.
WALL_GUARD_S = 120.0


async def _until_machine_time(daemon: Daemon, until_s: float, done: Callable[[], bool] = lambda: False) -> None:
    """Wait until the machine's clock reads ``until_s`` or ``done()``: a verdict on the machine's
    time, whatever the host's load makes of the wall time it takes."""
    clock = daemon.machine_clock
    assert clock is not None

    async def wait() -> None:
        while not done() and clock.now() < until_s:
            await asyncio.sleep(0.01)

    await asyncio.wait_for(wait(), WALL_GUARD_S)


async def _kill_x2(trace: Path) -> dict[str, object]:
    daemon = Daemon(fast_homing_config(), DaemonOptions(
        quiet=True, socketcand_port=None, uplink=False, status_hz=0.0, traces=(trace,),
        faults=parse_faults(["kill:node=X2,at=200ms", "corrupt:id=0x182,count=3"])))
    await daemon.start()
    try:
        await asyncio.wait_for(daemon.ready.wait(), 60)
        master = daemon.master
        assert master is not None and daemon.faults is not None and daemon.machine_clock is not None
        # the kill at 200 ms, the master's heartbeat consumer time (0x1016) for X2 after it
        await _until_machine_time(daemon, daemon.faults.origin_s + 1.0,
                                  lambda: master.state is MachineState.FAULT)
        await _until_machine_time(daemon, daemon.machine_clock.now() + 0.1)
        return {"state": master.state, "reason": master.fault_reason, "injected": daemon.faults.injected,
                "rules": [(r.label, r.count) for r in daemon.faults.rules],
                "axes": {n: ax.state for n, ax in master.axes.items()}}
    finally:
        await daemon.stop()


def test_killed_node_ends_in_heartbeat_loss_fault_and_the_trace_marks_each_fault(tmp_path: Path) -> None:
    trace = tmp_path / "kill.log"
    r = asyncio.run(_kill_x2(trace))
    assert r["state"] is MachineState.FAULT, r
    # the master's TPDO supervision ([bus] missing_tpdo_cycles) sees the kill before its
    # heartbeat consumer (0x1016) would
    assert r["reason"] == "no TPDO1 from X2 for 3 cycles", r
    assert r["injected"] == 4, r  # three corrupted TPDO1 of X2, then the kill
    with can.CanutilsLogReader(str(trace)) as reader:
        frames = list(reader)
    assert sum(1 for m in frames if m.is_error_frame) == 4
    # nothing from X2 (node 2) after its kill: its heartbeat 0x702 and TPDO1 0x182 stop
    kill_t = [m.timestamp for m in frames if m.is_error_frame][-1]
    assert not [m for m in frames if not m.is_error_frame and m.timestamp > kill_t
                and m.arbitration_id in (0x182, 0x702)]


#: From 50 to 300 ms into the plan on the wall clock: over the drop's time, up to the kill's.
STALL_S = 0.25


class _Observed(Daemon):
    """The daemon, noting each injected fault with the machine's time since the plan's install."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.seen: list[tuple[float, str]] = []

    def _on_fault_injected(self, text: str, t_s: float, error_frame: bool) -> None:
        assert self.faults is not None and self.machine_clock is not None
        self.seen.append((self.machine_clock.now() - self.faults.origin_s, text))
        super()._on_fault_injected(text, t_s, error_frame)


async def _faults_over_a_stall() -> tuple[list[tuple[float, str]], float]:
    daemon = _Observed(fast_homing_config(), DaemonOptions(
        quiet=True, socketcand_port=None, uplink=False, status_hz=0.0,
        faults=parse_faults(["drop:id=0x182,at=200ms", "kill:node=X2,at=300ms"])))
    await daemon.start()
    try:
        await asyncio.wait_for(daemon.ready.wait(), 60)
        faults, clock = daemon.faults, daemon.machine_clock
        assert faults is not None and clock is not None
        # the host stops the process (a blocking call on the loop, as a preemption looks from
        # inside) 50 ms into the plan, for longer than the drop's and the kill's times
        stall_at_s = max(0.0, 0.05 - (clock.now() - faults.origin_s))
        asyncio.get_running_loop().call_later(stall_at_s, time.sleep, STALL_S)
        await _until_machine_time(daemon, faults.origin_s + 0.4)
        return daemon.seen, clock.slipped_s
    finally:
        await daemon.stop()


def test_fault_times_count_from_ready_on_the_machines_clock_over_a_host_stall() -> None:
    """Scheduled on the wall clock (as before), both faults came together right after the stall,
    some 50 ms into the machine's time; on the machine's clock they come 200 and 300 ms into it,
    as a real machine, which no host stall stops, would see them."""
    seen, slipped_s = asyncio.run(_faults_over_a_stall())
    assert slipped_s >= 0.9 * STALL_S, (slipped_s, seen)  # the machine's time stood still over the stall
    assert len(seen) == 2, seen
    (drop_s, drop), (kill_s, kill) = seen
    assert "destroyed" in drop and 0.200 <= drop_s < 0.250, seen
    assert "killed" in kill and 0.300 <= kill_s < 0.350, seen


def test_a_bad_fault_spec_exits_2_naming_the_key(tmp_path: Path) -> None:
    for spec, named in (("drop:id=0x181,p=7", "p: probability 7.0 is outside 0..1"),
                        ("kill:node=X9", "node: no node 'X9'")):
        proc = subprocess.run([SERVONET, "run", "--no-socketcand", "--no-mqtt", "--fault", spec],
                              capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert proc.returncode == 2, proc.stderr
        assert named in proc.stderr
