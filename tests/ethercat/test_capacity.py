"""Bus capacity of the EtherCAT-like line: one LRW for N axes of 2 x 8-byte RxPDOs and TxPDOs."""

from __future__ import annotations

import pytest

from fieldbus.ethercat.capacity import ethercat_cycle
from fieldbus.ethercat.frame import Command, Datagram, EthercatFrame


def test_one_axis_by_hand() -> None:
    """32 bytes of image: 14 + 2 + 12 + 32 = 60 bytes, 84 on the wire = 6.72 us; + 500 ns + 2 x 10 ns."""
    c = ethercat_cycle(1)
    assert c.image_bytes == 32 and c.frames == 1 and c.frame_bytes == (60,)
    assert c.wire_bytes == 84
    assert c.cycle_time_s == pytest.approx(6.72e-6 + 0.52e-6)
    assert c.bus_load == pytest.approx(6.72e-3)


def test_capacity_agrees_with_the_bus_model(make_line) -> None:  # noqa: ANN001
    """The formula is the bus's own timing: the measured round trip of the real LRW frame over 8 slaves."""
    n = 8
    line = make_line(n)
    frame = EthercatFrame([Datagram.logical(Command.LRW, 0x10000, n * 32)])
    c = ethercat_cycle(n)
    assert c.frame_bytes == (frame.length,)
    t0 = line.clock.now_ns()
    assert line.bus.transfer(frame) is not None
    assert round(c.cycle_time_s * 1e9) == line.clock.now_ns() - t0


def test_large_images_split_into_frames_and_load_grows_linearly() -> None:
    """1486 data bytes fit one frame: 46 axes (1472 bytes) take one frame, 47 take two."""
    assert ethercat_cycle(46).frames == 1
    assert ethercat_cycle(47).frames == 2
    c100 = ethercat_cycle(100)
    assert c100.frames == 3
    assert c100.cycle_time_s < 1e-3 and 0.2 < c100.bus_load < 0.4
    with pytest.raises(ValueError, match="n_axes"):
        ethercat_cycle(0)
