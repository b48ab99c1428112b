"""Long-running traces: rotation by size, a format chosen by suffix, and a bound on what a kill loses.

:class:`RotatingTrace` is a :class:`fieldbus.trace.can_trace.Trace` (``record(msg, t_s)``,
``flush``, ``close``, our clock's deterministic timestamps) whose file is
rotated by python-can's own :class:`can.SizedRotatingLogger`: when the current
file has reached ``max_bytes`` it is closed and renamed, and a new one is
started under the base name. python-can's logger fits: it rotates by size and
picks the writer by suffix. Three things are adapted here:

* **Writers.** ``.log`` is written by servonet's candump writer (python-can's,
  keeping a remote frame's DLC, see :mod:`fieldbus.trace.can_trace`); ``.pcap`` by
  :class:`fieldbus.trace.can_trace.PcapTrace` (python-can has no pcap writer); ``.asc``
  and ``.blf`` by python-can's writers as they are.
* **Names.** python-can names a rotated file after the wall-clock date and
  time. Here rotated files are numbered instead, ``bus_001.log``,
  ``bus_002.log``, ... oldest first, and the file being written is always
  ``bus.log``; a rotated name is never reused, and a ``bus.log`` left by an
  earlier run is rotated out before the new one starts, so nothing on disk is
  overwritten.
* **Flushing.** python-can writers buffer until ``stop``; here every file is
  flushed within a bound (below).

The flush bound. A frame reaches the operating system (``flush`` of the file
object) at the latest when ``flush_every`` = 100 frames have been recorded
after it, or when ``flush_interval_s`` = 100 ms have passed since the last
flush, whichever comes first. The frame bound is checked on every ``record``;
the time bound is checked on every ``record`` too, and, so that a quiet bus
does not leave its last frames in memory indefinitely, by
:func:`flush_periodically`, which the daemon runs on its loop. After a
SIGKILL the file is therefore readable up to its last flushed frame, and what
is lost is at most what was recorded since that flush: the last 100 frames or
100 ms of traffic. Why these numbers: a fully loaded 1 Mbit/s bus carries about
8000 frames/s, so at full load the frame bound flushes every ~12 ms (about
80 writes of ~4 KiB per second, negligible), and on a quiet bus the time
bound keeps the loss to a tenth of a second, about what a person reading a
live trace notices. A flush is not an ``fsync``: the data survives the
process being killed, not the machine losing power.

For ``.log``, ``.asc`` and ``.pcap`` (line and record formats) a file cut by
a kill is readable up to its last complete frame. A ``.blf`` is flushed as one
compressed container per flush, but its header (object count, file size) is
only written by ``close``; python-can's reader still reads a killed file's
containers (tested), other tools may not.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can
from can.io.generic import FileIOMessageWriter, SizedMessageWriter

from fieldbus.clock import Clock
from fieldbus.trace.can_trace import PcapTrace, Trace, _CandumpWriter, _restamped

#: Default flush bound: at most this many frames are recorded between flushes ...
FLUSH_EVERY_FRAMES = 100
#: ... and at most this much time passes between flushes (with :func:`flush_periodically`).
FLUSH_INTERVAL_S = 0.1

SUPPORTED_SUFFIXES = (".log", ".asc", ".blf", ".pcap")


class _PcapWriter(SizedMessageWriter):
    """:class:`PcapTrace` as a python-can writer, so python-can's rotation can drive it."""

    def __init__(self, file: str | os.PathLike[str], **_: Any) -> None:
        # The message timestamps are already ours (restamped); the writer keeps them as they are.
        self._trace = PcapTrace(file, flush_every=None)

    def on_message_received(self, msg: can.Message) -> None:
        self._trace.record(msg)

    def file_size(self) -> int:
        return int(self._trace._file.tell())

    def flush(self) -> None:
        self._trace.flush()

    def stop(self) -> None:
        self._trace.close()


class _NumberedRotatingLogger(can.SizedRotatingLogger):
    """python-can's size-rotating logger with numbered names and servonet's .log/.pcap writers."""

    _supported_formats = {".log", ".asc", ".blf", ".pcap"}

    def __init__(self, base_filename: str | os.PathLike[str], max_bytes: int, *, channel: str,
                 first_number: int) -> None:
        self._channel = channel
        self.rollover_count = first_number
        super().__init__(base_filename=base_filename, max_bytes=max_bytes)

    def _get_new_writer(self, filename: Any) -> SizedMessageWriter:
        suffix = Path(filename).suffix.lower()
        if suffix == ".log":
            return _CandumpWriter(filename, channel=self._channel)
        if suffix == ".pcap":
            return _PcapWriter(filename)
        return super()._get_new_writer(filename)

    def _default_name(self) -> str:
        return str(numbered_name(Path(self.base_filename), self.rollover_count + 1))


