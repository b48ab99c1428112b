"""A pcap writer for Ethernet frames (LINKTYPE_ETHERNET = 1), nanosecond timestamps.

:class:`fieldbus.trace.can_trace.PcapTrace` writes SocketCAN records built from
``can.Message`` objects; EtherCAT frames are raw Ethernet bytes, so this is its
small sibling. Nanosecond resolution (magic 0xA1B23C4D, tcpdump.org pcap
format) keeps the sub-microsecond spacing of EtherCAT frames; Wireshark and
tshark read it. Under a :class:`SimClock` a run gives the same file, byte for
byte, every time.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import can

from fieldbus.trace.can_trace import PCAP_MAGIC_NS, Trace, pcap_records

LINKTYPE_ETHERNET = 1
SNAPLEN = 65535


class EthernetPcapWriter:
    """Writes ``(t_ns, frame bytes)`` records; ``epoch_offset_ns`` turns clock time into Unix time."""

    def __init__(self, file: str | os.PathLike[str] | BinaryIO, *, epoch_offset_ns: int = 0) -> None:
        self._file: BinaryIO
        if isinstance(file, (str, os.PathLike)):
            self._file = Path(file).open("wb")
            self._owns = True
        else:
            self._file = file
            self._owns = False
        self.epoch_offset_ns = epoch_offset_ns
        self.frames_written = 0
        self.closed = False
        self._file.write(struct.pack("<IHHiIII", PCAP_MAGIC_NS, 2, 4, 0, 0, SNAPLEN, LINKTYPE_ETHERNET))

    def record(self, raw: bytes, t_ns: int) -> None:
        if self.closed:
            raise ValueError(f"{self!r} is closed")
        sec, nsec = divmod(self.epoch_offset_ns + t_ns, 1_000_000_000)
        self._file.write(struct.pack("<IIII", sec, nsec, len(raw), len(raw)) + raw)
        self.frames_written += 1

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self._owns:
            self._file.close()
        else:
            self._file.flush()

    def __enter__(self) -> EthernetPcapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class EthernetPcapReader:
    """The records of an Ethernet pcap (link type 1) as ``(t_ns, frame bytes)``, in file order:
    :class:`EthernetPcapWriter`'s pair (either timestamp resolution, either byte order)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def __iter__(self) -> Iterator[tuple[int, bytes]]:
        for sec, frac, tick, packet in pcap_records(self.path, LINKTYPE_ETHERNET, "LINKTYPE_ETHERNET"):
            yield sec * 1_000_000_000 + (frac if tick == 1e-9 else frac * 1000), packet


class EthercatPcapTrace(Trace):
    """A :class:`fieldbus.trace.can_trace.Trace` that stands for the Ethernet pcap of an EtherCAT line.

    Code that takes a list of bus traces (the demo, the bench) can be handed this one on the
    EtherCAT-like bus: the bus writes its frames through :attr:`writer`. There are no CAN frames
    on that bus, so a CAN record (or fault marker) is refused rather than written as something
    Wireshark would misread.
    """

    def __init__(self, file: str | os.PathLike[str] | BinaryIO, *, epoch_offset_ns: int = 0) -> None:
        super().__init__()
        self.writer = EthernetPcapWriter(file, epoch_offset_ns=epoch_offset_ns)
        self.name = str(getattr(file, "name", file))

    def _write(self, msg: can.Message, timestamp_s: float) -> None:
        raise TypeError(f"{self.name}: an EtherCAT pcap holds Ethernet frames, not CAN frame "
                        f"0x{msg.arbitration_id:03X}")

    def _flush_file(self) -> None:
        if not self.writer.closed:
            self.writer.flush()

    def _close(self) -> None:
        self.writer.close()
