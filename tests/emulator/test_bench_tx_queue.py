"""The bench's CAN controllers have bounded TX queues, as real ones do.

A node whose software keeps sending while its controller cannot transmit (frozen: the fault
language's ``freeze``) fills the queue; a real controller's queue is bounded (SocketCAN's
default ``txqueuelen`` of a CAN interface is 10 frames; python-can's drivers then drop the
frame or block), so the frames beyond it are refused and counted, and the node, thawed, sends
at most that backlog. Unbounded, the master frozen for 100 ms (SYNC, three RPDOs a cycle, its
heartbeat) kept 400 stale frames and flooded the bus with them for 50 ms.
"""

from __future__ import annotations

import tomllib

from emulator.bench import TX_QUEUE_FRAMES, make_bench
from emulator.machine_file import parse_machine
from master.config import default_config_path, replace_in


def _frozen_master_backlog(tx_queue_frames: int | None) -> tuple[int, int, int]:
    """(frames pending at the thaw, frames refused, frames the master sent in the 10 ms after)."""
    data = tomllib.loads(default_config_path().read_text())
    for axis in ("X1", "X2", "Y"):
        data = replace_in(data, f"axes.{axis}.homing.method", 37)
    bench = make_bench(parse_machine(data, "test"), tx_queue_frames=tx_queue_frames)
    port = bench.net.port("master")
    sent_after: list[float] = []
    thawed: list[float] = []
    port.add_tx_listener(lambda msg: sent_after.append(bench.clock.now()) if thawed else None)
    out: list[int] = []

    async def session() -> None:
        await bench.master.boot()
        await bench.master.enable()
        port.freeze()
        await bench.clock.sleep(0.1)
        out.append(port.pending)
        thawed.append(bench.clock.now())
        port.thaw()
        await bench.clock.sleep(0.01)

    bench.run(session())
    burst = sum(1 for t in sent_after if t <= thawed[0] + 0.01)
    return out[0], port.tx_overflows, burst


def test_a_frozen_node_keeps_at_most_its_tx_queue_and_counts_the_rest() -> None:
    pending, refused, burst = _frozen_master_backlog(TX_QUEUE_FRAMES)
    assert pending == TX_QUEUE_FRAMES == 10
    assert refused > 300  # 100 cycles of SYNC + 3 RPDOs, less the 10 kept
    # thawed: the backlog, then at most what 10 ms of cycles send (4 frames a cycle, a heartbeat)
    assert burst <= TX_QUEUE_FRAMES + 10 * 4 + 1


def test_unbounded_the_same_freeze_floods_the_bus() -> None:
    """The contrast (``tx_queue_frames=None``, the bench before the bound): every frame kept."""
    pending, refused, burst = _frozen_master_backlog(None)
    assert refused == 0 and pending > 300
    assert burst > 60  # the bus saturated by the backlog for the whole 10 ms
