"""CAN link layer on simulated time: arbitration (ISO 11898-1 clause 10.4.2.3 / 10.8), queueing,
delivery at end of frame, statistics, and FrameTransport compatibility."""

from __future__ import annotations

import can
import pytest

from fieldbus.can.bits import frame_bits
from fieldbus.can.link import BusEvent, BusEventKind, SimCanBus, SimCanNetwork, arbitration_key
from fieldbus.can.timing import bit_timing_report, frame_duration_s, nominal_bit_time_s
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock
from fieldbus.host import NodeHost

US = 1e-6


def _net(bitrate: int = 1_000_000) -> tuple[SimClock, SimCanNetwork]:
    clock = SimClock()
    return clock, SimCanNetwork(clock, bitrate)


def _recorder(port) -> list[can.Message]:  # noqa: ANN001
    got: list[can.Message] = []
    port.add_receiver(got.append)
    return got


def _ext(can_id: int, data: bytes = b"", remote: bool = False) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=True, is_remote_frame=remote,
                       dlc=len(data))


def test_lowest_identifier_wins_arbitration() -> None:
    """ISO 11898-1 10.8: frames queued by several nodes while the bus is idle go out lowest ID first."""
    clock, net = _net()
    a, b, c, sniffer = (net.attach(n) for n in ("a", "b", "c", "sniffer"))
    got = _recorder(sniffer)
    a.send(frame(0x181, b"\x01\x02"))
    b.send(frame(0x080))
    c.send(frame(0x701, b"\x05"))
    clock.run_until_idle()
    assert [m.arbitration_id for m in got] == [0x080, 0x181, 0x701]
    # back to back: each next frame starts after the previous one's 3 intermission bits
    t = 0.0
    for m in got:
        fb = frame_bits(m.arbitration_id, bytes(m.data))
        assert m.timestamp == pytest.approx(t + fb.bits_without_intermission * US)
        t += fb.total_bits * US


def test_base_frame_beats_extended_frame_with_same_top_bits() -> None:
    """ISO 11898-1 10.4.2.3: base RTR/IDE are dominant where extended SRR/IDE are recessive."""
    clock, net = _net()
    a, b, sniffer = net.attach("a"), net.attach("b"), net.attach("sniffer")
    got = _recorder(sniffer)
    a.send(_ext(0x123 << 18))  # extended, same top 11 bits as base 0x123
    b.send(frame(0x123, remote=True, dlc=0))  # even a base *remote* frame wins (IDE dominant)
    clock.run_until_idle()
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(0x123, False), (0x123 << 18, True)]
    assert arbitration_key(0x123, False, True) < arbitration_key(0x123 << 18, True, False)


def test_data_frame_beats_remote_frame_of_same_id() -> None:
    """ISO 11898-1 10.4.2.3: RTR is dominant in a data frame, recessive in a remote frame."""
    clock, net = _net()
    a, b, sniffer = net.attach("a"), net.attach("b"), net.attach("sniffer")
    got = _recorder(sniffer)
    a.send(frame(0x705, remote=True, dlc=1))
    b.send(frame(0x705, b"\x05"))
    a.send(_ext(0x55, remote=True))
    b.send(_ext(0x55))
    clock.run_until_idle()
    assert [(m.is_extended_id, m.is_remote_frame) for m in got] == [
        (True, False), (True, True), (False, False), (False, True)
    ]


def test_controller_tx_queue_is_priority_ordered() -> None:
    """A controller offers its highest-priority pending frame (several TX mailboxes), FIFO per ID."""
    clock, net = _net()
    a, sniffer = net.attach("a"), net.attach("sniffer")
    got = _recorder(sniffer)
    a.send(frame(0x400, b"\x01"))  # starts at once: the bus is idle
    clock.advance(10 * US)  # now 0x400 is on the wire
    a.send(frame(0x300, b"\x01"))
    a.send(frame(0x200, b"\x01"))
    a.send(frame(0x200, b"\x02"))
    clock.run_until_idle()
    assert [(m.arbitration_id, m.data[0]) for m in got] == [(0x400, 1), (0x200, 1), (0x200, 2), (0x300, 1)]


def test_frame_waits_for_bus_idle_and_delivery_is_at_end_of_frame() -> None:
    """Delivery at end of EOF to every other port, timestamp = delivery time; the sender gets none."""
    clock, net = _net(500_000)
    a, b, c = net.attach("a"), net.attach("b"), net.attach("c")
    got_a, got_b, got_c = _recorder(a), _recorder(b), _recorder(c)
    confirmed: list[tuple[float, int]] = []
    a.add_tx_listener(lambda m: confirmed.append((clock.now(), m.arbitration_id)))
    first = frame(0x181, bytes.fromhex("37021027"))
    a.send(first)
    clock.advance(20 * US)
    b.send(frame(0x182, b"\x00"))  # bus busy: waits for the end of the first frame's intermission
    clock.run_until_idle()
    bit = nominal_bit_time_s(500_000)
    end1 = 79 * bit  # 0x181 37 02 10 27: 79 bits SOF..EOF
    fb2 = frame_bits(0x182, b"\x00")
    assert got_a and [m.arbitration_id for m in got_a] == [0x182]
    assert [m.timestamp for m in got_b] == [pytest.approx(end1)]
    assert [m.arbitration_id for m in got_c] == [0x181, 0x182]
    assert got_c[1].timestamp == pytest.approx(end1 + 3 * bit + fb2.bits_without_intermission * bit)
    assert confirmed == [(pytest.approx(end1), 0x181)]
    assert got_b[0].channel == "a" and got_b[0].is_rx


