"""CAN bit timing and frame durations, and the process-data capacity of a bus.

The nominal bit time is 1 / bitrate. Segment and prescaler calculation for a
controller clock is python-can's :class:`can.BitTiming` (``from_sample_point``);
this module only reports it in the terms a drive engineer reads (time quanta,
sample point), it does not recompute it.

The CAN side of the capacity table (:mod:`fieldbus.capacity`): the bits of one cycle of N
CiA 402 axes; frame lengths on the bus include the 3 intermission bits.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import can

from fieldbus.can.bits import frame_bits, worst_case_bits
from fieldbus.cia301.cobid import COB_ID_SYNC

STANDARD_BITRATES = (125_000, 250_000, 500_000, 1_000_000)


def nominal_bit_time_s(bitrate: int) -> float:
    if bitrate <= 0:
        raise ValueError(f"bitrate must be positive, got {bitrate}")
    return 1.0 / bitrate


def frame_duration_s(
    can_id: int,
    data: bytes = b"",
    bitrate: int = 1_000_000,
    *,
    extended: bool = False,
    remote: bool = False,
    dlc: int | None = None,
    intermission: bool = True,
) -> float:
    """Time the frame occupies the bus; with ``intermission`` (default) the 3 bits after EOF count."""
    fb = frame_bits(can_id, data, extended=extended, remote=remote, dlc=dlc)
    bits = fb.total_bits if intermission else fb.bits_without_intermission
    return bits * nominal_bit_time_s(bitrate)


@dataclass(frozen=True, slots=True)
class BitTimingReport:
    bitrate: int
    f_clock_hz: int
    brp: int
    tq_s: float  # time quantum
    quanta_per_bit: int  # 1 (sync) + tseg1 + tseg2
    tseg1: int  # propagation + phase segment 1
    tseg2: int  # phase segment 2
    sjw: int
    sample_point_pct: float
    bit_time_s: float


def bit_timing_report(f_clock_hz: int, bitrate: int, sample_point_pct: float = 87.5) -> BitTimingReport:
    """Segments and sample point for a controller clock, as python-can's BitTiming computes them."""
    bt = can.BitTiming.from_sample_point(f_clock=f_clock_hz, bitrate=bitrate, sample_point=sample_point_pct)
    return BitTimingReport(
        bitrate=bt.bitrate,
        f_clock_hz=bt.f_clock,
        brp=bt.brp,
        tq_s=bt.brp / bt.f_clock,  # exact; BitTiming.tq is rounded to whole ns
        quanta_per_bit=bt.nbt,
        tseg1=bt.tseg1,
        tseg2=bt.tseg2,
        sjw=bt.sjw,
        sample_point_pct=bt.sample_point,
        bit_time_s=bt.nbt * bt.brp / bt.f_clock,
    )


# --- the CAN side of the capacity table ----------------------------------------------------------
PDO_BYTES = 8
PDOS_PER_DIRECTION = 2  # two RPDOs and two TPDOs per axis


def typical_pdo_payloads(node_id: int) -> list[tuple[int, bytes]]:
    """The COB-IDs and a typical payload of the 2 RPDO + 2 TPDO of one axis (CiA 402 style).

    RPDO1: Controlword + ModesOfOperation + pad + TargetVelocity-ish; RPDO2: TargetPosition +
    VelocityOffset; TPDO1: Statusword + ... ; TPDO2: PositionActual + VelocityActual. Values are
    a mid-move snapshot (positions around 1.2e6 counts), scaled by node ID so axes differ.
    """
    pos = 1_234_567 + 1009 * node_id
    vel = 52_000 + 31 * node_id
    torque = 315 + node_id
    return [
        (0x200 + node_id, struct.pack("<HbxI", 0x000F, 8, 0)),
        (0x300 + node_id, struct.pack("<ii", pos, vel)),
        (0x180 + node_id, struct.pack("<HbxhH", 0x1237, 8, torque, 0)),
        (0x280 + node_id, struct.pack("<ii", pos - 17, vel - 5)),
    ]


def can_cycle_bits(n_axes: int, *, worst_case: bool) -> int:
    """Bits on the bus for one cycle: SYNC + 2 RPDO + 2 TPDO per axis (intermission included).

    ``worst_case``: every frame at the stuffing bound; else the exact count of the typical payloads.
    """
    if worst_case:
        return worst_case_bits(0, intermission=True) + n_axes * 2 * PDOS_PER_DIRECTION * worst_case_bits(
            PDO_BYTES, intermission=True
        )
    bits = frame_bits(COB_ID_SYNC).total_bits
    for node in range(1, n_axes + 1):
        for cob_id, data in typical_pdo_payloads(node):
            bits += frame_bits(cob_id, data).total_bits
    return bits
