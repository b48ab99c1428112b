"""csp with a master slower than SYNC0: the drive's velocity feed-forward over the real interval.

CiA 402-2 csp: the drive derives its velocity feed-forward from the target's difference over the
interpolation period 0x60C2. When new targets come only every few SYNC0 pulses (a master that
missed cycles, or a host that stalled the emulated line), the difference covers all of them; taken
over one period it would command three times the trajectory's speed for a cycle: a velocity spike,
and on a busy host a following-error fault the trajectory never asked for.
"""

from __future__ import annotations

import struct

from drives.node import DriveConfig, DriveNode
from fieldbus.clock import SimClock
from fieldbus.ethercat.al import AlState
from fieldbus.ethercat.bus import EthercatBus
from fieldbus.ethercat.master import EthercatMaster
from fieldbus.ethercat.node_host import SlaveNodeHost

CYCLE_S = 0.001
RXPDO = struct.Struct("<Hih")
TXPDO = struct.Struct("<Hih")


def csp_line() -> tuple[SimClock, DriveNode, EthercatMaster]:
    clock = SimClock()
    bus = EthercatBus(clock)
    drive = DriveNode(4, DriveConfig(start_position_m=0.02))
    host = SlaveNodeHost(drive, clock)
    bus.attach(host.slave)
    host.start()
    return clock, drive, EthercatMaster(bus)


async def to_preop(m: EthercatMaster) -> None:
    """Scan, address the slaves, set up their mailboxes, PRE-OP (where the PDOs may be mapped)."""
    await m.assign_station_addresses(await m.scan())
    await m.configure_mailboxes()
    await m.request_state(AlState.PRE_OP)


async def to_op_in_csp(m: EthercatMaster) -> None:
    """From PRE-OP: csp (0x6060 = 8), the process data as mapped, SYNC0 at 1 ms, SAFE-OP, OP."""
    await m.sdo_download(0, 0x6060, 0, struct.pack("<b", 8))
    await m.configure_process_data()
    await m.configure_dc()
    await m.configure_sync0(CYCLE_S)
    await m.request_state(AlState.SAFE_OP)
    await m.request_state(AlState.OP)


async def enable_in_csp(m: EthercatMaster) -> int:
    """Bring the line to OP with SYNC0 at 1 ms, the drive enabled in csp; its position in counts."""
    await to_preop(m)
    await to_op_in_csp(m)
    await m.run_cyclic(CYCLE_S, 3)
    start: int = TXPDO.unpack(bytes(m.input_image(0)))[1]
    for cw in (0x06, 0x07, 0x0F):
        m.output_image(0)[:] = RXPDO.pack(cw, start, 0)
        await m.run_cyclic(CYCLE_S, 4)
    return start


def test_feedforward_spreads_a_target_step_over_the_cycles_it_covers() -> None:
    clock, drive, m = csp_line()
    ff: list[tuple[int, float]] = []

    async def main() -> None:
        start = await enable_in_csp(m)
        step = 30  # counts per 3 cycles
        period_ns = round(CYCLE_S * 1e9)
        t0 = (clock.now_ns() // period_ns + 1) * period_ns
        for k in range(60):
            await clock.sleep_until_ns(t0 + k * period_ns)
            if k % 3 == 0:  # two frames of every three are lost: the drive gets every third
                m.output_image(0)[:] = RXPDO.pack(0x0F, start + step * (k // 3 + 1), 0)
                await m.cycle()
            ff.append((k, drive._csp_velocity_ff_m_s))

    clock.run(main())
    peak = max(abs(v) for _k, v in ff[6:])
    speed = 30 / drive.cpm / (3 * CYCLE_S)  # the trajectory's: 30 counts per 3 ms (gain 0x2100 = 1000 per mille)
    assert abs(peak - speed) < 0.15 * speed, (peak, speed)  # not 3 x speed for one cycle


def test_a_master_that_stops_writing_leaves_the_axis_at_its_last_target() -> None:
    """A ramp of csp targets, then none (the master stopped, SYNC0 goes on): the feed-forward
    derived from the last difference lasts no longer than the longest gap the drive bridges,
    and the axis comes to rest on its last target (0x6064 = 0x607A), not a velocity-over-gain
    lag beyond it (20 counts/ms against a position loop of ~150/s: ~130 counts) for ever."""
    clock, drive, m = csp_line()

    async def main() -> tuple[int, int]:
        start = await enable_in_csp(m)
        for k in range(1, 101):
            m.output_image(0)[:] = RXPDO.pack(0x0F, start + 20 * k, 0)
            await m.run_cyclic(CYCLE_S, 1)
        await clock.sleep(0.05)  # no frames (within the SM watchdog): the drive runs on SYNC0 alone
        await m.run_cyclic(CYCLE_S, 2)
        return start + 2000, TXPDO.unpack(bytes(m.input_image(0)))[1]

    target, actual = clock.run(main())
    assert abs(actual - target) <= 3, (actual, target)
