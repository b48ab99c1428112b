"""The emulated machine's clock (``FrameTimeClock``): one instant per frame, and slipping over stalls.

A fake base clock stands for wall time, so a host stall is exact and the tests are deterministic.
SYNC is COB-ID 0x080 (CiA 301, 7.2.5).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import can

from fieldbus.clock import Clock, FrameTimeClock, Timer
from fieldbus.local_bus import LocalBus

MS = 1_000_000


def sync() -> can.Message:
    return can.Message(arbitration_id=0x080, is_extended_id=False, data=b"")


class FakeWall(Clock):
    """Wall time that moves only when told to; a sleep may overrun by an injected stall."""

    simulated = False

    def __init__(self) -> None:
        self.t_ns = 0
        self.stall_next_sleep_ns = 0
        #: While set and not open, a sleeper stays asleep (the host has not resumed it yet).
        self.gate: asyncio.Event | None = None

    def now_ns(self) -> int:
        return self.t_ns

    def call_at_ns(self, when_ns: int, callback: Callable[..., Any], *args: Any) -> Timer:
        return Timer(when_ns, callback, args)

    async def sleep_until_ns(self, when_ns: int) -> None:
        if self.gate is not None:
            await self.gate.wait()
        self.t_ns = max(self.t_ns, when_ns) + self.stall_next_sleep_ns
        self.stall_next_sleep_ns = 0
        await asyncio.sleep(0)


def machine(**kw: Any) -> tuple[FakeWall, LocalBus, FrameTimeClock]:
    wall = FakeWall()
    bus = LocalBus(wall)
    return wall, bus, FrameTimeClock(wall, bus, **kw)


def test_a_late_wake_beyond_the_tolerance_is_slipped_within_it_is_kept() -> None:
    wall, _bus, clock = machine(max_gap_s=0.0015, master_cycle_s=0.001, late_wake_tolerance_s=0.0001)

    async def cycle() -> list[int]:
        seen = []
        wall.stall_next_sleep_ns = 50_000  # 50 us late: ordinary jitter, kept
        await clock.sleep_until_ns(1 * MS)
        seen.append(clock.now_ns())
        wall.stall_next_sleep_ns = 20 * MS  # a 20 ms host stall
        await clock.sleep_until_ns(2 * MS)
        seen.append(clock.now_ns())
        await clock.sleep_until_ns(3 * MS)
        seen.append(clock.now_ns())
        return seen

    seen = asyncio.run(cycle())
    assert seen[0] == 1 * MS + 50_000
    assert seen[1] == 2 * MS + 100_000  # the stall is cut to the tolerance
    assert seen[2] == 3 * MS  # and the cycle goes on on its grid
    assert clock.stalls == 1 and clock.slip_ns == 20 * MS - 100_000
    assert clock.max_stall_s == clock.slipped_s
    assert wall.now_ns() == 3 * MS + clock.slip_ns


def test_while_the_master_sleeps_nothing_runs_past_its_wake_up() -> None:
    """After a stall a drive's timer may fire before the master resumes: it must not run the
    cycle that the master's SYNC is due to start."""
    wall, _bus, clock = machine(max_gap_s=0.0015, master_cycle_s=0.001, late_wake_tolerance_s=0.0001)

    async def scenario() -> tuple[int, int]:
        gate = wall.gate = asyncio.Event()

        async def drive_timer() -> int:
            await asyncio.sleep(0)
            wall.t_ns = 1 * MS + 30 * MS  # the stall: wall time is far past the wake-up
            seen = clock.now_ns()
            gate.set()  # the master resumes only now
            return seen

        task = asyncio.ensure_future(drive_timer())
        await clock.sleep_until_ns(1 * MS)
        return await task, clock.now_ns()

    drive_saw, master_saw = asyncio.run(scenario())
    assert drive_saw == 1 * MS
    assert master_saw == 1 * MS
    assert clock.slip_ns == 30 * MS


