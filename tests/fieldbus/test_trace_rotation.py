"""Rotating traces: size rotation with python-can's logger, formats by suffix, and the flush bound after SIGKILL."""

from __future__ import annotations

import asyncio
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

from fieldbus.clock import SimClock
from fieldbus.trace.can_trace import read_trace
from fieldbus.trace.rotation import RotatingTrace, flush_periodically, numbered_name

REPO = Path(__file__).resolve().parents[2]


def frames(n: int) -> list[can.Message]:
    return [can.Message(arbitration_id=0x180 + k % 7, data=k.to_bytes(4, "little"), is_extended_id=False)
            for k in range(n)]


def write(path: Path, n: int, **kw: object) -> RotatingTrace:
    trace = RotatingTrace(path, **kw)  # type: ignore[arg-type]
    for k, msg in enumerate(frames(n)):
        trace.record(msg, k * 0.001)
    trace.close()
    return trace


def payloads(msgs: list[can.Message]) -> list[int]:
    return [int.from_bytes(m.data, "little") for m in msgs]


def test_candump_rotation_gives_several_readable_files_with_every_frame(tmp_path: Path) -> None:
    trace = write(tmp_path / "bus.log", 500, max_bytes=4000)
    files = trace.files
    assert len(files) >= 4 and trace.rotations == len(files) - 1
    assert files[0].name == "bus_001.log" and files[-1].name == "bus.log"
    per_file = [list(can.CanutilsLogReader(f)) for f in files]
    assert all(per_file)
    assert all(f.stat().st_size >= 4000 for f in files[:-1])  # rotated when the size was reached
    everything = [m for chunk in per_file for m in chunk]
    assert payloads(everything) == list(range(500))  # nothing lost or duplicated, in order
    # Our clock's timestamps, not the wall clock's.
    assert [m.timestamp for m in everything[:3]] == [0.0, 0.001, 0.002]


def test_rotated_candump_files_are_read_by_log2long(tmp_path: Path) -> None:
    """can-utils reads each rotated file to its end (it stops at the first line it cannot parse)."""
    log2long = shutil.which("log2long")
    assert log2long is not None, "can-utils is not installed (.ci/run installs it with apt-get)"
    trace = write(tmp_path / "bus.log", 200, max_bytes=2000)
    total = 0
    for f in trace.files:
        out = subprocess.run([log2long], stdin=f.open("rb"), capture_output=True, check=True).stdout
        total += len(out.decode().splitlines())
    assert total == 200


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".pcap"])
def test_other_formats_rotate_by_suffix_and_keep_every_frame(tmp_path: Path, suffix: str) -> None:
    trace = write(tmp_path / f"bus{suffix}", 400, max_bytes=3000)
    assert len(trace.files) >= 2
    read = [m for f in trace.files for m in read_trace(f)]
    assert payloads(read) == list(range(400))


def test_nothing_on_disk_is_overwritten_by_a_new_trace(tmp_path: Path) -> None:
    first = write(tmp_path / "bus.log", 300, max_bytes=3000)
    before = {f.name: f.read_bytes() for f in first.files}
    second = write(tmp_path / "bus.log", 10, max_bytes=3000)
    for name, content in before.items():
        if name != "bus.log":
            assert (tmp_path / name).read_bytes() == content
    # The first run's last file was rotated out under the next number.
    assert numbered_name(tmp_path / "bus.log", len(before)).read_bytes() == before["bus.log"]
    assert len(list(can.CanutilsLogReader(second.files[-1]))) == 10


def test_unknown_suffix_is_refused_with_its_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"bus\.txt.*\.txt"):
        RotatingTrace(tmp_path / "bus.txt")


KILLED_WRITER = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, {repo!r})
    import can
    from fieldbus.trace.rotation import RotatingTrace
    trace = RotatingTrace({path!r}, max_bytes={max_bytes}, flush_every={flush_every},
                          flush_interval_s={flush_interval_s})
    for k in range({n}):
        trace.record(can.Message(arbitration_id=0x181, data=k.to_bytes(4, "little"), is_extended_id=False),
                     k * {spacing_s})
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def run_killed(path: Path, *, n: int, max_bytes: int = 0, flush_every: int | None = 100,
               flush_interval_s: float | None = None, spacing_s: float = 0.001) -> list[can.Message]:
    code = KILLED_WRITER.format(repo=str(REPO), path=str(path), max_bytes=max_bytes, flush_every=flush_every,
                                flush_interval_s=flush_interval_s, n=n, spacing_s=spacing_s)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    numbered = sorted(path.parent.glob(f"{path.stem}_*{path.suffix}"))
    return [m for f in [*numbered, path] if f.exists() for m in read_trace(f)]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".pcap"])
def test_after_sigkill_the_file_holds_every_frame_up_to_the_frame_bound(tmp_path: Path, suffix: str) -> None:
    """95 frames, flushed every 10: the 90 flushed ones are on disk, readable, in order."""
    read = run_killed(tmp_path / f"bus{suffix}", n=95, flush_every=10)
    assert 90 <= len(read) <= 95
    assert payloads(read) == list(range(len(read)))


def test_after_sigkill_rotated_files_and_the_current_one_are_readable(tmp_path: Path) -> None:
    read = run_killed(tmp_path / "bus.log", n=450, max_bytes=3000, flush_every=25)
    assert len(list(tmp_path.glob("bus_*.log"))) >= 3
    assert 450 - 25 < len(read) <= 450
    assert payloads(read) == list(range(len(read)))


def test_after_sigkill_the_file_holds_every_frame_up_to_the_time_bound(tmp_path: Path) -> None:
    """Frames 1 ms apart, flushed every 100 ms of trace time: at most the last 100 ms are lost."""
    read = run_killed(tmp_path / "bus.log", n=250, flush_every=None, flush_interval_s=0.1)
    assert 250 - 101 <= len(read) < 250
    assert payloads(read) == list(range(len(read)))


def test_flush_periodically_writes_out_frames_of_a_quiet_bus(tmp_path: Path) -> None:
    """Three frames, then silence: the periodic flush puts them on disk within the interval."""
    path = tmp_path / "quiet.log"
    clock = SimClock()
    trace = RotatingTrace(path, clock=clock, flush_every=100, flush_interval_s=0.1)
    seen: list[int] = []

    async def main() -> None:
        flusher = asyncio.ensure_future(flush_periodically([trace], clock, 0.1))
        for msg in frames(3):
            trace.record(msg)
        seen.append(len(list(can.CanutilsLogReader(path))))
        await clock.sleep(0.15)
        seen.append(len(list(can.CanutilsLogReader(path))))
        flusher.cancel()

    clock.run(main())
    trace.close()
    assert seen == [0, 3]
