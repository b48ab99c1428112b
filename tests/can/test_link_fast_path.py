"""The link layer's per-frame length (ISO 11898-1 10.4 frame format, 10.5 bit stuffing) and its checks.

``stuffed_bits`` is what the simulated bus times every frame by: it must equal the
bit-by-bit reference for every frame, and an invalid frame must still be refused when
it is sent (ValueError naming the problem), however many valid frames came before.
"""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldbus.can.bits import INTERMISSION_BITS, TAIL_BITS, frame_bits_reference, stuffed_bits
from fieldbus.can.link import SimCanNetwork
from fieldbus.cia301.service import frame
from fieldbus.clock import SimClock

frames = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.just(False), st.just(False)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.just(True), st.just(False)),
    st.tuples(st.integers(0, 0x7FF), st.integers(0, 8), st.just(False), st.just(True)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.integers(0, 8), st.just(True), st.just(True)),
)


@settings(max_examples=400, deadline=None)
@given(frames)
def test_10_5_stuffed_length_equals_the_bit_by_bit_reference(f: tuple) -> None:
    can_id, payload, extended, remote = f
    if remote:
        ref = frame_bits_reference(can_id, remote=True, extended=extended, dlc=payload)
        got = stuffed_bits(can_id, b"", extended, True, payload)
    else:
        ref = frame_bits_reference(can_id, payload, extended=extended)
        got = stuffed_bits(can_id, payload, extended, False, len(payload))
    assert got == ref.stuffed_bits
    assert got + TAIL_BITS + INTERMISSION_BITS == ref.total_bits


@pytest.mark.parametrize(
    ("can_id", "data", "extended", "remote", "dlc", "match"),
    [
        (0x800, b"", False, False, 0, "0x800"),
        (0x100, bytes(9), False, False, 9, "8 data bytes"),
        (0x100, b"\x01", False, False, 3, "DLC 3"),
        (0x100, b"", False, True, 9, "DLC 9"),
        (0x20000000, b"", True, False, 0, "0x20000000"),
    ],
)
def test_invalid_frames_are_refused_even_after_valid_ones(
    can_id: int, data: bytes, extended: bool, remote: bool, dlc: int, match: str
) -> None:
    """Validation runs on a cache miss; a refused frame is never cached as valid."""
    stuffed_bits(0x100, b"\x01", False, False, 1)
    for _ in range(2):
        with pytest.raises(ValueError, match=match):
            stuffed_bits(can_id, data, extended, remote, dlc)


def test_a_frame_the_controller_cannot_send_is_refused_at_send() -> None:
    clock = SimClock()
    net = SimCanNetwork(clock)
    a, b = net.attach("a"), net.attach("b")
    got: list[can.Message] = []
    b.add_receiver(got.append)
    a.send(frame(0x181, b"\x01\x02"))
    with pytest.raises(ValueError, match="0x800"):
        a.send(frame(0x800, b"\x01\x02"))
    clock.run_until_idle()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x181, b"\x01\x02")]
    assert a.pending == 0


_FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
           "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


def _fields(msg: can.Message) -> tuple:
    return tuple(getattr(msg, name) for name in _FIELDS)


@pytest.mark.parametrize(("data", "remote", "dlc"), [(b"", False, None), (b"\x01\x02\x03", False, None),
                                                     (b"", True, 4)])
def test_frames_made_positionally_are_what_python_can_keywords_make(data: bytes, remote: bool,
                                                                    dlc: int | None) -> None:
    """The hot paths build can.Message positionally (cheaper); the fields must be python-can's."""
    expected = can.Message(arbitration_id=0x123, data=data, is_extended_id=False, is_remote_frame=remote,
                           dlc=len(data) if dlc is None else dlc)
    assert _fields(frame(0x123, data, remote=remote, dlc=dlc)) == _fields(expected)


def test_received_copy_carries_sender_time_and_rx_flag() -> None:
    clock = SimClock()
    net = SimCanNetwork(clock)
    a, b = net.attach("a"), net.attach("b")
    got: list[can.Message] = []
    b.add_receiver(got.append)
    sent = can.Message(arbitration_id=0x1ABCDEF, data=b"\x05\x06", is_extended_id=True)
    a.send(sent)
    clock.run_until_idle()
    (rx,) = got
    expected = can.Message(timestamp=rx.timestamp, arbitration_id=0x1ABCDEF, is_extended_id=True,
                           dlc=2, data=b"\x05\x06", channel="a", is_rx=True)
    assert _fields(rx) == _fields(expected) and rx.timestamp > 0.0 and rx is not sent
