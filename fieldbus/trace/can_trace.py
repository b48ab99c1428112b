"""Bus traces: candump logs (through python-can's writer and reader) and SocketCAN pcap files.

Each format's writer and reader sit together, as python-can pairs its io formats:
:class:`CandumpTrace` / :class:`CandumpReader`, :class:`PcapTrace` / :class:`PcapReader`;
:func:`read_trace` picks the reader of a file by its suffix (python-can's ``LogReader`` for
the formats it reads itself).

Both kinds stamp frames with absolute times taken from our :class:`Clock`:
``timestamp = epoch_offset_s + clock time``. Under a :class:`SimClock` the
trace of a run is therefore the same file, byte for byte, every time; under a
wall clock the daemon passes the Unix time at which its clock started.

Injected faults are marked by CAN error frames. Neither reader of candump logs
accepts a comment line: python-can's ``CanutilsLogReader`` fails to split it,
and can-utils' ``log2long`` stops at the first line that is not
``(time) channel frame`` (it stops at a blank line too). An error frame is
part of the format (``20000080#...``, the CAN_ERR_FLAG) and both read it.

Writes are guarded by a lock: a python-can ``Notifier`` calls a listener from
its own thread while the daemon may record frames from the asyncio loop.
"""

from __future__ import annotations

import io
import os
import re
import struct
import threading
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO, TextIO

import can

from fieldbus.clock import Clock

# SocketCAN can_id flags (linux/can.h).
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x000007FF
#: Error class "bus error" (linux/can/error.h); python-can's candump writer uses it for every error frame.
CAN_ERR_BUSERROR = 0x00000080
CAN_ERR_DLC = 8

# CAN FD flags in the third header byte (linux/can.h).
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CANFD_FDF = 0x04

#: tcpdump.org link-layer header types: LINKTYPE_CAN_SOCKETCAN.
LINKTYPE_CAN_SOCKETCAN = 227
PCAP_MAGIC_US = 0xA1B2C3D4
#: The nanosecond variant of the pcap format (read here; :mod:`fieldbus.trace.pcap` writes it).
PCAP_MAGIC_NS = 0xA1B23C4D
CAN_MTU = 16
CANFD_MTU = 72


def fault_marker(data: bytes = bytes(CAN_ERR_DLC), *, error_class: int = CAN_ERR_BUSERROR) -> can.Message:
    """An error frame that marks an injected fault in a trace.

    ``data`` follows linux/can/error.h (data[1] controller state, data[2] protocol
    violation type, ...). The candump writer always writes the bus-error class.
    """
    if len(data) > CAN_ERR_DLC:
        raise ValueError(f"an error frame carries at most {CAN_ERR_DLC} data bytes, not {len(data)}")
    return can.Message(
        arbitration_id=error_class & CAN_EFF_MASK,
        is_error_frame=True,
        is_extended_id=True,
        data=bytes(data).ljust(CAN_ERR_DLC, b"\x00"),
    )


