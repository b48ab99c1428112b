"""ISO 11898-1:2015 clause 12.1.4 fault confinement (rules a..l; Bosch CAN 2.0 part B section 8)."""

from __future__ import annotations

import can
import pytest

from fieldbus.can.bits import frame_bits
from fieldbus.can.confinement import (
    ErrorCounters,
    ErrorKind,
    ErrorState,
    error_flag_start_bit,
)
from fieldbus.can.link import BusEvent, BusEventKind, SimCanNetwork
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock
from fieldbus.faults.link import FaultInjector
from fieldbus.faults.rules import IdFilter

US = 1e-6
ACTIVE, PASSIVE, BUS_OFF = ErrorState.ERROR_ACTIVE, ErrorState.ERROR_PASSIVE, ErrorState.BUS_OFF


def test_counter_rules_unit() -> None:
    """Rules a, b, c, c1, g, h and the state limits 127 / 255 on one controller."""
    c = ErrorCounters()
    for expected in (8, 16, 24):
        c.transmit_error(ErrorKind.BIT)  # rule c: +8
        assert c.tec == expected
    c.transmit_success()  # rule g: -1
    assert c.tec == 23
    c.receive_error()  # rule a: +1
    c.receive_error(first_to_detect=True)  # rules a + b: +1 +8
    assert c.rec == 10
    c.receive_success()  # rule h: -1
    assert c.rec == 9
    c = ErrorCounters(tec=120)
    c.transmit_error(ErrorKind.FORM)
    assert (c.tec, c.state) == (128, PASSIVE)  # > 127
    c.transmit_error(ErrorKind.ACK)  # exception c1: passive + ACK error, no dominant bit seen
    assert c.tec == 128
    c.transmit_error(ErrorKind.ACK, dominant_during_passive_flag=True)
    assert c.tec == 136
    c.transmit_success()
    assert (c.tec, c.state) == (135, PASSIVE)
    c = ErrorCounters(rec=130, state=PASSIVE)
    c.receive_success()  # rule h: REC > 127 -> 119..127
    assert (c.rec, c.state) == (119, ACTIVE)
    c = ErrorCounters(tec=248, state=PASSIVE)
    c.transmit_error(ErrorKind.BIT)
    assert (c.tec, c.state) == (256, BUS_OFF)  # > 255
    c.recessive_sequences(127)
    assert c.state is BUS_OFF
    c.recessive_sequences(1)  # rule l: 128 occurrences of 11 recessive bits
    assert (c.tec, c.rec, c.state) == (0, 0, ACTIVE)


def _scenario() -> tuple[SimClock, SimCanNetwork, FaultInjector, list[BusEvent]]:
    clock = SimClock()
    inj = FaultInjector(seed=0)
    net = SimCanNetwork(clock, 1_000_000, faults=inj)
    events: list[BusEvent] = []
    net.add_monitor(events.append)
    return clock, net, inj, events