def numbered_name(base: Path, number: int) -> Path:
    """``bus.log`` -> ``bus_007.log``: the name of the ``number``-th rotated file."""
    return base.with_name(f"{base.stem}_{number:03d}{base.suffix}")


def _rotated_numbers(base: Path) -> list[int]:
    pattern = re.compile(re.escape(base.stem) + r"_(\d{3,})" + re.escape(base.suffix) + "$")
    if not base.parent.is_dir():
        return []
    numbers = []
    for entry in base.parent.iterdir():
        m = pattern.match(entry.name)
        if m:
            numbers.append(int(m.group(1)))
    return sorted(numbers)


class RotatingTrace(Trace):
    """A trace file rotated by size; the format is chosen by the suffix of ``path``.

    ``max_bytes=0`` never rotates. ``files`` lists the trace's files, oldest
    first, the current one last. The flush bound (``flush_every`` frames,
    ``flush_interval_s`` seconds) is described in the module docstring.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        max_bytes: int = 0,
        channel: str = "can0",
        clock: Clock | None = None,
        epoch_offset_s: float = 0.0,
        flush_every: int | None = FLUSH_EVERY_FRAMES,
        flush_interval_s: float | None = FLUSH_INTERVAL_S,
    ) -> None:
        super().__init__(
            clock=clock, epoch_offset_s=epoch_offset_s, flush_every=flush_every, flush_interval_s=flush_interval_s
        )
        base = Path(path).absolute()
        suffix = base.suffix.lower()
        if suffix not in SUPPORTED_SUFFIXES:
            raise ValueError(f"trace file {base.name}: suffix {suffix or '(none)'} is not one of "
                             f"{', '.join(SUPPORTED_SUFFIXES)}")
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be 0 (no rotation) or positive, not {max_bytes}")
        self.base = base
        self.name = str(base)
        self.channel = channel
        numbers = _rotated_numbers(base)
        last = numbers[-1] if numbers else 0
        if base.exists() and base.stat().st_size > 0:
            # A file left by an earlier run becomes the next rotated one rather than being truncated.
            last += 1
            os.replace(base, numbered_name(base, last))
        self._first_number = last
        self._logger = _NumberedRotatingLogger(base, max_bytes, channel=channel, first_number=last)

    @property
    def rotations(self) -> int:
        """Files rotated out by this trace so far."""
        return int(self._logger.rollover_count) - self._first_number

    @property
    def files(self) -> list[Path]:
        """This trace's files, oldest first; the one being written is last."""
        rotated = [numbered_name(self.base, n)
                   for n in range(self._first_number + 1, self._first_number + self.rotations + 1)]
        return [*rotated, self.base]

    def _write(self, msg: can.Message, timestamp_s: float) -> None:
        self._logger.on_message_received(_restamped(msg, timestamp_s, self.channel))

    def _flush_file(self) -> None:
        writer = self._logger.writer
        if isinstance(writer, _PcapWriter):
            writer.flush()
            return
        if isinstance(writer, can.BLFWriter):
            # BLFWriter keeps frames in memory until a container is full; _flush writes one now.
            writer._flush()
        # the candump, ASC and BLF writers (the formats of _NumberedRotatingLogger) hold a file
        assert isinstance(writer, FileIOMessageWriter), writer
        writer.file.flush()

    def _close(self) -> None:
        self._logger.stop()


async def flush_periodically(traces: Iterable[Trace], clock: Clock, interval_s: float = FLUSH_INTERVAL_S) -> None:
    """Flush every trace with frames pending, every ``interval_s`` of clock time, until cancelled.

    The time half of the flush bound when the bus goes quiet: without it the
    frames recorded since the last flush would wait for the next frame.
    """
    if interval_s <= 0:
        raise ValueError(f"interval_s must be positive, not {interval_s}")
    traces = list(traces)
    next_s = clock.now() + interval_s
    while True:
        await clock.sleep_until(next_s)
        next_s += interval_s
        for trace in traces:
            if trace.pending and not trace.closed:
                trace.flush()
