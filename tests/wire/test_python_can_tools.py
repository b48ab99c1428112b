"""python-can's own tools and cantools' monitor against ``servonet run --drives-only``.

What a user points at the bridge before writing any master: ``python -m can.logger`` and
``python -m can.viewer`` (python-can's command-line tools) and ``cantools monitor`` decoding
our DBC (``dbc/servonet.dbc``), each on python-can's ``socketcand`` interface, as started from
a shell. The frames they must show are answers the drives give only if they heard the test's
requests: an SDO upload of 0x1000 (CiA 301 7.2.4.3.6; device type 0x00020192, CiA 402 servo)
and the heartbeat 0x1017 switches on (CiA 301 7.2.8.3.2.1; 0x7F = pre-operational).
"""

from __future__ import annotations

import fcntl
import os
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pyte
import pytest

from tests.python_tools import python_module

pytestmark = pytest.mark.wire

DBC = Path(__file__).resolve().parents[2] / "dbc" / "servonet.dbc"
NODE = 2
#: SDO upload request of 0x1000:00 (ccs 2) and its expedited answer, 4 bytes (CiA 301 7.2.4.3.6).
UPLOAD_1000 = bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])
ANSWER_1000 = bytes([0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00])
#: Expedited download of 0x1017:00 = 50 ms (ccs 1, 2 bytes) and the NMT reset node command.
HEARTBEAT_50MS = bytes([0x2B, 0x17, 0x10, 0x00, 50, 0, 0, 0])
RESET_NODE = bytes([0x81, NODE])


def bus_args(port: int) -> list[str]:
    return ["-i", "socketcand", "-c", "can0", "--bus-kwargs", "host=127.0.0.1", f"port={port}"]


@pytest.fixture
def client(wire_daemon: Any) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=wire_daemon.port, channel="can0")
    try:
        yield bus
    finally:
        bus.send(can.Message(arbitration_id=0, data=RESET_NODE, is_extended_id=False))  # power-on OD
        bus.shutdown()


def send(bus: can.BusABC, cob_id: int, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))


def keep_asking(bus: can.BusABC, until: Callable[[], bool], timeout_s: float = 60.0) -> None:
    """Send the 0x1000 upload every 0.2 s until ``until()`` (a tool needs a moment to connect)."""
    deadline = time.monotonic() + timeout_s
    while not until():
        assert time.monotonic() < deadline, "the tool never showed the drive's answer"
        send(bus, 0x600 + NODE, UPLOAD_1000)
        time.sleep(0.2)


class Terminal:
    """A program on a pseudo-terminal (the curses tools need one), its screen rendered by a
    terminal emulator (pyte): curses redraws only what changed, so the screen, not the byte
    stream, is what a user reads."""

    def __init__(self, argv: list[str], rows: int = 50, cols: int = 160) -> None:
        master, slave = os.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        env = dict(os.environ, TERM="xterm", LINES=str(rows), COLUMNS=str(cols))
        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=env,
                                     start_new_session=True)
        os.close(slave)
        self.fd = master
        self.screen = pyte.Screen(cols, rows)
        self.stream = pyte.ByteStream(self.screen)

    def text(self) -> str:
        while select.select([self.fd], [], [], 0)[0]:
            try:
                chunk = os.read(self.fd, 65536)
            except OSError:  # the program has gone: the pty is closed
                break
            if not chunk:
                break
            self.stream.feed(chunk)
        return "\n".join(self.screen.display)

    def close(self) -> None:
        try:
            os.write(self.fd, b"q")
            self.proc.wait(10)
        except (OSError, subprocess.TimeoutExpired):
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        finally:
            os.close(self.fd)


def test_can_logger_records_the_drives_answers_in_a_file_python_can_reads(
        wire_daemon: Any, client: can.BusABC, tmp_path: Path) -> None:
    """``python -m can.logger -f bus.log``: the file (candump format) holds our request and the
    drive's answer with the device type, read back with python-can's own ``LogReader``."""
    log = tmp_path / "bus.log"
    logger = subprocess.Popen(python_module("can.logger", *bus_args(wire_daemon.port), "-f", str(log)),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        keep_asking(client, lambda: log.exists() and b"582#" in log.read_bytes().upper())
    finally:
        logger.send_signal(signal.SIGINT)  # the logger's own stop: it closes its writer
        out, _ = logger.communicate(timeout=30)
    assert logger.returncode == 0, out
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log))]
    assert (0x600 + NODE, UPLOAD_1000) in frames
    assert (0x580 + NODE, ANSWER_1000) in frames


def test_can_viewer_on_a_terminal_shows_the_drives_answer(wire_daemon: Any, client: can.BusABC) -> None:
    """``python -m can.viewer`` (curses) lists the answer's COB-ID and data bytes."""
    term = Terminal([sys.executable, "-m", "can.viewer", *bus_args(wire_daemon.port)])
    try:
        shown = " ".join(f"{b:02X}" for b in ANSWER_1000)
        keep_asking(client, lambda: "0x582" in term.text() and shown in term.text())
    finally:
        term.close()


def test_cantools_monitor_decodes_the_heartbeat_with_our_dbc(wire_daemon: Any, client: can.BusABC) -> None:
    """``cantools monitor dbc/servonet.dbc``: node 2's heartbeat, switched on by 0x1017 = 50 ms,
    decoded by name (``Heartbeat_node2``) with its state signal by the DBC's value table
    (0x7F: ``PreOperational``)."""
    # the database first: --bus-kwargs takes every word after it
    term = Terminal([sys.executable, "-m", "cantools", "monitor", str(DBC), *bus_args(wire_daemon.port)])
    try:
        deadline = time.monotonic() + 60.0
        while not ("Heartbeat_node2" in term.text() and re.search(r"NmtState: PreOperational", term.text())):
            assert time.monotonic() < deadline, term.text()[-2000:]
            send(client, 0x600 + NODE, HEARTBEAT_50MS)
            time.sleep(0.3)
    finally:
        term.close()