def test_transmitter_to_error_passive_to_bus_off_and_back() -> None:
    """A transmitter hit by 32 bit errors in a row (rule c, +8 each):

    error  1..15: TEC 8..120, error-active
    error 16:     TEC 128 -> error-passive (> 127)
    error 17..31: TEC 136..248, error-passive (8 bits suspend transmission after each)
    error 32:     TEC 256 -> bus-off (> 255)
    Receivers b, c: REC +1 per error (rule a) -> 32 each, error-active.
    Bus-off: a neither sends nor receives; after 128 x 11 recessive bits (1408 us at 1 Mbit/s on an
    idle bus) it is error-active with TEC = REC = 0 (rule l), its frame goes out (TEC stays 0,
    receivers' REC 32 -> 31 by rule h).
    """
    clock, net, inj, events = _scenario()
    a, b, c = net.attach("a"), net.attach("b"), net.attach("c")
    inj.inject_error(ErrorKind.BIT, IdFilter.of(0x181), bit_position=10, max_count=32)
    got_b: list[can.Message] = []
    b.add_receiver(got_b.append)
    a.send(frame(0x181, b"\x01"))
    tecs: list[int] = []
    states: list[ErrorState] = []
    net.add_monitor(lambda e: (tecs.append(a.tec), states.append(a.state)) if e.kind is BusEventKind.ERROR_FRAME else None)
    clock.run_until_idle()
    assert tecs == [8 * k for k in range(1, 33)]
    assert states == [ACTIVE] * 15 + [PASSIVE] * 16 + [BUS_OFF]
    transitions = [e.text.split(" (")[0] for e in events if e.kind is BusEventKind.STATE and e.port == "a"]
    assert transitions == ["error-active -> error-passive", "error-passive -> bus-off", "bus-off -> error-active"]
    # error frames: flag at bit 11, +14 +3 bits; 16 passive retries (errors 16..31 leave a passive) add 8 each
    per_error = 11 + 14 + 3  # SOF..bit 10, flag + delimiter, intermission
    sof_32 = 31 * per_error + 16 * 8  # suspend transmission (8 bits) after errors 16..31
    t_bus_off_flag = sof_32 + 11
    off = next(e for e in events if e.kind is BusEventKind.STATE and "-> bus-off" in e.text)
    assert off.t_s == pytest.approx(t_bus_off_flag * US)
    back = next(e for e in events if e.kind is BusEventKind.STATE and "bus-off ->" in e.text)
    assert back.t_s == pytest.approx(off.t_s + (6 + 128 * 11) * US)  # counted from the end of the flag
    assert (a.tec, a.rec, a.state) == (0, 0, ACTIVE)
    assert (b.rec, c.rec) == (31, 31)
    assert len(got_b) == 1 and got_b[0].timestamp == pytest.approx(
        back.t_s + frame_bits(0x181, b"\x01").bits_without_intermission * US
    )


def test_first_receiver_to_detect_counts_nine() -> None:
    """Rule a + b: the receiver that detects a CRC error alone gets +1 +8; the others (who see its
    flag in the EOF as a form error) +1; the transmitter +8 (rule c).

    After 15 such errors: b REC = 135 (error-passive from the 15th: 14 x 9 = 126 was still active),
    c REC = 15, a TEC = 120. Then the frame gets through: a TEC 119 (rule g), b REC -> 119 and
    error-active again (rule h), c REC 14.
    """
    clock, net, inj, events = _scenario()
    a, b, c = net.attach("a"), net.attach("b"), net.attach("c")
    inj.corrupt(IdFilter.of(0x181), detected_by="b", max_count=15)
    b_recs: list[tuple[int, ErrorState]] = []
    net.add_monitor(lambda e: b_recs.append((b.rec, b.state)) if e.kind is BusEventKind.ERROR_FRAME else None)
    a.send(frame(0x181, b"\x01"))
    clock.run_until_idle()
    assert [r for r, _ in b_recs] == [9 * k for k in range(1, 16)]
    assert [s for _, s in b_recs] == [ACTIVE] * 14 + [PASSIVE]
    assert (a.tec, b.rec, c.rec) == (119, 119, 14)
    assert b.state is ACTIVE


def test_lone_node_ack_error_stops_at_tec_128() -> None:
    """Rule c exception 1: alone on the bus, a node's TEC climbs by 8 per ACK error to 128 (passive),
    then stays at 128 however often it retries."""
    clock = SimClock()
    net = SimCanNetwork(clock)
    a = net.attach("a")
    a.send(frame(0x701, b"\x00"))
    clock.advance(0.010)
    assert (a.tec, a.state) == (128, PASSIVE)
    assert net.error_frames > 16
    assert net.frames == 0


def test_error_frame_bus_time_and_retransmission() -> None:
    """A stuff error detected at bit 20: flag from bit 21, 6 flag + 8 delimiter + 3 intermission;
    the frame is retransmitted right after and delivered; the bus time is accounted."""
    clock, net, inj, events = _scenario()
    a, b = net.attach("a"), net.attach("b")
    inj.inject_error(ErrorKind.STUFF, IdFilter.of(0x201), bit_position=20, max_count=1)
    got: list[can.Message] = []
    b.add_receiver(got.append)
    a.send(frame(0x201, bytes(8)))
    clock.run_until_idle()
    fb = frame_bits(0x201, bytes(8))
    err = [e for e in events if e.kind is BusEventKind.ERROR_FRAME]
    assert len(err) == 1 and err[0].t_s == pytest.approx(21 * US)
    assert err[0].message is not None and err[0].message.is_error_frame
    assert err[0].original is not None and err[0].original.arbitration_id == 0x201
    assert got[0].timestamp == pytest.approx((21 + 14 + 3 + fb.bits_without_intermission) * US)
    assert net.bits == 21 + 14 + 3 + fb.total_bits
    assert (a.tec, b.rec) == (7, 0)  # +8 then -1; +1 then -1
    assert net.frames == 1 and net.error_frames == 1


