"""The bus budget: does one cycle's process data fit the cycle period?

CAN (CiA 301). Each cycle carries one SYNC and, per axis, its RPDOs (master -> drive) and
TPDOs (drive -> master), all synchronous (transmission type 1). Frame lengths come from
``fieldbus/can/bits.py``, intermission included (no frame can start during it):

- SYNC (COB-ID 0x080, no data) is fully known, so its length is exact (``frame_bits``);
- a PDO's data changes every cycle, and so does its bit stuffing, so the budget takes the
  worst case over all data, ``worst_case_bits(dlc)`` = ``8n + 44 + floor((34 + 8n - 1)/4)``
  (+3 intermission): 135 bits for 8 data bytes instead of 111 unstuffed.

The load is the worst-case bits per cycle over ``bitrate x cycle_s``; the configuration fits
when that is at most ``max_load`` (default 1: every cycle's frames are on the wire before the
next SYNC; SDO, EMCY and heartbeat traffic must then wait for the gaps, so a lower value
leaves them room).

EtherCAT-like bus. One Ethernet frame per cycle carries one LRW datagram with every slave's
outputs and inputs (the frame passes through all slaves on the fly, so it is not one frame per
axis). Its length: preamble/SFD 8 + Ethernet header 14 + EtherCAT header 2 + datagram header 10
+ data + working counter 2 + FCS 4 bytes, padded to the 64-byte minimum frame, plus the 12-byte
inter-frame gap, at 100 Mbit/s; plus a forwarding delay per slave (``ETHERCAT_SLAVE_DELAY_S``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fieldbus.can.bits import frame_bits, worst_case_bits
from fieldbus.cia301.cobid import COB_ID_SYNC, FunctionCode
from master.config import CAN_BITRATES, ConfigError, MachineConfig

RPDO_FUNCTIONS = (FunctionCode.RPDO1, FunctionCode.RPDO2, FunctionCode.RPDO3, FunctionCode.RPDO4)
TPDO_FUNCTIONS = (FunctionCode.TPDO1, FunctionCode.TPDO2, FunctionCode.TPDO3, FunctionCode.TPDO4)

ETHERNET_OVERHEAD_BYTES = 8 + 14 + 4 + 12  # preamble+SFD, header, FCS, inter-frame gap
ETHERNET_MIN_FRAME_BYTES = 64  # header .. FCS
ETHERNET_MAX_PAYLOAD_BYTES = 1500
ETHERCAT_HEADER_BYTES = 2
DATAGRAM_OVERHEAD_BYTES = 10 + 2  # datagram header, working counter
ETHERCAT_SLAVE_DELAY_S = 1e-6  # on-the-fly forwarding through one slave (processing + PHYs)
CYCLE_GRANULARITY_S = 1e-4  # a lengthened cycle is rounded up to 100 us


@dataclass(frozen=True)
class FrameBudget:
    """One frame of the cycle and its worst-case length on the bus."""

    name: str  # e.g. "SYNC", "X1 RPDO1"
    cob_id: int
    dlc: int
    bits: int


@dataclass(frozen=True)
class BusBudget:
    kind: str
    bitrate: int  # bit/s
    cycle_s: float
    frames: tuple[FrameBudget, ...]
    bits_per_cycle: int
    time_per_cycle_s: float  # wire time of one cycle's frames (and forwarding delays)
    load: float  # time_per_cycle_s / cycle_s
    fits: bool
    min_cycle_s: float  # the shortest cycle that fits at max_load
    max_load: float = 1.0
    warning: str = ""  # set when check_budget(lengthen=True) had to lengthen the cycle


def _can_frames(config: MachineConfig) -> list[FrameBudget]:
    sync = frame_bits(COB_ID_SYNC, b"")
    frames = [FrameBudget("SYNC", COB_ID_SYNC, 0, sync.total_bits)]
    for axis in config.axes:
        for direction, functions, pdos in (("RPDO", RPDO_FUNCTIONS, axis.pdo.rpdo),
                                           ("TPDO", TPDO_FUNCTIONS, axis.pdo.tpdo)):
            for k, pdo in enumerate(pdos):
                dlc = pdo.length_bytes
                frames.append(FrameBudget(f"{axis.name} {direction}{k + 1}",
                                          int(functions[k]) + axis.node_id, dlc,
                                          worst_case_bits(dlc, intermission=True)))
    return frames


def _ethercat_frames(config: MachineConfig) -> list[FrameBudget]:
    data = sum(p.length_bytes for a in config.axes for p in (*a.pdo.rpdo, *a.pdo.tpdo))
    frames = []
    remaining = data
    k = 0
    while True:  # split the process image over as many frames as it needs
        chunk = min(remaining, ETHERNET_MAX_PAYLOAD_BYTES - ETHERCAT_HEADER_BYTES
                    - DATAGRAM_OVERHEAD_BYTES)
        frame = 14 + ETHERCAT_HEADER_BYTES + DATAGRAM_OVERHEAD_BYTES + chunk + 4
        frame = max(frame, ETHERNET_MIN_FRAME_BYTES)
        wire = frame + 8 + 12
        frames.append(FrameBudget(f"LRW frame {k + 1}", 0, chunk, 8 * wire))
        remaining -= chunk
        k += 1
        if remaining <= 0:
            return frames


def bus_budget(config: MachineConfig, *, cycle_s: float | None = None,
               max_load: float = 1.0) -> BusBudget:
    """The budget of ``config`` (at ``cycle_s`` if given, else the configured cycle)."""
    if not 0.0 < max_load <= 1.0:
        raise ValueError(f"max_load must be in (0, 1], got {max_load}")
    cycle = config.cycle_s if cycle_s is None else cycle_s
    kind, bitrate = config.bus.kind, config.bus.bitrate
    frames = _can_frames(config) if kind == "can" else _ethercat_frames(config)
    bits = sum(f.bits for f in frames)
    wire_s = bits / bitrate
    if kind == "ethercat":
        wire_s += len(config.axes) * ETHERCAT_SLAVE_DELAY_S
    min_cycle = wire_s / max_load
    load = wire_s / cycle
    return BusBudget(kind, bitrate, cycle, tuple(frames), bits, wire_s, load,
                     load <= max_load * (1 + 1e-12), min_cycle, max_load)


def _round_up(t_s: float, step_s: float = CYCLE_GRANULARITY_S) -> float:
    return round(math.ceil(t_s / step_s - 1e-9) * step_s, 9)


def check_budget(config: MachineConfig, *, lengthen: bool = False,
                 max_load: float = 1.0) -> BusBudget:
    """The budget, or refusal of a configuration whose process data cannot fit its cycle.

    Refuses with :class:`ConfigError` naming ``cycle_s`` (and ``bus.bitrate`` in its text);
    with ``lengthen=True`` returns instead the budget at the shortest cycle that fits (rounded
    up to 100 us), with ``warning`` saying so. Apply it with
    ``dataclasses.replace(config, cycle_s=budget.cycle_s)``.
    """
    budget = bus_budget(config, max_load=max_load)
    if budget.fits:
        return budget
    need_s = _round_up(budget.min_cycle_s)
    faster = [b for b in CAN_BITRATES if b > config.bus.bitrate
              and budget.bits_per_cycle / b <= max_load * config.cycle_s]
    bitrate_hint = (f"raise bus.bitrate to {faster[0]}" if faster and config.bus.kind == "can"
                    else f"no CAN bit rate (bus.bitrate, at most {CAN_BITRATES[-1]}) fits "
                         f"{len(config.axes)} axes at this cycle")
    text = (f"the process data of {len(config.axes)} axes ({len(budget.frames)} frames, "
            f"{budget.bits_per_cycle} bits worst case) take {budget.time_per_cycle_s * 1e6:.0f} us "
            f"per cycle at bus.bitrate = {config.bus.bitrate} bit/s: {budget.load:.0%} of the "
            f"{config.cycle_s * 1e3:g} ms cycle (max {max_load:.0%}). Lengthen cycle_s to at least "
            f"{need_s * 1e3:g} ms, {bitrate_hint}, or use the EtherCAT-like bus "
            '(bus.kind = "ethercat"), which lifts this limit: one frame carries every axis')
    if not lengthen:
        raise ConfigError("cycle_s", text, config.source)
    lengthened = bus_budget(config, cycle_s=need_s, max_load=max_load)
    return BusBudget(lengthened.kind, lengthened.bitrate, need_s, lengthened.frames,
                     lengthened.bits_per_cycle, lengthened.time_per_cycle_s, lengthened.load,
                     lengthened.fits, lengthened.min_cycle_s, max_load,
                     warning=f"cycle_s lengthened from {config.cycle_s * 1e3:g} ms to "
                             f"{need_s * 1e3:g} ms: {text}")