def test_a_gap_between_readings_beyond_max_gap_is_slipped() -> None:
    wall, _bus, clock = machine(max_gap_s=0.0015)
    assert clock.now_ns() == 0
    wall.t_ns = 1 * MS
    assert clock.now_ns() == 1 * MS
    wall.t_ns = 11 * MS  # 10 ms without a reading: a stall
    assert clock.now_ns() == 1 * MS + 1_500_000
    assert clock.stalls == 1 and clock.slip_ns == 10 * MS - 1_500_000


def test_one_instant_per_frame_every_receiver_reads_the_frames_time() -> None:
    wall, bus, clock = machine()
    port_a, port_b, sender = bus.attach("a"), bus.attach("b"), bus.attach("master")
    seen: list[int] = []

    def receiver(_msg: can.Message) -> None:
        seen.append(clock.now_ns())
        wall.t_ns += 40_000  # each receiver takes 40 us of wall time

    port_a.add_receiver(receiver)
    port_b.add_receiver(receiver)
    wall.t_ns = 5 * MS
    sender.send(sync())
    assert seen == [5 * MS, 5 * MS]


def test_external_master_sync_late_by_a_stall_is_one_period_for_the_drives() -> None:
    """--drives-only: a SYNC up to ``sync_window_periods`` late is on time for the drives; beyond,
    it is a SYNC loss and the drives see it as it is."""
    wall, bus, clock = machine(sync_period_s=0.001, sync_window_periods=50.0)
    drive, master = bus.attach("drive"), bus.attach("external master")
    sync_times: list[int] = []
    drive.add_receiver(lambda _m: sync_times.append(clock.now_ns()))
    for t in (0, 1 * MS, 2 * MS, 32 * MS, 33 * MS, 133 * MS):
        wall.t_ns = t
        master.send(sync())
    assert sync_times[:5] == [0, 1 * MS, 2 * MS, 3 * MS, 4 * MS]  # 30 ms late: on time
    assert sync_times[5] == 104 * MS  # 100 periods late: beyond the window, as it is
    assert clock.stalls == 1


def test_an_in_process_master_keeps_its_rate_no_lag_locks_in() -> None:
    """With the master on this clock the SYNC rule is off: a late SYNC once must not make every
    later SYNC late (a lag that, corrected a second time, halved the machine's rate)."""
    wall, bus, clock = machine(max_gap_s=0.0015, master_cycle_s=0.001, late_wake_tolerance_s=0.0001)
    master = bus.attach("master")
    bus.attach("drive").add_receiver(lambda _m: clock.now_ns())

    async def run() -> int:
        t = 0
        for k in range(200):
            if k == 10:
                wall.stall_next_sleep_ns = 7 * MS
            await clock.sleep_until_ns(t)
            master.send(sync())
            await clock.sleep_until_ns(t + MS // 2)
            t += MS
        return clock.now_ns()

    end = asyncio.run(run())
    assert end == 199 * MS + MS // 2
    assert clock.slip_ns == 7 * MS - 100_000  # one stall, cut to the tolerance, nothing more
    assert wall.now_ns() - end == clock.slip_ns


def test_a_stall_inside_the_masters_work_is_cut_to_a_tenth_of_a_cycle() -> None:
    """Between a wake-up and the next sleep the master reads the clock densely: a gap longer than a
    tenth of a cycle is the host stopping the work, and a 20 ms one must not escape the rule by
    carrying the time out of the cycle's window."""
    wall, _bus, clock = machine(max_gap_s=0.0015, master_cycle_s=0.001, late_wake_tolerance_s=0.0001)

    async def work() -> tuple[int, int, int]:
        await clock.sleep_until_ns(1 * MS)
        t0 = clock.now_ns()
        wall.t_ns += 60_000  # ordinary work: kept
        t1 = clock.now_ns()
        wall.t_ns += 20 * MS  # the host stops the work
        return t0, t1, clock.now_ns()

    t0, t1, t2 = asyncio.run(work())
    assert t1 - t0 == 60_000
    assert t2 - t1 == 100_000