def test_error_passive_transmitter_suspends_transmission() -> None:
    """ISO 11898-1 10.4.6 / 12.1.4: an error-passive transmitter waits 8 bits after intermission,
    so another node's lower-priority frame gets the bus in between."""
    clock = SimClock()
    net = SimCanNetwork(clock)
    a, b, sniffer = net.attach("a"), net.attach("b"), net.attach("sniffer")
    a.counters = ErrorCounters(tec=200, state=PASSIVE)
    got: list[can.Message] = []
    sniffer.add_receiver(got.append)
    a.send(frame(0x100, b"\x01"))
    a.send(frame(0x101, b"\x01"))
    b.send(frame(0x200, b"\x01"))
    clock.run_until_idle()
    assert [m.arbitration_id for m in got] == [0x100, 0x200, 0x101]
    assert a.tec == 198


def test_bus_off_node_neither_sends_nor_receives() -> None:
    """A bus-off controller takes no part in bus activity until it has recovered (rule l)."""
    clock = SimClock()
    net = SimCanNetwork(clock)
    a, _b, c = net.attach("a"), net.attach("b"), net.attach("c")
    c.counters = ErrorCounters(tec=256, state=BUS_OFF)
    got_c: list[can.Message] = []
    c.add_receiver(got_c.append)
    c.send(frame(0x100, b"\x01"))  # kept in its queue
    for k in range(5):  # keep the bus busy: recovery needs 128 sequences of 11 recessive bits
        clock.call_at(k * 100 * US, a.send, frame(0x300, bytes([k])))
    clock.advance(0.0005)
    assert got_c == [] and c.state is BUS_OFF and c.pending == 1
    clock.run_until_idle()
    assert c.state is ACTIVE and c.pending == 0
    assert got_c == []  # everything a sent was before recovery


def test_passive_transmitter_ack_error_lets_receivers_accept() -> None:
    """A passive transmitter's recessive error flag after a missing ACK is invisible to receivers:
    they accept the frame, and the retransmission reaches them a second time."""
    clock, net, inj, events = _scenario()
    a, b = net.attach("a"), net.attach("b")
    a.counters = ErrorCounters(tec=140, state=PASSIVE)
    inj.inject_error(ErrorKind.ACK, IdFilter.of(0x181), max_count=1)
    got: list[can.Message] = []
    b.add_receiver(got.append)
    a.send(frame(0x181, b"\x01"))
    clock.run_until_idle()
    assert len(got) == 2
    assert a.tec == 139  # exception c1 (no +8), then -1 for the successful retry


@pytest.mark.parametrize(
    ("kind", "pos", "flag_bit"),
    [(ErrorKind.BIT, 3, 4), (ErrorKind.STUFF, 40, 41), (ErrorKind.CRC, None, 103), (ErrorKind.ACK, None, 102),
     (ErrorKind.FORM, None, 101), (ErrorKind.EOF_LAST_BIT, None, 110)],
)
def test_error_flag_position(kind: ErrorKind, pos: int | None, flag_bit: int) -> None:
    """ISO 11898-1 10.11: the flag starts at the bit after detection; a CRC error after the ACK delimiter.
    Frame with a 100-bit stuffed region: CRC delimiter = bit 100, ACK slot 101, ACK delimiter 102, EOF 103..109."""
    assert error_flag_start_bit(kind, 100, pos) == flag_bit


def test_form_error_outside_fixed_fields_is_refused() -> None:
    with pytest.raises(ValueError, match="form error"):
        error_flag_start_bit(ErrorKind.FORM, 100, 50)
