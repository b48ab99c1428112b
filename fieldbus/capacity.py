"""The process-data capacity of a bus: N CiA 402 axes (2 RPDO + 2 TPDO of 8 bytes each, one
SYNC per cycle) on CAN at 1 Mbit/s and 500 kbit/s against the EtherCAT-like line
(``servonet bus capacity``, ``python -m benchmarks.bus_capacity``).

Both sides are the buses' own models: the CAN bits of a cycle from the exact frame construction
(:func:`fieldbus.can.timing.can_cycle_bits`, exact stuffing of typical payloads and the
worst-case bound), the EtherCAT bytes from the LRW frames of the process image
(:func:`fieldbus.ethercat.capacity.ethercat_cycle`). The cycle columns are the time the bus is
busy with one cycle (100 % load), on both buses; the EtherCAT line's forwarding and cable delays,
which add to its round trip but not to its load, are in ``EthercatCycle.cycle_time_s``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

from fieldbus.can.timing import PDO_BYTES, PDOS_PER_DIRECTION, can_cycle_bits
from fieldbus.ethercat.capacity import ethercat_cycle

CYCLE_S = 1e-3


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
    ethercat_bytes: int  # on the wire: preamble, frames, FCS and inter-frame gaps
    ethercat_cycle_s: float  # wire time of those bytes (the line's forwarding delays excluded)
    ethercat_load_1khz: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def capacity_table(axes: Sequence[int] = (1, 2, 4, 8, 16, 32, 64), cycle_s: float = CYCLE_S) -> list[CapacityRow]:
    """Minimum cycle time (bus 100 % busy) and load at 1 kHz, per number of axes."""
    rows = []
    pdos = (PDO_BYTES,) * PDOS_PER_DIRECTION
    for n in axes:
        exact = can_cycle_bits(n, worst_case=False)
        worst = can_cycle_bits(n, worst_case=True)
        ecat = ethercat_cycle(n, rx_pdo_bytes=pdos, tx_pdo_bytes=pdos)
        ecat_s = ecat.wire_time_s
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
                ethercat_bytes=ecat.wire_bytes,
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