def test_statistics_load_latency_counts() -> None:
    """Bus load over a window, per-ID latency (queue to delivery), frames and bits counted."""
    clock, net = _net()
    master, _drive = net.attach("master"), net.attach("drive")
    sync_bits = frame_bits(0x080).total_bits  # 51
    pdo_bits = frame_bits(0x201, bytes(8)).total_bits

    def cycle() -> None:
        master.send(frame(0x201, bytes(8)))
        master.send(frame(0x080))
        clock.call_later(1e-3, cycle)

    clock.call_at(0.0, cycle)
    clock.advance_to(0.0105)  # cycles at 0..10 ms: 11 cycles, last completes before 10.5 ms
    assert net.frames == 22 and net.stats()["frames"] == 22
    assert net.bits == 11 * (sync_bits + pdo_bits)
    busy_per_cycle_s = (sync_bits + pdo_bits) * US
    assert net.bus_load(0.0, 0.010) == pytest.approx(10 * busy_per_cycle_s / 0.010)
    sync = net.latency(0x080)
    assert sync.count == 11
    assert sync.min_s == pytest.approx((sync_bits - 3) * US)  # SYNC wins arbitration: only its own bits
    pdo = net.latency(0x201)
    assert pdo.min_s == pytest.approx((sync_bits + pdo_bits - 3) * US)  # waits for the SYNC
    assert pdo.max_s == pdo.mean_s == pdo.min_s
    with pytest.raises(KeyError, match="0x7FF"):
        net.latency(0x7FF)


def test_node_host_attaches_unchanged() -> None:
    """A NodeHost-hosted object runs over a SimCanPort as over any FrameTransport."""

    class Echo:
        def on_frame(self, msg: can.Message, now_ns: int) -> list[can.Message]:
            if msg.arbitration_id == 0x201:
                return [frame(0x181, bytes(msg.data))]
            return []

        def process(self, now_ns: int) -> list[can.Message]:
            return []

        def next_deadline_ns(self) -> int | None:
            return None

    clock, net = _net()
    master, drive = net.attach("master"), net.attach("drive")
    NodeHost(Echo(), clock, drive).start()
    got = _recorder(master)
    master.send(frame(0x201, b"\x11\x22"))
    clock.run_until_idle()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x181, b"\x11\x22")]


def test_monitor_sees_every_delivered_frame() -> None:
    clock, net = _net()
    a, _ = net.attach("a"), net.attach("b")
    events: list[BusEvent] = []
    net.add_monitor(events.append)
    a.send(frame(0x100, b"\x01"))
    a.send(frame(0x101, b"\x02"))
    clock.run_until_idle()
    assert [e.kind for e in events] == [BusEventKind.FRAME, BusEventKind.FRAME]
    assert [e.message.arbitration_id for e in events if e.message] == [0x100, 0x101]
    assert all(e.port == "a" for e in events)


def test_python_can_bus_adapter() -> None:
    """SimCanBus is a can.BusABC: send() and a non-blocking recv()."""
    clock, net = _net()
    bus_a, bus_b = SimCanBus(net.attach("a")), SimCanBus(net.attach("b"))
    assert isinstance(bus_a, can.BusABC)
    bus_a.send(frame(0x123, b"\xAA"))
    assert bus_b.recv(timeout=0) is None  # not yet on the bus: time has not passed
    clock.run_until_idle()
    msg = bus_b.recv(timeout=0)
    assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\xAA"
    assert bus_a.recv(timeout=0) is None
    bus_a.shutdown()
    bus_b.shutdown()


def test_attach_twice_names_the_port() -> None:
    _, net = _net()
    net.attach("drive1")
    with pytest.raises(ValueError, match="drive1"):
        net.attach("drive1")


@pytest.mark.parametrize(("bitrate", "bit_s"), [(125_000, 8e-6), (250_000, 4e-6), (500_000, 2e-6), (1_000_000, 1e-6)])
def test_nominal_bit_time_and_frame_duration(bitrate: int, bit_s: float) -> None:
    """Bit time = 1/bitrate; SYNC (51 bits on the bus incl. intermission) lasts 51 bit times."""
    assert nominal_bit_time_s(bitrate) == pytest.approx(bit_s)
    assert frame_duration_s(0x080, b"", bitrate) == pytest.approx(51 * bit_s)
    assert frame_duration_s(0x080, b"", bitrate, intermission=False) == pytest.approx(48 * bit_s)


def test_bit_timing_report_from_python_can() -> None:
    """80 MHz clock, 1 Mbit/s, 87.5 %: BRP 5 -> 16 quanta of 62.5 ns, TSEG1 13, TSEG2 2."""
    r = bit_timing_report(80_000_000, 1_000_000, 87.5)
    assert (r.brp, r.quanta_per_bit, r.tseg1, r.tseg2) == (5, 16, 13, 2)
    assert r.tq_s == pytest.approx(62.5e-9)
    assert r.sample_point_pct == pytest.approx(87.5)
    assert r.bit_time_s == pytest.approx(1e-6)
