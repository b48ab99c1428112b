"""Bus capacity of the EtherCAT-like line: the cycle time for N axes and the bus load at a cycle rate.

One LRW datagram carries the whole process image (each axis's RxPDOs then TxPDOs in
separate logical ranges, as :class:`EthercatMaster` lays it out); when it is
longer than one frame can carry (1486 data bytes), it is split into one LRW per
frame, sent back to back. The shortest cycle is the round trip of those frames:
their wire time (preamble+SFD 8, header 14, EtherCAT header 2, datagram header 10,
data, WKC 2, padding to 60, FCS 4, IFG 12 bytes each) plus the forwarding and
cable delays of the line, computed as :class:`EthercatBus` does
(``(2n - 1) * forwarding + 2n * cable`` for n slaves).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from fieldbus.ethercat.bus import DEFAULT_CABLE_DELAY_NS, DEFAULT_FORWARDING_DELAY_NS
from fieldbus.ethercat.frame import (
    DATAGRAM_OVERHEAD_BYTES,
    ECAT_HEADER_BYTES,
    ETH_HEADER_BYTES,
    ETH_MIN_FRAME_BYTES,
    MAX_DATAGRAM_DATA_BYTES,
    wire_bytes,
)


@dataclass(frozen=True)
class EthercatCycle:
    n_axes: int
    image_bytes: int
    frames: int
    frame_bytes: tuple[int, ...]  # each frame as captured (no FCS)
    wire_bytes: int  # all frames, with preamble, FCS and IFG
    wire_time_s: float
    delay_s: float  # forwarding and cable delays of the line
    cycle_time_s: float  # the round trip: the shortest possible cycle
    cycle_rate_hz: float
    bus_load: float  # wire time / cycle period at cycle_rate_hz

    @property
    def payload_efficiency(self) -> float:
        """Process data bytes per wire byte."""
        return self.image_bytes / self.wire_bytes


def ethercat_cycle(
    n_axes: int,
    *,
    rx_pdo_bytes: Sequence[int] = (8, 8),
    tx_pdo_bytes: Sequence[int] = (8, 8),
    bitrate: float = 100e6,
    forwarding_delay_ns: int = DEFAULT_FORWARDING_DELAY_NS,
    cable_delay_ns: int = DEFAULT_CABLE_DELAY_NS,
    cycle_rate_hz: float = 1000.0,
) -> EthercatCycle:
    """Cycle time and load for ``n_axes`` slaves with two 8-byte RxPDOs and TxPDOs each (by default)."""
    if n_axes < 1:
        raise ValueError(f"n_axes={n_axes}: at least one axis")
    image = n_axes * (sum(rx_pdo_bytes) + sum(tx_pdo_bytes))
    sizes: list[int] = []
    left = image
    while left > 0:
        chunk = min(left, MAX_DATAGRAM_DATA_BYTES)
        sizes.append(max(ETH_MIN_FRAME_BYTES, ETH_HEADER_BYTES + ECAT_HEADER_BYTES + DATAGRAM_OVERHEAD_BYTES + chunk))
        left -= chunk
    on_wire = sum(wire_bytes(s) for s in sizes)
    wire_s = on_wire * 8 / bitrate
    delay_s = ((2 * n_axes - 1) * forwarding_delay_ns + 2 * n_axes * cable_delay_ns) * 1e-9
    cycle_s = wire_s + delay_s
    return EthercatCycle(n_axes, image, len(sizes), tuple(sizes), on_wire, wire_s, delay_s, cycle_s,
                         cycle_rate_hz, wire_s * cycle_rate_hz)
