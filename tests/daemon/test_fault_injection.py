"""``servonet run --fault``: a node killed on the running machine is seen through heartbeat loss
(CiA 301, 7.2.8.3.2) and the master's fault reaction follows; every injected fault is in the trace.
A spec that cannot be understood is refused at start-up, naming the key."""

from __future__ import annotations

import asyncio
import subprocess
from pathlib import Path

import can
from daemon_kit import SERVONET

from benchmarks.wall_cycle import fast_homing_config
from fieldbus.faults.spec import parse_faults
from master.commands import MachineState
from servonetd.daemon import Daemon, DaemonOptions


async def _kill_x2(trace: Path) -> dict[str, object]:
    daemon = Daemon(fast_homing_config(), DaemonOptions(
        quiet=True, socketcand_port=None, uplink=False, status_hz=0.0, traces=(trace,),
        faults=parse_faults(["kill:node=X2,at=200ms", "corrupt:id=0x182,count=3"])))
    await daemon.start()
    try:
        await asyncio.wait_for(daemon.ready.wait(), 60)
        master = daemon.master
        assert master is not None
        for _ in range(100):
            await asyncio.sleep(0.01)
            if master.state is MachineState.FAULT:
                break
        await asyncio.sleep(0.1)
        assert daemon.faults is not None
        return {"state": master.state, "reason": master.fault_reason, "injected": daemon.faults.injected,
                "rules": [(r.label, r.count) for r in daemon.faults.rules],
                "axes": {n: ax.state for n, ax in master.axes.items()}}
    finally:
        await daemon.stop()


def test_killed_node_ends_in_heartbeat_loss_fault_and_the_trace_marks_each_fault(tmp_path: Path) -> None:
    trace = tmp_path / "kill.log"
    r = asyncio.run(_kill_x2(trace))
    assert r["state"] is MachineState.FAULT, r
    assert r["reason"] == "heartbeat of X2 lost", r
    assert r["injected"] == 4, r  # three corrupted TPDO1 of X2, then the kill
    with can.CanutilsLogReader(str(trace)) as reader:
        frames = list(reader)
    assert sum(1 for m in frames if m.is_error_frame) == 4
    # nothing from X2 (node 2) after its kill: its heartbeat 0x702 and TPDO1 0x182 stop
    kill_t = [m.timestamp for m in frames if m.is_error_frame][-1]
    assert not [m for m in frames if not m.is_error_frame and m.timestamp > kill_t
                and m.arbitration_id in (0x182, 0x702)]


def test_a_bad_fault_spec_exits_2_naming_the_key(tmp_path: Path) -> None:
    for spec, named in (("drop:id=0x181,p=7", "p: probability 7.0 is outside 0..1"),
                        ("kill:node=X9", "node: no node 'X9'")):
        proc = subprocess.run([SERVONET, "run", "--no-socketcand", "--no-mqtt", "--fault", spec],
                              capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert proc.returncode == 2, proc.stderr
        assert named in proc.stderr
