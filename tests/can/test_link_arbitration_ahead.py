"""Back-to-back frames: the next arbitration at the end of the intermission (ISO 11898-1 10.4.6).

``SimCanNetwork`` runs the arbitration that follows a frame at once, for the instant the bus
goes idle, when nothing can happen before that instant (no timer due, the clock's advance
reaching it). These tests pin down that this is invisible: a frame queued by a timer due
exactly at the idle instant, or by a caller between two advances, still contends, and the
frame times are those of an arbitration run at the instant itself.
"""

from __future__ import annotations

import can

from fieldbus.can.bits import INTERMISSION_BITS, TAIL_BITS, stuffed_bits
from fieldbus.can.link import SimCanNetwork
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock

BIT_NS = 1_000  # 1 Mbit/s


def _frame_ns(msg: can.Message) -> int:
    """SOF to end of EOF (delivery), ns."""
    data = bytes(msg.data)
    return (stuffed_bits(msg.arbitration_id, data, False, False, len(data)) + TAIL_BITS) * BIT_NS


def _bus() -> tuple[SimClock, SimCanNetwork, list[tuple[int, int]]]:
    clock = SimClock()
    net = SimCanNetwork(clock, bitrate=1_000_000)
    seen: list[tuple[int, int]] = []
    net.attach("sink").add_receiver(lambda m: seen.append((round(m.timestamp * 1e9), m.arbitration_id)))
    return clock, net, seen


def test_back_to_back_frames_follow_at_the_intermission() -> None:
    """Two queued frames: the second starts 3 bits (intermission) after the first's EOF."""
    clock, net, seen = _bus()
    a = net.attach("a")
    first, second = frame(0x300, b"\x01\x02"), frame(0x301, b"\x03")
    a.send(first)
    a.send(second)
    clock.advance(0.001)
    t1 = _frame_ns(first)
    assert seen == [(t1, 0x300), (t1 + INTERMISSION_BITS * BIT_NS + _frame_ns(second), 0x301)]


def test_frame_queued_by_a_timer_at_the_idle_instant_contends() -> None:
    """A timer due exactly when the bus goes idle queues a higher-priority frame: it wins."""
    clock, net, seen = _bus()
    a, b = net.attach("a"), net.attach("b")
    first = frame(0x300, b"\x01\x02")
    idle_ns = _frame_ns(first) + INTERMISSION_BITS * BIT_NS
    clock.call_at_ns(idle_ns, lambda: b.send(frame(0x100)))
    a.send(first)
    a.send(frame(0x301, b"\x03"))
    clock.advance(0.001)
    assert [cid for _, cid in seen] == [0x300, 0x100, 0x301]


def test_frame_queued_just_after_the_idle_instant_waits() -> None:
    """One nanosecond later the arbitration has been decided: the queued frame goes first."""
    clock, net, seen = _bus()
    a, b = net.attach("a"), net.attach("b")
    first = frame(0x300, b"\x01\x02")
    idle_ns = _frame_ns(first) + INTERMISSION_BITS * BIT_NS
    clock.call_at_ns(idle_ns + 1, lambda: b.send(frame(0x100)))
    a.send(first)
    a.send(frame(0x301, b"\x03"))
    clock.advance(0.001)
    assert [cid for _, cid in seen] == [0x300, 0x301, 0x100]


def test_frame_sent_between_two_advances_contends() -> None:
    """The clock stopped between the EOF and the idle instant: a caller's frame still contends."""
    clock, net, seen = _bus()
    a, b = net.attach("a"), net.attach("b")
    first = frame(0x300, b"\x01\x02")
    a.send(first)
    a.send(frame(0x301, b"\x03"))
    clock.advance_to_ns(_frame_ns(first))  # the first frame is delivered, the bus not yet idle
    b.send(frame(0x100))
    clock.advance(0.001)
    assert [cid for _, cid in seen] == [0x300, 0x100, 0x301]
