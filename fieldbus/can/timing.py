"""CAN bit timing and frame durations, and the process-data capacity of a bus.

The nominal bit time is 1 / bitrate. Segment and prescaler calculation for a
controller clock is python-can's :class:`can.BitTiming` (``from_sample_point``);
this module only reports it in the terms a drive engineer reads (time quanta,
sample point), it does not recompute it.

The capacity table compares the cyclic load of N CiA 402 axes on CAN with an
EtherCAT-like bus; frame lengths on the bus include the 3 intermission bits.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import can

from fieldbus.can.bits import frame_bits, worst_case_bits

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


# --- capacity ------------------------------------------------------------------------------------
CYCLE_S = 1e-3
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
    bits = frame_bits(0x080).total_bits
    for node in range(1, n_axes + 1):
        for cob_id, data in typical_pdo_payloads(node):
            bits += frame_bits(cob_id, data).total_bits
    return bits


# EtherCAT-like bus (calculation from the frame format; the emulated bus in fieldbus/ethercat may
# replace it -- this is the hook: ethercat_cycle_s(n_axes)).
ETH_PREAMBLE_SFD = 8
ETH_HEADER = 14
ETH_FCS = 4
ETH_IFG = 12
ETH_MIN_PAYLOAD = 46
ETH_MAX_PAYLOAD = 1500
ECAT_HEADER = 2
ECAT_DATAGRAM_HEADER = 10
ECAT_WKC = 2
ETHERCAT_BITRATE = 100_000_000


def ethercat_cycle_bytes(n_axes: int) -> int:
    """Bytes on the wire for one LRW cycle carrying 8 in + 8 out per PDO pair per axis.

    One datagram per frame; when the process image exceeds one Ethernet payload, further frames.
    Forwarding delay through the slaves (~1 us each on real ESCs) is not included.
    """
    image = n_axes * PDOS_PER_DIRECTION * 2 * PDO_BYTES
    per_frame = ETH_MAX_PAYLOAD - ECAT_HEADER - ECAT_DATAGRAM_HEADER - ECAT_WKC
    total = 0
    while True:
        chunk = min(image, per_frame)
        payload = max(ETH_MIN_PAYLOAD, ECAT_HEADER + ECAT_DATAGRAM_HEADER + chunk + ECAT_WKC)
        total += ETH_PREAMBLE_SFD + ETH_HEADER + payload + ETH_FCS + ETH_IFG
        image -= chunk
        if image <= 0:
            return total


def ethercat_cycle_s(n_axes: int, bitrate: int = ETHERCAT_BITRATE) -> float:
    return ethercat_cycle_bytes(n_axes) * 8 / bitrate


@dataclass(frozen=True, slots=True)
class CapacityRow:
    axes: int
    frames_per_cycle: int
    can_bits_exact: int
    can_bits_worst: int
    can_1m_cycle_exact_s: float
    can_1m_cycle_worst_s: float
    can_1m_load_1khz_worst: float
    can_500k_cycle_exact_s: float
    can_500k_cycle_worst_s: float
    can_500k_load_1khz_worst: float
    ethercat_bytes: int  # EtherCAT-like column (hook)
    ethercat_cycle_s: float
    ethercat_load_1khz: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def capacity_table(axes: Sequence[int] = (1, 2, 4, 8, 16, 32, 64), cycle_s: float = CYCLE_S) -> list[CapacityRow]:
    """Minimum cycle time (bus 100 % busy) and load at 1 kHz, per number of axes."""
    rows = []
    for n in axes:
        exact = can_cycle_bits(n, worst_case=False)
        worst = can_cycle_bits(n, worst_case=True)
        ecat_s = ethercat_cycle_s(n)
        rows.append(
            CapacityRow(
                axes=n,
                frames_per_cycle=1 + 4 * n,
                can_bits_exact=exact,
                can_bits_worst=worst,
                can_1m_cycle_exact_s=exact / 1_000_000,
                can_1m_cycle_worst_s=worst / 1_000_000,
                can_1m_load_1khz_worst=worst / 1_000_000 / cycle_s,
                can_500k_cycle_exact_s=exact / 500_000,
                can_500k_cycle_worst_s=worst / 500_000,
                can_500k_load_1khz_worst=worst / 500_000 / cycle_s,
                ethercat_bytes=ethercat_cycle_bytes(n),
                ethercat_cycle_s=ecat_s,
                ethercat_load_1khz=ecat_s / cycle_s,
            )
        )
    return rows


def format_capacity_table(rows: Sequence[CapacityRow], cycle_s: float = CYCLE_S) -> str:
    head = (
        f"{'axes':>4} {'frames':>6} {'bits ex':>7} {'bits wc':>7} | "
        f"{'1M cyc ex':>9} {'1M cyc wc':>9} {'1M load':>7} | "
        f"{'500k cyc wc':>11} {'500k load':>9} | {'ECAT B':>6} {'ECAT cyc':>8} {'ECAT load':>9}"
    )
    lines = [
        f"cycle {cycle_s * 1e3:g} ms; per axis 2 RPDO + 2 TPDO x 8 bytes, plus one SYNC per cycle",
        "bits ex = exact count for typical payloads, bits wc = worst-case stuffing bound; both incl. 3 intermission bits",
        "load = worst-case bits at 1 kHz; '!' = CAN cannot make the cycle (cycle time > period)",
        head,
        "-" * len(head),
    ]
    for r in rows:
        m1 = "!" if r.can_1m_cycle_worst_s > cycle_s else " "
        m5 = "!" if r.can_500k_cycle_worst_s > cycle_s else " "
        lines.append(
            f"{r.axes:>4} {r.frames_per_cycle:>6} {r.can_bits_exact:>7} {r.can_bits_worst:>7} | "
            f"{r.can_1m_cycle_exact_s * 1e6:>7.0f}us {r.can_1m_cycle_worst_s * 1e6:>7.0f}us "
            f"{r.can_1m_load_1khz_worst * 100:>6.1f}%{m1}| "
            f"{r.can_500k_cycle_worst_s * 1e6:>9.0f}us {r.can_500k_load_1khz_worst * 100:>8.1f}%{m5}| "
            f"{r.ethercat_bytes:>6} {r.ethercat_cycle_s * 1e6:>6.1f}us {r.ethercat_load_1khz * 100:>8.2f}%"
        )
    return "\n".join(lines)
