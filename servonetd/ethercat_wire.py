"""``servonet run --drives-only --ethercat-iface IFACE``: the drives as EtherCAT slaves on wall time.

The machine's drives answer a real EtherCAT master on a network interface
(:mod:`emulator.ethercat_line`, :mod:`fieldbus.ethercat.raw_socket`), on one asyncio loop, until
SIGINT/SIGTERM; then the line is unplugged, the trace flushed and closed, and the exit code is 0.
It logs one status line a second: frames served and their turn-around in this host since the last
line, each slave's AL state (and AL status code when it shows an error), each drive's CiA 402
state and position.

Run as root, the process asks for a higher CPU priority (nice -10): the line stands for hardware
that answers within microseconds, and on a busy host the frames of a master waiting with a 2 ms
timeout should not queue behind other processes. Without the privilege it runs as it is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
from pathlib import Path

from emulator.ethercat_line import EthercatWireLine, build_ethercat_wire_line
from fieldbus.cia402.pds import state_from_statusword
from fieldbus.clock import FrameTimeClock, WallClock
from fieldbus.ethercat.raw_socket import RawSocketError
from fieldbus.trace.pcap import EthernetPcapWriter
from master.config import MachineConfig

log = logging.getLogger("servonet.ethercat")

READY_TEXT = "servonet ready"
#: A gap between two readings of the machine's clock longer than this is a host stall.
STALL_GAP_S = 0.003


class _NoDelivery:
    """FrameTimeClock's view of a bus: the raw line delivers no CAN frames (its own time rule only)."""

    delivering_ns: int | None = None
    delivering: None = None


_NO_DELIVERY = _NoDelivery()


def status_line(wire: EthercatWireLine) -> str:
    c = wire.line.counters
    parts = [f"frames {c.frames} ({c.turnaround_summary()})" + (f", {c.stale} stale dropped" if c.stale else "")]
    clock = wire.line.clock
    if isinstance(clock, FrameTimeClock) and clock.stalls:
        parts[0] += f", host stalls slipped {clock.stalls} ({clock.slipped_s * 1e3:.0f} ms, longest " \
                    f"{clock.max_stall_s * 1e3:.1f} ms)"
    c.turnaround_ns.clear()  # the next line reports the frames since this one
    for name, host in wire.hosts.items():
        slave = host.slave
        al = slave.state.name + (f"+ERR 0x{slave.al.code:04X}" if slave.al.error else "")
        od = host.node.device.od
        pds = state_from_statusword(int(od.get(0x6041)))
        parts.append(f"{name} {al} {pds.name if pds is not None else '?'} {int(od.get(0x6064))}")
    return " | ".join(parts)


async def serve_ethercat_wire(config: MachineConfig, iface: str, *, traces: tuple[Path, ...] = (),
                              log_interval_s: float = 1.0, stop: asyncio.Event | None = None) -> int:
    """Run until SIGINT/SIGTERM (or ``stop``); 0 on a clean stop, 2 when the interface cannot be used."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    _raise_priority()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    pcaps = [p for p in traces if p.suffix.lower() == ".pcap"]
    writer = EthernetPcapWriter(pcaps[0]) if pcaps else None
    wall = WallClock()
    wall.attach(loop)
    # The machine's time slips over host stalls, as the CAN daemon's does (FrameTimeClock): the
    # drives and ESCs read it at least every millisecond (SYNC0, their own cycles), so a gap of
    # more than STALL_GAP_S is the host stopping the process, and the excess is not passed on.
    # Otherwise a drive would integrate its plant over the stall with a frozen command (a held
    # csp velocity feed-forward runs away: a following-error fault the machine never caused).
    # The wire keeps wall time: the master sees the stall as late frames; the trace, the
    # turn-around statistics and the kernel's timestamps are wall time.
    clock = FrameTimeClock(wall, _NO_DELIVERY, max_gap_s=STALL_GAP_S)
    wire = build_ethercat_wire_line(config, iface, clock, trace=writer)
    try:
        wire.start()
    except RawSocketError as exc:
        log.error("%s", exc)
        if writer is not None:
            writer.close()
        return 2
    log.info("%s: %d EtherCAT slaves on %s (%s)", READY_TEXT, len(wire.hosts), iface,
             ", ".join(wire.hosts))
    flush = loop.create_task(_status(wire, writer, log_interval_s))
    try:
        await stop.wait()
        log.info("signal received: stopping")
    finally:
        flush.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await flush
        wire.stop()
        if writer is not None:
            writer.close()
    log.info("servonet stopped")
    return 0


PRIORITY_NICE = -10


def _raise_priority() -> None:
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) > PRIORITY_NICE:
            os.setpriority(os.PRIO_PROCESS, 0, PRIORITY_NICE)
            log.info("CPU priority raised to nice %d", PRIORITY_NICE)
    except OSError:
        log.info("CPU priority left as it is (raising it needs root)")


async def _status(wire: EthercatWireLine, writer: EthernetPcapWriter | None, interval_s: float) -> None:
    while True:
        await asyncio.sleep(interval_s)
        if writer is not None:
            writer.flush()
        log.info("%s", status_line(wire))