class Trace(ABC):
    """A frame sink with absolute timestamps from a clock, and bounded buffering.

    ``record(msg, t_s)`` takes ``t_s`` in clock time, seconds (the instant our services
    see as ``now_ns``); without it the clock is read, and without a clock the message's own
    timestamp is used as it is (a real bus on a python-can Notifier).

    The file is flushed every ``flush_every`` frames, when ``flush_interval_s``
    of trace time has passed since the last flush, and on :meth:`flush` and
    :meth:`close`.
    """

    def __init__(
        self,
        *,
        clock: Clock | None = None,
        epoch_offset_s: float = 0.0,
        flush_every: int | None = 100,
        flush_interval_s: float | None = None,
    ) -> None:
        if flush_every is not None and flush_every < 1:
            raise ValueError(f"flush_every must be at least 1 frame, not {flush_every}")
        self.clock = clock
        self.epoch_offset_s = epoch_offset_s
        self.flush_every = flush_every
        self.flush_interval_s = flush_interval_s
        self.frames_written = 0
        self.pending = 0
        self._last_flush_s: float | None = None
        self._last_s: float | None = None
        self._lock = threading.Lock()
        self.closed = False
        #: The file, for messages (a path, or the name of the file object).
        self.name = "<trace>"

    def timestamp_s(self, msg: can.Message, t_s: float | None) -> float:
        """The absolute time written for ``msg``, rounded to the microsecond both formats keep."""
        if t_s is None:
            if self.clock is None:
                return round(float(msg.timestamp) * 1_000_000) / 1_000_000
            t_s = self.clock.now()
        return round((self.epoch_offset_s + t_s) * 1_000_000) / 1_000_000

    def record(self, msg: can.Message, t_s: float | None = None) -> None:
        """Write one frame (or error frame) at clock time ``t_s``."""
        ts = self.timestamp_s(msg, t_s)
        with self._lock:
            if self.closed:
                raise ValueError(f"{type(self).__name__} {self.name} is closed")
            self._write(msg, ts)
            self.frames_written += 1
            self.pending += 1
            self._last_s = ts
            if self._last_flush_s is None:
                self._last_flush_s = ts
            due = self.flush_every is not None and self.pending >= self.flush_every
            if self.flush_interval_s is not None and ts - self._last_flush_s >= self.flush_interval_s:
                due = True
            if due:
                self._flush()

    def mark_fault(self, t_s: float | None = None, data: bytes = bytes(CAN_ERR_DLC)) -> None:
        """Mark an injected fault with an error frame (see the module docstring for why)."""
        self.record(fault_marker(data), t_s)

    def flush(self) -> None:
        with self._lock:
            if not self.closed:
                self._flush()

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self._flush()
            self._close()
            self.closed = True

    def _flush(self) -> None:
        self._flush_file()
        self.pending = 0
        self._last_flush_s = self._last_s

    def __enter__(self) -> Trace:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abstractmethod
    def _write(self, msg: can.Message, timestamp_s: float) -> None: ...

    @abstractmethod
    def _flush_file(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...


class _CandumpWriter(can.CanutilsLogWriter):
    """python-can's candump writer, keeping the DLC of a remote frame.

    ``CanutilsLogWriter`` writes every remote frame as ``123#R`` and so drops its
    DLC, which candump writes as ``123#R8`` and both python-can's reader and
    log2long read back. The line is still formatted by python-can; only the DLC
    digit is inserted.
    """

    def on_message_received(self, msg: can.Message) -> None:
        if not (msg.is_remote_frame and msg.dlc and not msg.is_error_frame):
            super().on_message_received(msg)
            return
        real, self.file = self.file, io.StringIO()
        try:
            super().on_message_received(msg)
            line = self.file.getvalue()
        finally:
            self.file = real
        self.file.write(line.replace("#R", f"#R{msg.dlc:X}", 1))


class CandumpTrace(Trace):
    """A candump log (``candump -L`` format), written by python-can's ``CanutilsLogWriter``."""

    def __init__(
        self,
        file: str | os.PathLike[str] | TextIO,
        *,
        channel: str = "can0",
        clock: Clock | None = None,
        epoch_offset_s: float = 0.0,
        flush_every: int | None = 100,
        flush_interval_s: float | None = None,
        append: bool = False,
    ) -> None:
        super().__init__(
            clock=clock, epoch_offset_s=epoch_offset_s, flush_every=flush_every, flush_interval_s=flush_interval_s
        )
        self.name = str(getattr(file, "name", file))
        self.channel = channel
        # A file the caller opened stays open on close(); python-can's writer would close it.
        self._owns_file = not hasattr(file, "write")
        self._writer = _CandumpWriter(file, channel=channel, append=append)

    def _write(self, msg: can.Message, timestamp_s: float) -> None:
        self._writer.on_message_received(_restamped(msg, timestamp_s, self.channel))

    def _flush_file(self) -> None:
        self._writer.file.flush()

    def _close(self) -> None:
        if self._owns_file:
            self._writer.stop()


_CANDUMP_ERROR = re.compile(r"^\s*\(\S+\)\s+\S+\s+([0-9A-Fa-f]{8})#([0-9A-Fa-f]*)")


class CandumpReader:
    """The frames of a candump log, in file order: python-can's ``CanutilsLogReader``, keeping
    what an error frame says.

    python-can's reader reads an error frame (``20000080#00100400...``) as ID 0 without data; the
    error class and the error data are taken back from the line (in file order, one per error line).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def __iter__(self) -> Iterator[can.Message]:
        text = self.path.read_text(encoding="ascii", errors="replace")
        errors: list[tuple[int, bytes]] = []
        for line in text.splitlines():
            m = _CANDUMP_ERROR.match(line)
            if m and int(m.group(1), 16) & CAN_ERR_FLAG:
                errors.append((int(m.group(1), 16) & CAN_EFF_MASK, bytes.fromhex(m.group(2)[: 2 * CAN_ERR_DLC])))
        k = 0
        for msg in can.CanutilsLogReader(io.StringIO(text)):
            if msg.is_error_frame and k < len(errors):
                msg.arbitration_id, data = errors[k]
                msg.data, msg.dlc = bytearray(data), len(data)
                k += 1
            yield msg


def _restamped(msg: can.Message, timestamp_s: float, channel: str) -> can.Message:
    # A copy, so the caller's message (which may be queued elsewhere) keeps its own timestamp;
    # the channel is ours, not the bus's, so one trace has one channel name.
    return can.Message(
        timestamp=timestamp_s,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=channel,
        dlc=msg.dlc,
        data=msg.data,
        is_fd=msg.is_fd,
        is_rx=msg.is_rx,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
        check=False,
    )


def socketcan_frame(msg: can.Message) -> bytes:
    """The 16-byte ``struct can_frame`` (72-byte ``canfd_frame``) of LINKTYPE_CAN_SOCKETCAN.

    The can_id word is big-endian in this link type (tcpdump.org, LINKTYPE_CAN_SOCKETCAN),
    unlike the host-order struct the kernel hands out.
    """
    if msg.is_error_frame:
        can_id = CAN_ERR_FLAG | ((msg.arbitration_id & CAN_EFF_MASK) or CAN_ERR_BUSERROR)
    elif msg.is_extended_id:
        can_id = CAN_EFF_FLAG | (msg.arbitration_id & CAN_EFF_MASK)
    else:
        can_id = msg.arbitration_id & CAN_SFF_MASK
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    if msg.is_fd:
        flags = CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
        return struct.pack(">IBBBB", can_id, len(data), flags, 0, 0) + data.ljust(CANFD_MTU - 8, b"\x00")
    length = msg.dlc if msg.is_remote_frame else len(data)
    return struct.pack(">IBBBB", can_id, length, 0, 0, 0) + data.ljust(CAN_MTU - 8, b"\x00")


class PcapTrace(Trace):
    """A pcap file of SocketCAN frames (link type 227), microsecond timestamps.

    python-can has no pcap writer, and the format is two fixed structs (the pcap
    file header and record header, tcpdump.org's pcap format and link-layer
    list), so it is written here with ``struct``.
    """

    def __init__(
        self,
        file: str | os.PathLike[str] | BinaryIO,
        *,
        clock: Clock | None = None,
        epoch_offset_s: float = 0.0,
        flush_every: int | None = 100,
        flush_interval_s: float | None = None,
        snaplen: int = CANFD_MTU,
    ) -> None:
        super().__init__(
            clock=clock, epoch_offset_s=epoch_offset_s, flush_every=flush_every, flush_interval_s=flush_interval_s
        )
        self.name = str(getattr(file, "name", file))
        self._file: BinaryIO
        if isinstance(file, (str, os.PathLike)):
            self._file = Path(file).open("wb")
            self._owns_file = True
        else:
            self._file = file
            self._owns_file = False
        # Little-endian, version 2.4, UTC, snaplen, network = LINKTYPE_CAN_SOCKETCAN.
        self._file.write(struct.pack("<IHHiIII", PCAP_MAGIC_US, 2, 4, 0, 0, snaplen, LINKTYPE_CAN_SOCKETCAN))
        self._file.flush()  # an empty trace is already a valid pcap

    def _write(self, msg: can.Message, timestamp_s: float) -> None:
        packet = socketcan_frame(msg)
        us = round(timestamp_s * 1_000_000)
        sec, usec = divmod(us, 1_000_000)
        self._file.write(struct.pack("<IIII", sec, usec, len(packet), len(packet)) + packet)

    def _flush_file(self) -> None:
        self._file.flush()

    def _close(self) -> None:
        if self._owns_file:
            self._file.close()
        else:
            self._file.flush()


def pcap_records(path: str | os.PathLike[str], linktype: int,
                 linktype_name: str) -> Iterator[tuple[int, int, float, bytes]]:
    """(seconds, fraction, seconds per fraction tick, packet) of each record of a classic pcap
    file of ``linktype``, in file order: either byte order, either timestamp resolution
    (microseconds, nanoseconds); pcapng is not read. A record cut short (a writer killed
    mid-record) ends the file."""
    path = Path(path)
    with path.open("rb") as f:
        header = f.read(24)
        if len(header) < 24:
            raise ValueError(f"{path}: not a pcap file (only {len(header)} bytes)")
        magic_le = struct.unpack("<I", header[:4])[0]
        magic_be = struct.unpack(">I", header[:4])[0]
        magics = {PCAP_MAGIC_US: 1e-6, PCAP_MAGIC_NS: 1e-9}
        if magic_le in magics:
            endian, tick = "<", magics[magic_le]
        elif magic_be in magics:
            endian, tick = ">", magics[magic_be]
        else:
            raise ValueError(f"{path}: not a pcap file (magic 0x{magic_le:08X}; pcapng is not read)")
        found = struct.unpack(endian + "I", header[20:24])[0] & 0x0FFFFFFF
        if found != linktype:
            raise ValueError(f"{path}: pcap link type {found}, not {linktype_name} ({linktype})")
        while True:
            record = f.read(16)
            if len(record) < 16:
                return
            sec, frac, incl, _orig = struct.unpack(endian + "IIII", record)
            packet = f.read(incl)
            if len(packet) < incl:
                return
            yield sec, frac, tick, packet


class PcapReader:
    """The frames of a SocketCAN pcap (link type 227), in file order, as ``can.Message``.

    python-can has no pcap reader; like :class:`PcapTrace` it is two fixed structs. Either byte
    order and either timestamp resolution (microseconds, nanoseconds) are read; pcapng is not.
    A record cut short (a writer killed mid-record) ends the trace.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def __iter__(self) -> Iterator[can.Message]:
        for sec, frac, tick, packet in pcap_records(self.path, LINKTYPE_CAN_SOCKETCAN,
                                                    "LINKTYPE_CAN_SOCKETCAN"):
            if len(packet) < 8:
                return
            # The can_id word is big-endian in this link type whatever the file's byte order.
            can_id, length, flags = struct.unpack(">IBB", packet[:6])
            data = packet[8 : 8 + length]
            is_fd = len(packet) > CAN_MTU or bool(flags & CANFD_FDF)
            error = bool(can_id & CAN_ERR_FLAG)
            yield can.Message(
                timestamp=sec + frac * tick,
                arbitration_id=can_id & CAN_EFF_MASK,
                is_extended_id=bool(can_id & CAN_EFF_FLAG) or error,
                is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                is_error_frame=error,
                is_fd=is_fd,
                bitrate_switch=bool(flags & CANFD_BRS) and is_fd,
                error_state_indicator=bool(flags & CANFD_ESI) and is_fd,
                dlc=length,
                data=b"" if can_id & CAN_RTR_FLAG else data,
                check=False,
            )


def read_trace(path: str | os.PathLike[str]) -> Iterator[can.Message]:
    """The frames of a trace, in file order; the reader is chosen by the suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pcap":
        yield from PcapReader(path)
    elif suffix == ".log":
        yield from CandumpReader(path)
    else:
        try:
            reader = can.LogReader(path)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        with reader:
            yield from reader


class TraceListener(can.Listener):
    """Sends every frame to one or more traces.

    As a python-can ``Listener`` it sits on a ``can.Notifier`` (real buses);
    :meth:`record` is the same for our simulated buses, with the clock time
    the frame was on the bus.
    """

    def __init__(self, traces: Trace | Iterable[Trace]) -> None:
        self.traces: list[Trace] = [traces] if isinstance(traces, Trace) else list(traces)

    def on_message_received(self, msg: can.Message) -> None:
        self.record(msg)

    def record(self, msg: can.Message, t_s: float | None = None) -> None:
        for trace in self.traces:
            trace.record(msg, t_s)

    def mark_fault(self, t_s: float | None = None, data: bytes = bytes(CAN_ERR_DLC)) -> None:
        for trace in self.traces:
            trace.mark_fault(t_s, data)

    def flush(self) -> None:
        for trace in self.traces:
            trace.flush()

    def stop(self) -> None:
        self.close()

    def close(self) -> None:
        for trace in self.traces:
            trace.close()

    def __enter__(self) -> TraceListener:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
